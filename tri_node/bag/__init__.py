"""rosbag2 bags (MCAP storage) as tri_node reads and writes them, and the tools built on them.

This package is the one place tri_node touches bag files: :class:`BagWriter` writes them as
ROS 2 Jazzy's rosbag2 does (``<bag>_0.mcap``, every CRC written, :mod:`tri_node.bag.mcap_writer`),
:class:`BagReader` reads them (``metadata.yaml`` with ``rosbags``, MCAP files with every CRC
checked, :mod:`tri_node.bag.mcap_reader`), and every failure is one :class:`BagError`
(:class:`ReaderError` or :class:`WriterError`) whose message names the bag and the problem.
:mod:`tri_node.bag.messages` builds the messages the bags carry. The ``replay``, ``play`` and
``record`` modules are the ``tri_node`` subcommands of the same names.
"""

from __future__ import annotations

from tri_node.bag.errors import BagError, ReaderError, WriterError
from tri_node.bag.messages import CAMERA_INFO, IMAGE, POINT_CLOUD2, typestore
from tri_node.bag.reader import BagMessage, BagReader, StampedDecoder, TopicInfo, normalize_topic
from tri_node.bag.writer import INFINITE_TIME, RELIABLE_QOS, SENSOR_DATA_QOS, BagWriter

__all__ = [
    "CAMERA_INFO",
    "IMAGE",
    "INFINITE_TIME",
    "POINT_CLOUD2",
    "RELIABLE_QOS",
    "SENSOR_DATA_QOS",
    "BagError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "ReaderError",
    "StampedDecoder",
    "TopicInfo",
    "WriterError",
    "normalize_topic",
    "typestore",
]
