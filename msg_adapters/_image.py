"""``sensor_msgs/Image`` to numpy, duck-typed (rclpy or rosbags messages; no cv_bridge)."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from msg_adapters.errors import ImageError

__all__ = ["ENCODINGS", "image_array"]

#: Image encodings :func:`image_array` reads: ROS name -> (dtype, channels).
ENCODINGS: Mapping[str, tuple[np.dtype[Any], int]] = MappingProxyType(
    {
        "mono8": (np.dtype(np.uint8), 1),
        "rgb8": (np.dtype(np.uint8), 3),
        "bgr8": (np.dtype(np.uint8), 3),
        "mono16": (np.dtype(np.uint16), 1),
        "32FC1": (np.dtype(np.float32), 1),
    }
)


def image_array(msg: Any) -> NDArray[Any]:
    """View a ``sensor_msgs/Image`` (rosbags or rclpy) as a numpy array.

    Parameters
    ----------
    msg : sensor_msgs/Image
        An image in one of :data:`ENCODINGS`; rows may be padded (``step``).

    Returns
    -------
    ndarray, shape (H, W) or (H, W, 3)
        A fresh array in native byte order (the message is not modified).

    Raises
    ------
    ImageError
        For an unknown encoding or a ``data`` size that does not match ``step * height``.

    Examples
    --------
    Two rows of three mono8 pixels, each row padded to ``step = 4`` bytes:

    >>> from types import SimpleNamespace
    >>> from msg_adapters import image_array
    >>> msg = SimpleNamespace(encoding="mono8", height=2, width=3, step=4,
    ...                       is_bigendian=False, data=bytes(range(8)))
    >>> image = image_array(msg)
    >>> image.shape, image.tolist()
    ((2, 3), [[0, 1, 2], [4, 5, 6]])

    A big-endian mono16 image comes back in native byte order:

    >>> msg = SimpleNamespace(encoding="mono16", height=1, width=2, step=4,
    ...                       is_bigendian=True, data=bytes([1, 0, 0, 2]))
    >>> image_array(msg).tolist()
    [[256, 2]]
    """
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise ImageError(f"image encoding must be one of {sorted(ENCODINGS)}, got {encoding!r}")
    dtype, channels = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8)
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes or raw.size != step * height:
        raise ImageError(
            f"image data holds {raw.size} bytes; expected step * height = {step} * {height} "
            f"with step >= {row_bytes} for a {width}-pixel-wide {encoding} image"
        )
    rows = raw.reshape(height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(dtype.newbyteorder(">" if msg.is_bigendian else "<"))
    shape = (height, width) if channels == 1 else (height, width, channels)
    return np.asarray(pixels.reshape(shape), dtype=dtype).copy()
