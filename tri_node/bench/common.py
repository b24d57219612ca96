"""What the benchmark suites share: their stereo scene, the machine they ran on, their options.

* :func:`make_scene`: the seeded 640x480 stereo rig every timing suite runs on (``bench core``,
  ``node``, ``frame`` and ``replay``), as a :class:`~tri_node.data.scenes.Scene`;
  :func:`head` takes its first N points.
* :class:`MachineInfo`: the CPU, the library versions and the thread limits, for the header
  of every report.
* The argument types :func:`parse_count` and :func:`parse_positive`, the ``--json`` option
  (:func:`add_json_option`, :func:`write_json`) and :func:`package_version`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
from dataclasses import dataclass, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tri_node.bench.cli import threads_limited
from tri_node.data.scenes import Scene

__all__ = [
    "IMAGE_SIZE",
    "MachineInfo",
    "add_json_option",
    "cpu_model",
    "head",
    "make_scene",
    "package_version",
    "parse_count",
    "parse_positive",
    "write_json",
]

FloatArray = NDArray[np.float64]

#: Image size (width, height) of the benchmark rig, pixels.
IMAGE_SIZE = (640, 480)


def _rotation(rotvec: FloatArray) -> FloatArray:
    """Rotation matrix, shape (3, 3), of the rotation vector ``rotvec`` (radians)."""
    R, _ = cv2.Rodrigues(rotvec.reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def _frozen(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


def make_scene(n: int, *, rng: np.random.Generator, sigma_px: float = 1.0) -> Scene:
    """Build the benchmarks' stereo scene.

    Parameters
    ----------
    n : int
        Number of points N.
    rng : numpy.random.Generator
        Source of the points and of the pixel noise.
    sigma_px : float, optional
        Standard deviation of the Gaussian noise on each pixel coordinate, in pixels.

    Returns
    -------
    tri_node.data.scenes.Scene
        Cameras ``K [I | 0]`` and ``K R [I | -c]`` of a 640x480 rig (f = 700 px, principal
        point at the centre), camera 1 0.2 m to the right of camera 0 and rotated by about 2
        degrees, the world frame being camera 0's; points (metres) uniform in image 0 at depths
        uniform in 2-20 m; ``x0``, ``x1`` their pixels with the noise, C-contiguous. Read-only
        arrays.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.bench.common import make_scene
    >>> scene = make_scene(4, rng=np.random.default_rng(0))
    >>> scene.x0.shape, scene.X.shape, bool((scene.X[:, 2] >= 2.0).all())
    ((4, 2), (4, 3), True)
    """
    K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
    R = _rotation(np.array([0.01, -0.03, 0.005]))
    centre1 = np.array([0.2, 0.0, 0.0])
    P0 = K @ np.hstack((np.eye(3), np.zeros((3, 1))))
    P1 = K @ R @ np.hstack((np.eye(3), -centre1[:, None]))
    width, height = IMAGE_SIZE
    pixels = np.column_stack((rng.uniform(0, width, n), rng.uniform(0, height, n), np.ones(n)))
    depth = rng.uniform(2.0, 20.0, n)
    X = (pixels @ np.linalg.inv(K).T) * depth[:, None]
    X_h = np.column_stack((X, np.ones(n)))

    def project(P: FloatArray) -> FloatArray:
        x = X_h @ P.T
        return np.asarray(x[:, :2] / x[:, 2:])

    true0, true1 = project(P0), project(P1)
    x0 = true0 + rng.normal(0.0, sigma_px, (n, 2))
    x1 = true1 + rng.normal(0.0, sigma_px, (n, 2))
    return Scene(
        P0=_frozen(P0),
        P1=_frozen(P1),
        X=_frozen(X),
        x0=_frozen(np.ascontiguousarray(x0)),
        x1=_frozen(np.ascontiguousarray(x1)),
        x0_true=_frozen(true0),
        x1_true=_frozen(true1),
        sigma=float(sigma_px),
    )


def head(scene: Scene, n: int) -> Scene:
    """Return ``scene`` restricted to its first ``n`` points (views, no copy)."""
    return replace(
        scene,
        X=scene.X[:n],
        x0=scene.x0[:n],
        x1=scene.x1[:n],
        x0_true=scene.x0_true[:n],
        x1_true=scene.x1_true[:n],
    )


@dataclass(frozen=True)
class MachineInfo:
    """Where a benchmark ran.

    Attributes
    ----------
    cpu : str
        CPU model.
    cpu_count : int
        Cores this process may run on.
    python, numpy, opencv : str
        Versions.
    platform : str
        Operating system and architecture.
    blas_threads_limited : bool
        Whether BLAS and the core's kernels were limited to one thread (see
        :data:`tri_node.bench.cli.THREAD_VARS`).
    """

    cpu: str
    cpu_count: int
    python: str
    numpy: str
    opencv: str
    platform: str
    blas_threads_limited: bool

    @classmethod
    def collect(cls) -> MachineInfo:
        """Describe this machine and the library versions."""
        return cls(
            cpu=cpu_model(),
            cpu_count=len(os.sched_getaffinity(0)),
            python=platform.python_version(),
            numpy=np.__version__,
            opencv=cv2.__version__,
            platform=platform.platform(),
            blas_threads_limited=threads_limited(),
        )


def cpu_model() -> str:
    """Return the CPU model from /proc/cpuinfo, or what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_version(package: str) -> str:
    """Return the installed version of ``package``, or ``"unknown"``."""
    try:
        return version(package)
    except PackageNotFoundError:
        return "unknown"


def parse_count(text: str) -> int:
    """Parse a count such as ``1000``, ``1e5`` or ``10_000`` (argparse type).

    Raises
    ------
    argparse.ArgumentTypeError
        Unless ``text`` is an integer >= 1.
    """
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if not value.is_integer() or value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return int(value)


def parse_positive(text: str) -> float:
    """Parse a finite positive number (argparse type).

    Raises
    ------
    argparse.ArgumentTypeError
        Unless ``text`` is a finite number > 0.
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def add_json_option(parser: argparse.ArgumentParser, what: str = "the results") -> None:
    """Add ``--json PATH`` (``args.json``: a Path or None) to ``parser``."""
    parser.add_argument("--json", type=Path, metavar="PATH", help=f"also write {what} here")


def write_json(path: Path, payload: Any, *, indent: int = 2) -> None:
    """Write ``payload`` as JSON to ``path``, creating its folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=indent) + "\n")
