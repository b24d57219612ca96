"""ROS-agnostic converters between ROS 2 messages and numpy arrays.

The functions accept rclpy messages (``sensor_msgs.msg.PointCloud2``, ``CameraInfo``, ``Image``) and
rosbags' message dataclasses alike, duck-typed against the protocols in
`msg_adapters._protocols`; neither rclpy nor rosbags is imported here. Malformed input raises a
subclass of `AdapterError` (itself a `ValueError`).
"""

from __future__ import annotations

from msg_adapters._camera_info import projection_from_camera_info
from msg_adapters._image import ENCODINGS, image_array
from msg_adapters._matches import (
    MATCH_FIELDS,
    Matches,
    create_matches,
    match_fields,
    read_matches,
)
from msg_adapters._point_cloud import (
    DEFAULT_MAX_BYTES,
    POINTFIELD_DTYPES,
    create_cloud,
    read_points,
)
from msg_adapters._protocols import CameraInfoLike, PointCloud2Like, PointFieldLike
from msg_adapters._wire import CloudField, CloudView, SerializedCloud, parse_cloud
from msg_adapters.errors import (
    AdapterError,
    CameraInfoError,
    ImageError,
    MatchesError,
    PointCloudError,
)

__all__ = [
    "DEFAULT_MAX_BYTES",
    "ENCODINGS",
    "MATCH_FIELDS",
    "POINTFIELD_DTYPES",
    "AdapterError",
    "CameraInfoError",
    "CameraInfoLike",
    "CloudField",
    "CloudView",
    "ImageError",
    "Matches",
    "MatchesError",
    "PointCloud2Like",
    "PointCloudError",
    "PointFieldLike",
    "SerializedCloud",
    "create_cloud",
    "create_matches",
    "image_array",
    "match_fields",
    "parse_cloud",
    "projection_from_camera_info",
    "read_matches",
    "read_points",
]
