"""The ROS 2 glue of tri_node: the triangulation node, its parameters, QoS and diagnostics.

Modules: :mod:`~tri_node.ros.node` (:class:`TriangulationNode` and :func:`main`, the
``triangulation_node`` executable), :mod:`~tri_node.ros.parameters` (the parameters'
descriptors and checks), :mod:`~tri_node.ros.transport` (QoS profiles and the serialised
``matches`` subscription) and :mod:`~tri_node.ros.diagnostics` (the ``/diagnostics``
bookkeeping, free of rclpy).

The names below are imported on first use, so that ``python -m tri_node.ros.node`` runs the
node's module once and ``tri_node.ros.diagnostics`` imports without rclpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .node import TriangulationNode, main
    from .transport import (
        DIAGNOSTICS_TOPIC,
        diagnostics_qos,
        points_qos,
        sensor_qos,
        subscribe_matches,
    )

__all__ = [
    "DIAGNOSTICS_TOPIC",
    "TriangulationNode",
    "diagnostics_qos",
    "main",
    "points_qos",
    "sensor_qos",
    "subscribe_matches",
]

#: The names of the face that :mod:`~tri_node.ros.node` holds (the others are in
#: :mod:`~tri_node.ros.transport`).
_NODE_NAMES = frozenset(("TriangulationNode", "main"))


def __getattr__(name: str) -> Any:
    """Import a name of the face from its module on first use."""
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if name in _NODE_NAMES:
        from . import node

        value = getattr(node, name)
    else:
        from . import transport

        value = getattr(transport, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """List the face's names with the module's own."""
    return sorted(set(globals()) | set(__all__))
