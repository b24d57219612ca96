"""Frame assembly and per-frame processing, shared by the live node and the offline replay.

Nothing here imports rclpy: messages come in as objects with the fields of
``sensor_msgs/CameraInfo`` and ``sensor_msgs/PointCloud2`` (rclpy messages and rosbags
dataclasses alike) or as serialised bytes, and stamps as integer nanoseconds, so the live node
(:mod:`tri_node.ros.node`) and a bag replay feed the same code and get the same clouds.

The flow per message is::

    assembler = FrameAssembler(config)
    assembly = assembler.add_camera_info(LEFT, stamp_ns, camera_info)   # RIGHT, or 2, 3, ...
    assembly = ingest_matches(assembler, serialized_matches)            # or a message
    for report in assembly.notes + assembly.dropped:
        ...                                          # log report.message, throttled per problem
    for frame in assembly.frames:
        output = process_frame(frame, config)        # structured points + stats
        for report in output.reports:
            ...

An offline loop (the replay) hands its frames to :func:`process_stream` instead, which gives
the same outputs and overlaps each frame's triangulation with reading the next one.

Every way a message can fail (no camera for its stamp, a degenerate camera, a malformed cloud,
too many matches, ...) is a :class:`Problem`; the assembler and the ingest return it as a
:class:`Report` (in ``Assembly.dropped`` for a dropped matches message) and
:func:`process_frame` raises it as a :class:`FrameError`. Each message names the problem and
the fix, for a person reading the log.

Modules: :mod:`~tri_node.pipeline.config` (options, problems, stamps),
:mod:`~tri_node.pipeline.assembly` (pairing by stamp), :mod:`~tri_node.pipeline.camera_info`
(a serialised camera_info read in place), :mod:`~tri_node.pipeline.ingest`
(matches in), :mod:`~tri_node.pipeline.process` (one frame), :mod:`~tri_node.pipeline.stream`
(a stream of frames), :mod:`~tri_node.pipeline.output` (the output layout) and
:mod:`~tri_node.pipeline.undistort`.
"""

from .assembly import Assembly, Frame, FrameAssembler
from .camera_info import CameraInfoView, parse_camera_info
from .config import (
    DEFAULT_CAMERAS,
    LEFT,
    RIGHT,
    SYNC_MODES,
    Camera,
    FrameError,
    PipelineConfig,
    Problem,
    Report,
    SyncMode,
    default_method,
    methods_for,
    ns_to_stamp,
    projection_from_values,
    stamp_to_ns,
)
from .ingest import Decode, IngestError, MatchesLike, ingest_matches, read_frame_matches
from .output import COVARIANCE_FIELDS, OUTPUT_FIELDS, FrameOutput, FrameStats, output_dtype
from .process import MEDIAN_SAMPLE, FrameStage, process_frame
from .stream import STREAM_FRAMES, STREAM_LAG, current_stage, process_stream, use_stage
from .undistort import undistort_pixels

__all__ = [
    "COVARIANCE_FIELDS",
    "DEFAULT_CAMERAS",
    "LEFT",
    "MEDIAN_SAMPLE",
    "OUTPUT_FIELDS",
    "RIGHT",
    "STREAM_FRAMES",
    "STREAM_LAG",
    "SYNC_MODES",
    "Assembly",
    "Camera",
    "CameraInfoView",
    "Decode",
    "Frame",
    "FrameAssembler",
    "FrameError",
    "FrameOutput",
    "FrameStage",
    "FrameStats",
    "IngestError",
    "MatchesLike",
    "PipelineConfig",
    "Problem",
    "Report",
    "SyncMode",
    "current_stage",
    "default_method",
    "ingest_matches",
    "methods_for",
    "ns_to_stamp",
    "output_dtype",
    "parse_camera_info",
    "process_frame",
    "process_stream",
    "projection_from_values",
    "read_frame_matches",
    "stamp_to_ns",
    "undistort_pixels",
    "use_stage",
]
