"""The protocol of Hartley & Sturm (CVIU 1997, sections 6-8), fixed before any run.

* Scenes (section 6): Configuration 1 -- the corridor, cameras one unit apart looking along the
  baseline, 50 points in a ball of radius 0.05 centred on the baseline 0.15 ("near") or 0.55
  ("far") units in front of the front camera, ``K = diag(700, 700, 1)`` -- and Configuration 2
  (nearly parallel aerial cameras), from :mod:`tri_node.data.scenes` (:data:`SCENARIOS`,
  :func:`build_scene`). The 50 points and the cameras are drawn once per scene; each noise
  level then has ``trials`` independent noise draws.
* Every method of :data:`~tri_node.triangulation.METHODS` in the three :data:`FRAMES`:
  Euclidean (no change), affine and projective, the transformation ``H`` chosen so that
  camera 0 becomes ``(I | 0)`` (section 6); the projective one also sends to infinity a plane
  :data:`PLANE_FACTOR` times the scene's extent away. The non-convergence study adds the
  ``canonical`` frame of the fundamental matrix (:data:`CONVERGENCE_FRAMES`), and the real data
  are triangulated in a canonical frame whose plane at infinity is placed as the projective
  one's (at least :data:`PLANE_CLEARANCE` times the extent from every point and camera centre).
* Noise levels :data:`FULL_SIGMAS` (the reduced ``--quick`` run: :data:`QUICK_SIGMAS`), trials,
  points and the seed in :class:`Settings`; one seed fixes every random draw of a run
  (:func:`generators`).
* The decision rules of the claims table, :data:`CRITERIA`, taken from the paper's wording, and
  the paper's section 8 table of relative times, :data:`PAPER_RELATIVE_TIMES`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tri_node.data import scenes

__all__ = [
    "C1_DISTANCE",
    "CONVERGENCE_FRAMES",
    "CRITERIA",
    "DEFAULT_SEED",
    "FRAMES",
    "FULL_SIGMAS",
    "ITERATIVE",
    "LABELS",
    "OPENCV_CASES",
    "PAPER_METHODS",
    "PAPER_RELATIVE_TIMES",
    "PLANE_CLEARANCE",
    "PLANE_FACTOR",
    "QUICK_SIGMAS",
    "SCENARIOS",
    "Settings",
    "build_scene",
    "generators",
]

#: The frames of section 6, in the order they are reported.
FRAMES: tuple[str, ...] = ("euclidean", "affine", "projective")
#: The frames of the non-convergence study: those of section 6 and ``canonical``, the camera
#: pair ``(I | 0), ([e1]_x F + e1 v^T | e1)`` of the cameras' fundamental matrix with ``v`` drawn
#: from N(0, 1) (a projective reconstruction from F, as on real data, with no care where its
#: plane at infinity falls).
CONVERGENCE_FRAMES: tuple[str, ...] = (*FRAMES, "canonical")
#: The seven methods of the paper (section 5), in the order of its section 8 table.
PAPER_METHODS: tuple[str, ...] = (
    "polynomial",
    "linear_eigen",
    "iterative_eigen",
    "midpoint",
    "poly_abs",
    "linear_ls",
    "iterative_ls",
)
#: The two iterative methods, which may stop before they converge (section 5.2).
ITERATIVE: tuple[str, ...] = ("iterative_eigen", "iterative_ls")
#: Display name of every method and timed case.
LABELS: dict[str, str] = {
    "polynomial": "Polynomial",
    "poly_abs": "Poly-Abs",
    "linear_eigen": "Linear-Eigen",
    "linear_ls": "Linear-LS",
    "iterative_eigen": "Iterative-Eigen",
    "iterative_ls": "Iterative-LS",
    "midpoint": "Midpoint",
    "lindstrom": "Lindstrom (not in paper)",
    "opencv_optimal": "OpenCV correctMatches + triangulatePoints",
    "opencv_linear": "OpenCV triangulatePoints alone",
}
#: Section 8: "approximate relative speeds", which are relative *times* (Poly-Abs, the slowest,
#: has the largest number; the text calls Iterative-LS "about three times as fast" as
#: Polynomial).
PAPER_RELATIVE_TIMES: dict[str, float] = {
    "polynomial": 14.0,
    "linear_eigen": 3.0,
    "iterative_eigen": 5.0,
    "midpoint": 2.0,
    "poly_abs": 30.0,
    "linear_ls": 2.0,
    "iterative_ls": 3.0,
}
#: The OpenCV pipelines timed next to the methods.
OPENCV_CASES: tuple[str, ...] = ("opencv_optimal", "opencv_linear")

#: The scenes of section 6: name -> (title, configuration).
SCENARIOS: dict[str, tuple[str, str]] = {
    "c1_near": ("Configuration 1, near points (0.15)", "configuration_1"),
    "c1_far": ("Configuration 1, far points (0.55)", "configuration_1"),
    "c2": ("Configuration 2 (aerial)", "configuration_2"),
}
#: Distance of the point ball in front of the front camera (units) of each Configuration 1 scene.
C1_DISTANCE: dict[str, float] = {"c1_near": 0.15, "c1_far": 0.55}

#: Noise levels of the full run (pixels per axis).
FULL_SIGMAS: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0)
#: Noise levels of the reduced ``--quick`` run (pixels per axis).
QUICK_SIGMAS: tuple[float, ...] = (0.0, 1.0, 2.0, 5.0, 10.0)

#: The decision rules of the claims table, fixed from the paper's wording before any run.
CRITERIA: dict[str, float] = {
    # "close", "almost the same", "almost indistinguishable": max/min of the curves <= 1.2;
    # "close to the Polynomial method" (Graph 9): no worse than 1.2x Polynomial (one-sided).
    "close_ratio": 1.2,
    # "far below", "far worse", "very bad": at least 3x.
    "far_ratio": 3.0,
    # "exactly invariant", "superimposed": max relative difference of the curves < 1e-6.
    "exact_rtol": 1e-6,
    # "off scale": more than 10x the Polynomial method's 3D error.
    "off_scale_ratio": 10.0,
    # "clearly better": at least 2x.
    "clear_ratio": 2.0,
    # "several thousands of points per second": >= 2000 for every method.
    "min_points_per_s": 2000.0,
    # "the relative speeds of section 8": Spearman rank correlation with the paper's table.
    "min_rank_correlation": 0.5,
    # Non-convergence "about 1 %" ... "perhaps 5 %": same order of magnitude, 0.1 % to 10 %.
    "nonconv_low": 0.001,
    "nonconv_high": 0.10,
    # Section 5.2: "one stops when the change in the weights is small. Exactly when to stop is
    # not critical": converged when the ratio of the two weights changes by at most 1e-3 within
    # the 10 iterations (the core's own rule, 1e-10, is reported beside it).
    "paper_rtol": 1e-3,
    # "non-convergence is not a problem" away from the epipoles: below 0.1 %.
    "nonconv_negligible": 0.001,
}

#: The plane sent to infinity by the projective frame lies this many times the scene's extent
#: (largest distance from camera 0's centre to a point or to camera 1's centre) away from
#: camera 0's centre, in a random direction: a genuinely projective change that leaves every
#: point and both cameras finite.
PLANE_FACTOR = 2.0
#: Such a plane is at least this many times the extent from every point and camera centre
#: (``PLANE_FACTOR - 1``): the distance the real-data frame is checked against.
PLANE_CLEARANCE = PLANE_FACTOR - 1.0

#: Seed of a run unless ``--seed`` says otherwise.
DEFAULT_SEED = 1997


@dataclass(frozen=True, kw_only=True)
class Settings:
    """The knobs of one run.

    Attributes
    ----------
    sigmas_px : tuple of float
        Noise levels (pixels, standard deviation per image axis), ascending, starting at 0.
    trials : int
        Noise draws per noise level (the paper: 100).
    points : int
        Points per scene (the paper: 50).
    real_runs : int
        Noise draws per noise level on the real data (the paper: 10).
    timing_points : int
        Points per timed call (Configuration 1, near).
    timing_repeats : int
        Timed calls per case; the median is reported.
    seed : int
        Seed of everything random; the same seed gives the same result CSVs.
    quick : bool
        Whether this is the reduced ``--quick`` run.
    """

    sigmas_px: tuple[float, ...]
    trials: int
    points: int = 50
    real_runs: int
    timing_points: int
    timing_repeats: int
    seed: int = DEFAULT_SEED
    quick: bool = False

    def __post_init__(self) -> None:
        """Validate the settings."""
        s = self.sigmas_px
        if not s or any(not math.isfinite(v) or v < 0 for v in s) or list(s) != sorted(s):
            raise ValueError(f"sigmas_px must be ascending finite values >= 0, got {s!r}")
        for name in ("trials", "points", "real_runs", "timing_points", "timing_repeats"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")

    @classmethod
    def full(cls, *, seed: int = DEFAULT_SEED) -> Settings:
        """Return the paper's protocol: 100 trials, 50 points, 10 real-data runs."""
        return cls(
            sigmas_px=FULL_SIGMAS,
            trials=100,
            real_runs=10,
            timing_points=100_000,
            timing_repeats=5,
            seed=seed,
        )

    @classmethod
    def reduced(cls, *, seed: int = DEFAULT_SEED) -> Settings:
        """Return the reduced protocol of ``--quick``: 20 trials at 5 noise levels."""
        return cls(
            sigmas_px=QUICK_SIGMAS,
            trials=20,
            real_runs=3,
            timing_points=10_000,
            timing_repeats=3,
            seed=seed,
            quick=True,
        )


def build_scene(name: str, points: int, rng: np.random.Generator) -> scenes.Scene:
    """Draw the noise-free scene ``name`` of :data:`SCENARIOS` with ``points`` points."""
    if name in C1_DISTANCE:
        return scenes.configuration_1(rng, n=points, distance=C1_DISTANCE[name], sigma=0.0)
    if name == "c2":
        return scenes.configuration_2(rng, n=points, sigma=0.0)
    raise ValueError(f"scenario must be one of {tuple(SCENARIOS)}, got {name!r}")


def generators(seed: int) -> dict[str, np.random.Generator]:
    """Return independent generators for the parts of a run, fixed by ``seed``.

    One per key of :data:`SCENARIOS`, then ``timing``, ``real`` and one ``canonical_<scenario>``
    per scenario (the ``v`` of its canonical frame), spawned in that order from
    ``numpy.random.SeedSequence(seed)``: a part draws the same numbers whatever else runs.
    """
    names = (*SCENARIOS, "timing", "real", *(f"canonical_{s}" for s in SCENARIOS))
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {name: np.random.default_rng(child) for name, child in zip(names, children, strict=True)}
