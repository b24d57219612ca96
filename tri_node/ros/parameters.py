"""The node's parameters: one per pipeline option, and the read-only ``diagnostics.*`` ones.

The pipeline parameters are the fields of :class:`~tri_node.pipeline.PipelineConfig`; the
diagnostics ones those of :class:`~tri_node.ros.diagnostics.DiagnosticsConfig`.

Each parameter is declared with a descriptor (description, range, constraints) and checked
together with the others by the pipeline's own validation, so that a change the pipeline
cannot use is rejected with its reason before it takes effect.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import fields
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from tri_node.pipeline import SYNC_MODES, PipelineConfig, default_method
from tri_node.ros.diagnostics import DIAGNOSTICS_PARAMETERS, DiagnosticsConfig
from tri_node.triangulation import METHODS, VIEW_METHODS

__all__ = [
    "PARAMETER_NAMES",
    "check_parameters",
    "declare_diagnostics_parameters",
    "declare_pipeline_parameters",
    "diagnostics_descriptors",
    "parameter_default",
    "pipeline_descriptors",
    "pipeline_values",
    "touches_pipeline",
]

#: The node's own parameters, in declaration order (the fields of PipelineConfig).
PARAMETER_NAMES: tuple[str, ...] = tuple(f.name for f in fields(PipelineConfig) if f.init)


def _float_range(low: float, high: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=low, to_value=high, step=0.0)]


def _int_range(low: int, high: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=low, to_value=high, step=1)]


def pipeline_descriptors() -> dict[str, ParameterDescriptor]:
    """Return one descriptor per :class:`~tri_node.pipeline.PipelineConfig` option, in order."""
    return {
        "method": ParameterDescriptor(
            description=(
                "Triangulation method; polynomial is Hartley & Sturm's optimal one (two "
                "cameras), optimal the minimum reprojection error over three or more"
            ),
            additional_constraints=(
                "two cameras: one of "
                + ", ".join(METHODS)
                + "; three or more: one of "
                + ", ".join(VIEW_METHODS)
            ),
        ),
        "camera_sync": ParameterDescriptor(
            description=(
                "How matches find their camera_info: exact (same stamp), approximate (nearest "
                "stamp within sync_slop) or latest (most recent, for a static rig)"
            ),
            additional_constraints="one of " + ", ".join(SYNC_MODES),
        ),
        "sync_slop": ParameterDescriptor(
            description="Largest stamp difference for camera_sync=approximate (seconds)",
            floating_point_range=_float_range(0.0, 60.0),
        ),
        "queue_size": ParameterDescriptor(
            description=(
                "camera_info messages kept per camera, and matches kept waiting for theirs"
            ),
            integer_range=_int_range(1, 10_000),
        ),
        "frame_id": ParameterDescriptor(
            description="frame_id of the output; empty = that of the left camera_info",
        ),
        "max_reprojection_error": ParameterDescriptor(
            description="Points with a larger RMS reprojection error are invalid (pixels); 0 = off",
            floating_point_range=_float_range(0.0, 10_000.0),
        ),
        "min_parallax_deg": ParameterDescriptor(
            description="Points whose rays meet at a smaller angle are invalid (degrees); 0 = off",
            floating_point_range=_float_range(0.0, 180.0),
        ),
        "keep_invalid": ParameterDescriptor(
            description="Publish invalid points as NaN (one point per match) instead of dropping",
        ),
        "left_p": ParameterDescriptor(
            description=(
                "Left camera matrix P, 12 numbers row-major (pixels); used instead of "
                "left/camera_info. Empty = use camera_info"
            ),
            additional_constraints="empty, or 12 finite numbers forming a rank-3 matrix",
            dynamic_typing=True,
        ),
        "right_p": ParameterDescriptor(
            description=(
                "Right camera matrix P, 12 numbers row-major (pixels); used instead of "
                "right/camera_info. Empty = use camera_info"
            ),
            additional_constraints="empty, or 12 finite numbers forming a rank-3 matrix",
            dynamic_typing=True,
        ),
        "undistort": ParameterDescriptor(
            description=(
                "Matches are raw distorted pixels: undistort them with each camera_info's "
                "K, D, R, P (cv2.undistortPoints) before triangulating"
            ),
            additional_constraints="needs camera_info for both cameras (empty left_p, right_p)",
        ),
        "publish_covariance": ParameterDescriptor(
            description="Add the fields cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz (m^2)",
        ),
        "pixel_sigma": ParameterDescriptor(
            description="Pixel noise standard deviation per axis for the covariance (pixels)",
            additional_constraints="> 0",
            floating_point_range=_float_range(0.0, 100.0),
        ),
        "max_points": ParameterDescriptor(
            description="Frames with more matches are dropped with a warning; 0 = unlimited",
            integer_range=_int_range(0, 100_000_000),
        ),
        "cameras": ParameterDescriptor(
            description=(
                "Camera names: camera k is <name>/camera_info and the matches' u<k>, v<k>; "
                "read at start-up only"
            ),
            additional_constraints="2 to 255 distinct relative names",
            read_only=True,
        ),
    }


def diagnostics_descriptors() -> dict[str, ParameterDescriptor]:
    """Return the read-only descriptors of the ``diagnostics.*`` parameters, by name."""
    text = {
        "period_sec": "Seconds between two /diagnostics messages",
        "window_sec": "Rates, drop fraction, medians and maxima cover this many last seconds",
        "drop_warn_fraction": "Status WARN from this fraction of dropped matches in the window",
        "drop_error_fraction": "Status ERROR from this fraction of dropped matches in the window",
        "no_input_warn_sec": "Status WARN when no matches arrived for this many seconds",
        "no_input_error_sec": "Status ERROR when no matches arrived for this many seconds",
    }
    limits = {"period_sec": 3600.0, "drop_warn_fraction": 1.0, "drop_error_fraction": 1.0}
    return {
        name: ParameterDescriptor(
            description=text[field],
            read_only=True,
            floating_point_range=_float_range(0.0, limits.get(field, 86_400.0)),
            additional_constraints="> 0",
        )
        for name, field in DIAGNOSTICS_PARAMETERS.items()
    }


def parameter_default(name: str, views: int = 2) -> Any:
    """Return the default of a pipeline parameter as a ROS parameter value (lists, not tuples).

    Parameters
    ----------
    name : str
        One of :data:`PARAMETER_NAMES`.
    views : int, optional
        Number of cameras (the default ``method`` depends on it).

    Returns
    -------
    bool, int, float, str or list of float or list of str
        The :class:`~tri_node.pipeline.PipelineConfig` default.
    """
    if name == "method":
        return default_method(views)
    value = getattr(PipelineConfig(), name)
    return list(value) if isinstance(value, tuple) else value


def declare_pipeline_parameters(node: Node) -> PipelineConfig:
    """Declare every pipeline parameter of ``node`` and build the configuration they give.

    Parameters
    ----------
    node : rclpy.node.Node
        The node; values given at start-up (params file, overrides) are taken.

    Returns
    -------
    PipelineConfig
        The configuration from the declared values.

    Raises
    ------
    rclpy.exceptions.ParameterException
        If a value given at start-up is invalid.
    """
    descriptors = pipeline_descriptors()
    # The cameras first: the default method depends on how many there are.
    cameras = node.declare_parameter(
        "cameras", parameter_default("cameras"), descriptors["cameras"]
    )
    views = len(cameras.value or ())
    for name in PARAMETER_NAMES:
        if name != "cameras":
            node.declare_parameter(name, parameter_default(name, views), descriptors[name])
    return PipelineConfig.from_mapping(pipeline_values(node))


def declare_diagnostics_parameters(node: Node) -> DiagnosticsConfig:
    """Declare the read-only ``diagnostics.*`` parameters of ``node`` and check them together.

    Parameters
    ----------
    node : rclpy.node.Node
        The node.

    Returns
    -------
    DiagnosticsConfig
        Period and thresholds of the diagnostics.

    Raises
    ------
    rclpy.exceptions.InvalidParameterValueException
        If a value, or a combination (a WARN level above its ERROR level), is invalid.
    """
    values: dict[str, Any] = {}
    defaults = DiagnosticsConfig()
    for name, descriptor in diagnostics_descriptors().items():
        field = DIAGNOSTICS_PARAMETERS[name]
        default = getattr(defaults, field)
        values[field] = node.declare_parameter(name, default, descriptor).value
    try:
        return DiagnosticsConfig(**values)
    except ValueError as err:  # a cross-check: messages start with the field's name
        field = str(err).split()[0]
        name = f"diagnostics.{field}"
        raise InvalidParameterValueException(name, values.get(field), str(err)) from err


def pipeline_values(node: Node, changes: Iterable[Parameter] = ()) -> dict[str, Any]:
    """Return the declared pipeline parameters' values of ``node``, with ``changes`` applied.

    Parameters
    ----------
    node : rclpy.node.Node
        The node.
    changes : iterable of rclpy.parameter.Parameter, optional
        Values about to be set (those of other parameters are ignored).

    Returns
    -------
    dict
        Parameter name to value, for :meth:`PipelineConfig.from_mapping`.
    """
    values = {
        name: node.get_parameter(name).value for name in PARAMETER_NAMES if node.has_parameter(name)
    }
    for parameter in changes:
        if parameter.name in PARAMETER_NAMES:
            values[parameter.name] = parameter.value
    return values


def touches_pipeline(parameters: Iterable[Parameter]) -> bool:
    """Tell whether any of ``parameters`` is a pipeline parameter (:data:`PARAMETER_NAMES`)."""
    return any(parameter.name in PARAMETER_NAMES for parameter in parameters)


def check_parameters(node: Node, parameters: list[Parameter]) -> SetParametersResult:
    """Accept ``parameters`` only if the pipeline can use them with the others, saying why not.

    Parameters
    ----------
    node : rclpy.node.Node
        The node whose parameters change.
    parameters : list of rclpy.parameter.Parameter
        The values about to be set.

    Returns
    -------
    rcl_interfaces.msg.SetParametersResult
        Successful, or not with the pipeline's message as the reason.
    """
    if not touches_pipeline(parameters):
        return SetParametersResult(successful=True)
    try:
        PipelineConfig.from_mapping(pipeline_values(node, parameters))
    except ValueError as err:
        return SetParametersResult(successful=False, reason=str(err))
    return SetParametersResult(successful=True)
