"""Optimal two- and multi-view triangulation in numpy (Hartley & Sturm 1997, and beyond).

This package imports nothing from ROS, rosbags or OpenCV.

Functions
---------
triangulate
    Two-view triangulation by any of :data:`METHODS`.
triangulate_views
    Triangulation from V >= 2 views with missing observations.
correct_matches
    Optimal correction of matches onto corresponding epipolar lines (L2 or L1).
fundamental_from_projections
    F with ``x1^T F x0 = 0`` from two camera matrices.
"""

from ._core import METHODS, Method, triangulate
from ._fundamental import fundamental_from_projections
from ._multiview import VIEW_METHODS, ViewMethod, triangulate_views
from ._polynomial import correct_matches
from ._result import Triangulation

__all__ = [
    "METHODS",
    "VIEW_METHODS",
    "Method",
    "Triangulation",
    "ViewMethod",
    "correct_matches",
    "fundamental_from_projections",
    "triangulate",
    "triangulate_views",
]
