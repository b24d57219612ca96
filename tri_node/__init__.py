"""tri_node: optimal stereo point triangulation (Hartley and Sturm, 1997) for ROS 2.

The package is layered: :mod:`tri_node.triangulation` is the numpy-only core, the top-level
``msg_adapters`` package converts messages to and from numpy, and :mod:`tri_node.ros.node` and
:mod:`tri_node.cli` are thin glue. Importing this package imports nothing heavy (no numpy, no
rclpy), so the command line starts fast and the core stays importable without ROS.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
