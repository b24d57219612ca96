"""The synthetic stereo rig of the demo and the soak, and the ``CameraInfo`` of a camera.

:func:`demo_scene` draws points in front of a rectified 640x480 pair (f = 700 px, 0.3 m
baseline) whose projections fall inside both images, as a :class:`~tri_node.data.scenes.Scene`;
:func:`camera_info_message` builds the rclpy ``sensor_msgs/CameraInfo`` a ROS stereo driver
would publish for such a camera. ``tri_node demo --synthetic``, ``tri_node soak`` and the node's
tests publish these.

:data:`LEFT_FRAME` and :data:`RIGHT_FRAME` are the cameras' optical frames (REP 103: x right,
y down, z forward) as tri_node's bags, simulator and demo name them. The points of a stereo pair
(the ground truth, and the node's output) are in the left one: both cameras' ``P`` take their
points there.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tri_node.bag.messages import camera_info_fields
from tri_node.data import exact, scenes

__all__ = [
    "DEMO_BASELINE_M",
    "DEMO_IMAGE_SIZE",
    "DEMO_K",
    "LEFT_FRAME",
    "RIGHT_FRAME",
    "camera_info_message",
    "demo_scene",
]

FloatArray = NDArray[np.float64]

#: Calibration of both synthetic demo cameras: focal length 700 px, principal point centred.
DEMO_K: FloatArray = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
DEMO_K.setflags(write=False)
#: Synthetic image size (width, height) in pixels.
DEMO_IMAGE_SIZE = (640, 480)
#: Distance between the synthetic camera centres (metres), along the left camera's x axis.
DEMO_BASELINE_M = 0.3
#: frame_id of the left camera's optical frame (camera_info, images, matches, output points).
LEFT_FRAME = "left_camera_optical_frame"
#: frame_id of the right camera's optical frame (its camera_info and image).
RIGHT_FRAME = "right_camera_optical_frame"


def demo_scene(rng: np.random.Generator, *, n: int = 500, sigma: float = 0.5) -> scenes.Scene:
    """Draw the synthetic scene: points 2-8 m in front of a 0.3 m rectified pair.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (points and noise).
    n : int, optional
        Number of points ``N``, >= 0.
    sigma : float, optional
        Pixel noise standard deviation per axis (pixels), >= 0.

    Returns
    -------
    tri_node.data.scenes.Scene
        ``N`` points in the left camera's optical frame (metres) whose exact projections fall
        inside the 640x480 images; ``P0 = K (I | 0)``, ``P1 = K (I | (-baseline, 0, 0))`` map
        metres to pixels, with ``P1[0, 3] = -fx * baseline`` as in a ROS stereo camera_info.
        Read-only arrays.

    Raises
    ------
    ValueError
        If ``n`` is not a non-negative integer.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.data.stereo import demo_scene
    >>> scene = demo_scene(np.random.default_rng(0), n=3)
    >>> scene.x0.shape, scene.X.shape, bool((scene.X[:, 2] >= 2.0).all())
    ((3, 2), (3, 3), True)
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    width, height = DEMO_IMAGE_SIZE
    draw = max(4 * n, 16)
    scene = scenes.rectified(
        rng, n=draw, baseline=DEMO_BASELINE_M, distance=5.0, radius=3.0, sigma=sigma, K=DEMO_K
    )
    inside = np.ones(draw, dtype=bool)
    for x in (scene.x0_true, scene.x1_true):
        inside &= (x[:, 0] >= 0) & (x[:, 0] < width) & (x[:, 1] >= 0) & (x[:, 1] < height)
    inside &= scene.X[:, 2] >= 2.0
    keep = np.flatnonzero(inside)[:n]
    if keep.size < n:  # pragma: no cover - the ball is drawn four times larger than needed
        raise RuntimeError(f"only {keep.size} of {n} demo points fell inside both images")
    return scenes.Scene(
        P0=scene.P0,
        P1=scene.P1,
        X=exact.frozen(scene.X[keep]),
        x0=exact.frozen(scene.x0[keep]),
        x1=exact.frozen(scene.x1[keep]),
        x0_true=exact.frozen(scene.x0_true[keep]),
        x1_true=exact.frozen(scene.x1_true[keep]),
        sigma=float(sigma),
    )


def camera_info_message(
    P: NDArray[np.floating],
    *,
    stamp_ns: int,
    frame_id: str,
    K: NDArray[np.floating] | None = None,
    D: Sequence[float] | None = None,
    R: NDArray[np.floating] | None = None,
    distortion_model: str = "plumb_bob",
    size: tuple[int, int] = DEMO_IMAGE_SIZE,
) -> Any:
    """Build an rclpy ``sensor_msgs/CameraInfo`` for a camera.

    The arrays are those of :func:`tri_node.bag.messages.camera_info_fields`: ``p = P`` bit for
    bit, ``k`` and ``r`` its decomposition unless given (for either camera of a rectified pair
    ``k = P[:, :3]`` and ``r`` the identity), ``d`` the model's zeros unless given.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Projection matrix of the rectified image (metres in the left camera's optical frame to
        pixels).
    stamp_ns : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id``: the camera's optical frame (:data:`LEFT_FRAME`, :data:`RIGHT_FRAME`).
    K : ndarray, shape (3, 3), optional
        Intrinsics of the raw image; default from ``P``.
    D : sequence of float, optional
        Distortion coefficients (plumb_bob: k1, k2, t1, t2, k3); default zeros.
    R : ndarray, shape (3, 3), optional
        Rectification rotation; default from ``P`` (the identity for a rectified pair).
    distortion_model : str, optional
        ``plumb_bob``, ``rational_polynomial`` or ``equidistant``.
    size : tuple of int, optional
        Image (width, height) in pixels.

    Returns
    -------
    sensor_msgs.msg.CameraInfo
        The message.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.data.stereo import camera_info_message
    >>> P = np.hstack([np.eye(3), np.zeros((3, 1))])
    >>> msg = camera_info_message(P, stamp_ns=1_500_000_000, frame_id="left_camera_optical_frame")
    >>> msg.header.stamp.sec, msg.header.stamp.nanosec, msg.width, msg.height
    (1, 500000000, 640, 480)
    >>> msg.k.tolist() == np.eye(3).ravel().tolist(), msg.distortion_model, list(msg.d)
    (True, 'plumb_bob', [0.0, 0.0, 0.0, 0.0, 0.0])
    """
    from sensor_msgs.msg import CameraInfo

    from tri_node.pipeline import ns_to_stamp

    # New arrays: the message owns them, as a received one does.
    arrays = camera_info_fields(P, K=K, R=R, D=D, distortion_model=distortion_model)
    msg = CameraInfo()
    msg.header.stamp.sec, msg.header.stamp.nanosec = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.width, msg.height = int(size[0]), int(size[1])
    msg.distortion_model = distortion_model
    msg.d = arrays.d.tolist()
    msg.k = arrays.k
    msg.r = arrays.r
    msg.p = arrays.p
    return msg
