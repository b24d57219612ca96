"""Stereo feature matching with OpenCV, free of ROS: two images in, pixel correspondences out.

:func:`match_stereo` detects keypoints in both images (SIFT by default, ORB as an option),
matches their descriptors with a brute-force two-nearest-neighbour search, keeps the matches
that pass Lowe's ratio test and, when a fundamental matrix is given, those whose pixels lie
within ``epipolar_threshold`` pixels of each other's epipolar line. The result is what the
matches schema carries: ``x0``, ``x1`` (pixels in the left and right image), an ``id`` per match
and a ``score`` in [0, 1] (``1 - d1 / d2`` of the ratio test: higher is more distinctive).
:func:`sample_rgb` gives each match the colour of its left pixel, packed as the ``rgb`` field
of PCL and RViz (the uint32 ``0x00RRGGBB`` stored in a FLOAT32 field); :func:`unpack_rgb`
splits such a field back into its channels.

Images come as numpy arrays (``msg_adapters.image_array`` reads a ``sensor_msgs/Image``). The
``feature_matcher_node`` (:mod:`tri_node.matching.node`) and the
Middlebury bag maker (:mod:`tri_node.data.middlebury`) call this module; neither repeats any of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, get_args

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DETECTORS",
    "Detector",
    "MatchResult",
    "MatcherConfig",
    "epipolar_distance",
    "match_extra",
    "match_stereo",
    "sample_rgb",
    "to_gray",
    "unpack_rgb",
]

Detector = Literal["sift", "orb"]
#: Detectors :class:`MatcherConfig` accepts.
DETECTORS: tuple[str, ...] = get_args(Detector)

#: Keypoints ORB keeps when ``max_features`` is 0 (OpenCV's own default, 500, is too few).
ORB_DEFAULT_FEATURES = 5000


@dataclass(frozen=True, kw_only=True)
class MatcherConfig:
    """Options of :func:`match_stereo`; the matcher node's parameters map onto these fields.

    Attributes
    ----------
    detector : {"sift", "orb"}
        Keypoint detector and descriptor. SIFT descriptors are compared with the L2 norm, ORB's
        with the Hamming distance.
    ratio : float
        Lowe's ratio test: a match is kept if its descriptor distance is below ``ratio`` times
        that of the second-best candidate; in (0, 1].
    max_features : int
        Keypoints kept per image, strongest first; 0 keeps all (SIFT) or 5000 (ORB).
    epipolar_threshold : float
        With a fundamental matrix: largest distance (pixels) of either pixel from the epipolar
        line of the other; 0 disables the gate.
    """

    detector: str = "sift"
    ratio: float = 0.75
    max_features: int = 0
    epipolar_threshold: float = 2.0

    def __post_init__(self) -> None:
        """Check every option; raise ValueError naming the expected and the actual value."""
        if self.detector not in DETECTORS:
            raise ValueError(
                f"detector must be one of {', '.join(DETECTORS)}, got {self.detector!r}"
            )
        if not _is_real(self.ratio) or not 0.0 < float(self.ratio) <= 1.0:
            raise ValueError(f"ratio must be a number in (0, 1], got {self.ratio!r}")
        if (
            isinstance(self.max_features, bool)
            or not isinstance(self.max_features, (int, np.integer))
            or self.max_features < 0
        ):
            raise ValueError(f"max_features must be an integer >= 0, got {self.max_features!r}")
        if not _is_real(self.epipolar_threshold) or not (
            np.isfinite(self.epipolar_threshold) and self.epipolar_threshold >= 0
        ):
            raise ValueError(
                f"epipolar_threshold must be a finite number >= 0 (pixels), got "
                f"{self.epipolar_threshold!r}"
            )


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


@dataclass(frozen=True, eq=False)
class MatchResult:
    """Correspondences found by :func:`match_stereo`.

    Attributes
    ----------
    x0 : ndarray, shape (N, 2)
        Keypoint positions in the left image (pixels, OpenCV convention: the centre of the
        top-left pixel is (0, 0)).
    x1 : ndarray, shape (N, 2)
        Matching keypoint positions in the right image (pixels).
    score : ndarray of float32, shape (N,)
        ``1 - d1 / d2`` of the ratio test, in [0, 1]; higher is more distinctive.
    distance : ndarray of float32, shape (N,)
        Descriptor distance of the match (L2 for SIFT, Hamming for ORB).
    keypoints : tuple of int
        Keypoints detected in the left and the right image.
    n_ratio : int
        Matches that passed the ratio test (before the epipolar gate).
    """

    x0: NDArray[np.float64]
    x1: NDArray[np.float64]
    score: NDArray[np.float32]
    distance: NDArray[np.float32]
    keypoints: tuple[int, int]
    n_ratio: int

    def __len__(self) -> int:
        """Return the number of matches N."""
        return int(self.x0.shape[0])


def to_gray(image: NDArray[Any], *, bgr: bool = False) -> NDArray[np.uint8]:
    """Convert an image to 8-bit grayscale for the detectors.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
        uint8 (or uint16, scaled by 1/257) pixels; three channels are RGB unless ``bgr``.
    bgr : bool, optional
        The channels are in BGR order.

    Returns
    -------
    ndarray of uint8, shape (H, W)
        Luma (ITU-R BT.601 weights, as ``cv2.cvtColor``).

    Raises
    ------
    ValueError
        For any other shape or dtype.
    """
    a = np.asarray(image)
    if a.dtype == np.uint16:
        a = (a // 257).astype(np.uint8)
    if a.dtype != np.uint8:
        raise ValueError(f"image must have dtype uint8 or uint16, got {a.dtype}")
    if a.ndim == 2:
        return np.ascontiguousarray(a)
    if a.ndim == 3 and a.shape[2] == 3:
        code = cv2.COLOR_BGR2GRAY if bgr else cv2.COLOR_RGB2GRAY
        return np.asarray(cv2.cvtColor(np.ascontiguousarray(a), code), dtype=np.uint8)
    raise ValueError(f"image must have shape (H, W) or (H, W, 3), got {a.shape}")


def epipolar_distance(
    F: NDArray[np.floating], x0: NDArray[np.floating], x1: NDArray[np.floating]
) -> NDArray[np.float64]:
    """Largest distance of a pixel from the epipolar line of its partner.

    For ``x1^T F x0 = 0`` the line of ``x0`` in image 1 is ``F x0`` and that of ``x1`` in
    image 0 is ``F^T x1``; the result is the larger of the two point-line distances.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix with ``x1^T F x0 = 0``.
    x0, x1 : ndarray, shape (N, 2)
        Pixels in image 0 and image 1.

    Returns
    -------
    ndarray, shape (N,)
        Distance in pixels (``inf`` where a line is undefined).
    """
    Fm = np.asarray(F, dtype=np.float64)
    if Fm.shape != (3, 3):
        raise ValueError(f"F must have shape (3, 3), got {Fm.shape}")
    a0 = np.asarray(x0, dtype=np.float64)
    a1 = np.asarray(x1, dtype=np.float64)
    if a0.ndim != 2 or a0.shape[1] != 2 or a0.shape != a1.shape:
        raise ValueError(f"x0 and x1 must both have shape (N, 2), got {a0.shape} and {a1.shape}")
    h0 = np.hstack([a0, np.ones((a0.shape[0], 1))])
    h1 = np.hstack([a1, np.ones((a1.shape[0], 1))])
    line1 = h0 @ Fm.T  # F x0, lines in image 1
    line0 = h1 @ Fm  # F^T x1, lines in image 0
    residual = np.abs(np.einsum("ni,ni->n", h1, line1))
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = residual / np.hypot(line1[:, 0], line1[:, 1])
        d0 = residual / np.hypot(line0[:, 0], line0[:, 1])
    out = np.fmax(d0, d1)
    return np.where(np.isnan(out), np.inf, out)


def _detector(config: MatcherConfig) -> tuple[Any, int]:
    if config.detector == "sift":
        # OpenCV's bundled stubs do not declare the feature factories.
        sift = cv2.SIFT_create(nfeatures=int(config.max_features))  # type: ignore[attr-defined]
        return sift, cv2.NORM_L2
    n = int(config.max_features) or ORB_DEFAULT_FEATURES
    return cv2.ORB_create(nfeatures=n), cv2.NORM_HAMMING  # type: ignore[attr-defined]


def match_stereo(
    image0: NDArray[Any],
    image1: NDArray[Any],
    *,
    config: MatcherConfig | None = None,
    F: NDArray[np.floating] | None = None,
) -> MatchResult:
    """Match features between a left and a right image.

    Parameters
    ----------
    image0, image1 : ndarray, shape (H, W) or (H, W, 3)
        Left and right image (uint8 or uint16; RGB when three channels). Their sizes may
        differ.
    config : MatcherConfig, optional
        Detector, ratio and epipolar threshold; default ``MatcherConfig()`` (SIFT, 0.75).
    F : ndarray, shape (3, 3), optional
        Fundamental matrix (``x1^T F x0 = 0``, pixels) for the epipolar gate; without it no
        gating is done.

    Returns
    -------
    MatchResult
        Matches in the order of the left keypoints (deterministic for given images).
    """
    cfg = MatcherConfig() if config is None else config
    gray0, gray1 = to_gray(image0), to_gray(image1)
    detector, norm = _detector(cfg)
    kp0, desc0 = detector.detectAndCompute(gray0, None)
    kp1, desc1 = detector.detectAndCompute(gray1, None)
    keypoints = (len(kp0), len(kp1))
    empty = MatchResult(
        x0=np.zeros((0, 2)),
        x1=np.zeros((0, 2)),
        score=np.zeros(0, dtype=np.float32),
        distance=np.zeros(0, dtype=np.float32),
        keypoints=keypoints,
        n_ratio=0,
    )
    if desc0 is None or desc1 is None or len(kp0) == 0 or len(kp1) < 2:
        return empty
    pairs = cv2.BFMatcher(norm).knnMatch(desc0, desc1, k=2)
    query, train, best, second = [], [], [], []
    for pair in pairs:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < cfg.ratio * n.distance:
            query.append(m.queryIdx)
            train.append(m.trainIdx)
            best.append(m.distance)
            second.append(n.distance)
    if not query:
        return empty
    pts0 = np.array([kp.pt for kp in kp0], dtype=np.float64)
    pts1 = np.array([kp.pt for kp in kp1], dtype=np.float64)
    x0, x1 = pts0[query], pts1[train]
    d1 = np.asarray(best, dtype=np.float64)
    d2 = np.asarray(second, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.where(d2 > 0, 1.0 - d1 / d2, 0.0)
    keep = np.ones(len(query), dtype=bool)
    if F is not None and cfg.epipolar_threshold > 0:
        keep = epipolar_distance(F, x0, x1) <= cfg.epipolar_threshold
    return MatchResult(
        x0=x0[keep],
        x1=x1[keep],
        score=np.clip(score[keep], 0.0, 1.0).astype(np.float32),
        distance=d1[keep].astype(np.float32),
        keypoints=keypoints,
        n_ratio=len(query),
    )


def match_extra(
    result: MatchResult, *, first_id: int = 0, rgb: NDArray[np.float32] | None = None
) -> NDArray[np.void]:
    """Build the per-match fields the matches cloud carries besides the pixels.

    Parameters
    ----------
    result : MatchResult
        Matches of one image pair.
    first_id : int, optional
        Id of the first match; the others follow in order.
    rgb : ndarray of float32, shape (N,), optional
        Packed colour of each match, as :func:`sample_rgb` gives it for the left image at
        ``result.x0``; stored bit for bit.

    Returns
    -------
    structured ndarray, shape (N,)
        Fields ``id`` (uint32) and ``score`` (float32), then ``rgb`` (float32) if given.

    Raises
    ------
    ValueError
        If ``rgb`` is not a float32 array of shape (N,).
    """
    names: list[tuple[str, Any]] = [("id", np.uint32), ("score", np.float32)]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (len(result),) or rgb.dtype != np.float32:
            raise ValueError(
                f"rgb must be a float32 array of shape ({len(result)},), got {rgb.dtype} of "
                f"shape {rgb.shape}"
            )
        names.append(("rgb", np.float32))
    extra = np.zeros(len(result), dtype=names)
    extra["id"] = np.arange(first_id, first_id + len(result), dtype=np.uint32)
    extra["score"] = result.score
    if rgb is not None:
        # Through a uint32 view: the values are bit patterns, not numbers.
        extra["rgb"].view(np.uint32)[...] = rgb.view(np.uint32)
    return extra


def sample_rgb(
    image: NDArray[Any], x: NDArray[np.floating], *, bgr: bool = False
) -> NDArray[np.float32]:
    """Colour of an image at pixels, packed as the ``rgb`` field of a point cloud.

    Each pixel position takes the colour of its nearest pixel: column ``floor(u + 0.5)``, row
    ``floor(v + 0.5)`` (OpenCV convention, the centre of the top-left pixel is (0, 0)). Nearest
    rather than bilinear because keypoints sit on corners and edges, where interpolation would
    blend the two sides into a colour the scene does not have; it is also what the ROS stereo
    and depth drivers do, and the sampled colour is exactly a pixel of the image.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
        The image (the left one for a matches cloud). Three channels are RGB unless ``bgr``;
        one channel is grey, giving R = G = B. uint8 is taken as is, uint16 (``mono16``) is
        scaled to 8 bits by 1/257 (as :func:`to_gray`: 65535 -> 255), and floating point
        (``32FC1``) is read as an intensity in [0, 1]: clipped to it, scaled by 255 and
        rounded, NaN giving black.
    x : ndarray, shape (N, 2)
        Pixel positions ``(u, v)``, finite, inside the image: -0.5 <= u < W - 0.5 and
        -0.5 <= v < H - 0.5.
    bgr : bool, optional
        The three channels are in BGR order (ignored for grey images).

    Returns
    -------
    ndarray of float32, shape (N,)
        The uint32 ``0x00RRGGBB`` of each pixel reinterpreted as float32, the convention of
        PCL's ``PointXYZRGB`` and of RViz's "RGB8" colour transformer. Such a float is
        positive and zero, denormal or tiny (below 2.36e-38), never NaN or infinite; it is a
        bit pattern, not a number, to be copied and never cast (:func:`unpack_rgb` reads it).

    Raises
    ------
    ValueError
        If the image has another shape or dtype, or ``x`` is not (N, 2), not finite or
        outside the image.

    Examples
    --------
    An orange pixel at row 1, column 2 of a black image, sampled at and near its centre:

    >>> import numpy as np
    >>> from tri_node.matching.matcher import sample_rgb
    >>> image = np.zeros((2, 3, 3), dtype=np.uint8)
    >>> image[1, 2] = (255, 128, 0)
    >>> rgb = sample_rgb(image, np.array([[2.0, 1.0], [1.6, 0.7], [0.4, 0.2]]))
    >>> rgb.dtype, [hex(bits) for bits in rgb.view(np.uint32)]
    (dtype('float32'), ['0xff8000', '0xff8000', '0x0'])

    A grey ``mono16`` image gives R = G = B, scaled to 8 bits:

    >>> grey = np.array([[65535, 25700]], dtype=np.uint16)
    >>> [hex(bits) for bits in sample_rgb(grey, np.array([[0.0, 0.0], [1.0, 0.0]])).view(np.uint32)]
    ['0xffffff', '0x646464']
    """
    a = np.asarray(image)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"image must have shape (H, W) or (H, W, 3), got {a.shape}")
    if a.dtype not in (np.uint8, np.uint16) and a.dtype.kind != "f":
        raise ValueError(f"image must have dtype uint8, uint16 or floating point, got {a.dtype}")
    pts = np.asarray(x, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"x must have shape (N, 2), got {pts.shape}")
    height, width = a.shape[:2]
    finite = np.isfinite(pts).all(axis=1)
    col = np.floor(pts[:, 0] + 0.5)
    row = np.floor(pts[:, 1] + 0.5)
    bad = ~finite | (col < 0) | (col >= width) | (row < 0) | (row >= height)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(
            f"x must be finite pixels inside the {width} x {height} image (-0.5 <= u < "
            f"{width - 0.5:g}, -0.5 <= v < {height - 0.5:g}), got ({pts[k, 0]:g}, "
            f"{pts[k, 1]:g}) at row {k}"
        )
    values = a[row.astype(np.intp), col.astype(np.intp)]
    if values.dtype == np.uint16:
        values = values // 257
    elif values.dtype.kind == "f":
        level = np.clip(values.astype(np.float64), 0.0, 1.0)
        values = np.rint(np.where(np.isnan(level), 0.0, level) * 255.0)
    channels = values.astype(np.uint32)
    if channels.ndim == 1:
        red = green = blue = channels
    else:
        red, green, blue = channels[:, 0], channels[:, 1], channels[:, 2]
        if bgr:
            red, blue = blue, red
    packed = (red << 16) | (green << 8) | blue
    return packed.view(np.float32)


def unpack_rgb(rgb: ArrayLike) -> NDArray[np.uint8]:
    """Split packed ``rgb`` field values into their red, green and blue channels.

    Parameters
    ----------
    rgb : array_like of float32 or uint32, shape (...)
        Values of an ``rgb`` field (the uint32 ``0x00RRGGBB`` reinterpreted as float32, as
        :func:`sample_rgb` packs them), or those bits as uint32. The top byte is ignored.

    Returns
    -------
    ndarray of uint8, shape (..., 3)
        R, G, B.

    Raises
    ------
    ValueError
        If ``rgb`` holds another dtype (a cast would change the bits).

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.matching.matcher import unpack_rgb
    >>> rgb = np.array([0xFF8000, 0x646464], dtype=np.uint32).view(np.float32)
    >>> unpack_rgb(rgb).tolist()
    [[255, 128, 0], [100, 100, 100]]
    """
    a = np.asarray(rgb)
    if a.dtype.kind not in "fu" or a.dtype.itemsize != 4:
        raise ValueError(f"rgb must hold float32 or uint32 values, got {a.dtype}")
    # A byte-order conversion (a big-endian field) is a byte swap, then the bits are read.
    bits = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("=")).view(np.uint32)
    out = np.empty((*bits.shape, 3), dtype=np.uint8)
    out[..., 0] = (bits >> 16) & 0xFF
    out[..., 1] = (bits >> 8) & 0xFF
    out[..., 2] = bits & 0xFF
    return out
