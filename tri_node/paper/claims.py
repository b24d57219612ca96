"""The paper's claims, each decided PASS or FAIL from the numbers of a run.

The decision rules are :data:`~tri_node.paper.settings.CRITERIA`, fixed from the paper's
wording before any run; :func:`evaluate_claims` applies them to the synthetic, timing and
real-data results.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tri_node.paper.real import RealResults
from tri_node.paper.settings import (
    CRITERIA,
    FRAMES,
    ITERATIVE,
    LABELS,
    PAPER_METHODS,
    PAPER_RELATIVE_TIMES,
)
from tri_node.paper.synthetic import SyntheticResults
from tri_node.paper.timing import TimingRow, rank_correlation
from tri_node.triangulation import METHODS

__all__ = ["HIGH_NOISE_PX", "Claim", "evaluate_claims", "sci"]

Array = NDArray[np.float64]

#: Noise levels from this one up (pixels) are "high noise": claim 8b reports the medians there.
HIGH_NOISE_PX = 5.0


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims, checked against this run.

    Attributes
    ----------
    number : str
        Its number in the report ("1" ... "10", "8b").
    text : str
        The claim, in the paper's words where possible, with the graph it refers to.
    criterion : str
        The decision rule (from :data:`~tri_node.paper.settings.CRITERIA`).
    measured : str
        The numbers the decision was made on.
    status : str
        ``PASS``, ``FAIL`` or ``SKIPPED``.
    """

    number: str
    text: str
    criterion: str
    measured: str
    status: str


def _status(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _rel_diff(a: Array, b: Array) -> float:
    """Largest ``|a - b| / max(|a|, |b|)`` over the entries (0 where both are 0)."""
    num = np.abs(a - b)
    den = np.maximum(np.abs(a), np.abs(b))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(den > 0, num / den, 0.0)
    r = np.where(np.isnan(r), np.inf, r)  # inf - inf: not comparable
    return float(np.max(r)) if r.size else math.nan


def _spread(curves: Iterable[Array]) -> Array:
    """Return max / min over the methods at each noise level."""
    stack = np.vstack(list(curves))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(stack.max(axis=0) / stack.min(axis=0), dtype=np.float64)


def _fmt(v: float) -> str:
    return f"{v:.3g}"


def sci(v: float) -> str:
    """Format a tolerance as ``1e-3``."""
    mantissa, exponent = f"{v:.0e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def evaluate_claims(
    syn: SyntheticResults, timing: Sequence[TimingRow], real: RealResults | None
) -> tuple[Claim, ...]:
    """Decide every claim of the table from the numbers of a run.

    Only noise levels above 0 enter the comparisons (at 0 every error is rounding noise).

    Parameters
    ----------
    syn : SyntheticResults
        Must include the ``c1_near``, ``c1_far`` and ``c2`` scenarios and the paper's methods.
    timing : sequence of TimingRow
        Output of :func:`run_timing`.
    real : RealResults or None
        Output of :func:`run_real`; None or a skipped result marks claim 8 SKIPPED.

    Returns
    -------
    tuple of Claim
        In report order.
    """
    c = CRITERIA
    pos = syn.sigmas > 0
    sig = syn.sigmas[pos]

    def cur(scenario: str, frame: str, method: str, column: str = "err3d") -> Array:
        return syn.curve(scenario, frame, method, column)[pos]

    def frame_diff(
        method: str, frame: str, columns: Sequence[str] = ("err2d_px", "err3d")
    ) -> float:
        # Largest relative difference between the near-point curves in the Euclidean frame and
        # in ``frame``, over ``columns``.
        return max(
            _rel_diff(cur("c1_near", "euclidean", method, col), cur("c1_near", frame, method, col))
            for col in columns
        )

    claims: list[Claim] = []

    # 1. Euclidean 3D error: all methods close (Graphs 1-2).
    spreads = {
        s: _spread(cur(s, "euclidean", m) for m in PAPER_METHODS) for s in ("c1_near", "c1_far")
    }
    worst = {s: float(v.max()) for s, v in spreads.items()}
    claims.append(
        Claim(
            "1",
            "Euclidean 3D error: all methods perform almost equally (Graphs 1-2, near and far).",
            f"max/min over the 7 methods <= {c['close_ratio']} at every σ > 0, near and far",
            f"largest max/min: near {_fmt(worst['c1_near'])}, far {_fmt(worst['c1_far'])}",
            _status(all(v <= c["close_ratio"] for v in worst.values())),
        )
    )

    # 2. Euclidean 2D error, near: the good four close, the bad three far above (Graph 3).
    good = ("poly_abs", "polynomial", "iterative_ls", "iterative_eigen")
    bad = ("linear_eigen", "linear_ls", "midpoint")
    g = np.vstack([cur("c1_near", "euclidean", m, "err2d_px") for m in good])
    b = np.vstack([cur("c1_near", "euclidean", m, "err2d_px") for m in bad])
    good_spread = float((g.max(axis=0) / g.min(axis=0)).max())
    gap = float((b.min(axis=0) / g.max(axis=0)).min())
    claims.append(
        Claim(
            "2",
            "Euclidean 2D error, near points: Poly-Abs, Polynomial, Iterative-LS and "
            "Iterative-Eigen almost indistinguishable, Linear-Eigen, Linear-LS and Midpoint "
            "very bad (Graph 3).",
            f"good four: max/min <= {c['close_ratio']}; bad three: min(bad) >= "
            f"{c['far_ratio']} x max(good); at every σ > 0",
            f"good four max/min {_fmt(good_spread)}; smallest min(bad)/max(good) {_fmt(gap)}",
            _status(good_spread <= c["close_ratio"] and gap >= c["far_ratio"]),
        )
    )

    # 3. Projective invariance: Polynomial exactly, Iterative-Eigen almost (Graph 4).
    poly_diff = frame_diff("polynomial", "projective")
    ie_diff = frame_diff("iterative_eigen", "projective", ("err2d_converged_px",))
    claims.append(
        Claim(
            "3",
            "Polynomial is exactly projective invariant (Euclidean and projective curves "
            "superimposed); Iterative-Eigen almost (Graph 4, 2D error, non-converged ignored).",
            f"Polynomial: max relative difference of the 2D and 3D curves < {c['exact_rtol']:g}; "
            f"Iterative-Eigen 2D curves: max relative difference <= {c['close_ratio'] - 1:.2g}",
            f"Polynomial {poly_diff:.2e}; Iterative-Eigen {ie_diff:.3g}",
            _status(poly_diff < c["exact_rtol"] and ie_diff <= c["close_ratio"] - 1),
        )
    )

    # 4. Projective 2D error: Poly-Abs and Polynomial best, iterative close, others far worse.
    proj2 = {m: cur("c1_near", "projective", m, "err2d_px") for m in PAPER_METHODS}
    others = [m for m in PAPER_METHODS if m not in ("polynomial", "poly_abs")]
    best_all = np.vstack(list(proj2.values())).min(axis=0)
    best_opt = np.minimum(proj2["polynomial"], proj2["poly_abs"])
    best_other = np.vstack([proj2[m] for m in others]).min(axis=0)
    opt_spread = float((np.maximum(proj2["polynomial"], proj2["poly_abs"]) / best_all).max())
    it_ratio = float(max((proj2[m] / proj2["polynomial"]).max() for m in ITERATIVE))
    far = float((np.vstack([proj2[m] for m in bad]).min(axis=0) / proj2["polynomial"]).min())
    ok4 = (
        bool(np.all(best_opt <= best_other))
        and opt_spread <= c["close_ratio"]
        and it_ratio <= c["close_ratio"]
        and far >= c["far_ratio"]
    )
    claims.append(
        Claim(
            "4",
            "Projective 2D error, near points: Poly-Abs and Polynomial best, Iterative-Eigen and "
            "Iterative-LS almost as good, Linear-Eigen, Linear-LS and Midpoint far worse "
            "(Graphs 5-6).",
            f"the best curve is Polynomial or Poly-Abs and both are within {c['close_ratio']} x "
            f"the best; iterative <= {c['close_ratio']} x Polynomial; linear and Midpoint >= "
            f"{c['far_ratio']} x Polynomial; at every σ > 0",
            f"best is optimal at all σ: {bool(np.all(best_opt <= best_other))}; optimal/best "
            f"<= {_fmt(opt_spread)}; iterative/Polynomial <= {_fmt(it_ratio)}; "
            f"bad/Polynomial >= {_fmt(far)}",
            _status(ok4),
        )
    )

    # 5. Projective 3D error: Midpoint off scale from 1 px (Graph 7).
    ge1 = sig >= 1.0
    mid = cur("c1_near", "projective", "midpoint")[ge1]
    poly = cur("c1_near", "projective", "polynomial")[ge1]
    ratio5 = mid / poly
    claims.append(
        Claim(
            "5",
            "Projective 3D error, near points: the Midpoint method goes off scale already for "
            "a noise of one pixel (Graph 7).",
            f"Midpoint >= {c['off_scale_ratio']:g} x Polynomial at every σ >= 1 px",
            f"Midpoint/Polynomial: {_fmt(float(ratio5[0]))} at {sig[ge1][0]:g} px, smallest "
            f"{_fmt(float(ratio5.min()))}",
            _status(bool(ratio5.size) and bool(np.all(ratio5 >= c["off_scale_ratio"]))),
        )
    )

    # 6. Affine invariance: Iterative-LS exactly, Iterative-Eigen not (Graph 8).
    ils = frame_diff("iterative_ls", "affine")
    iev = frame_diff("iterative_eigen", "affine")
    claims.append(
        Claim(
            "6",
            "Iterative-LS is precisely affine invariant, Iterative-Eigen is not (but almost) "
            "(Graph 8).",
            f"Iterative-LS: max relative difference of the Euclidean and affine 2D and 3D "
            f"curves < {c['exact_rtol']:g}; Iterative-Eigen: >= {c['exact_rtol']:g}",
            f"Iterative-LS {ils:.2e}; Iterative-Eigen {iev:.3g}",
            _status(ils < c["exact_rtol"] and iev >= c["exact_rtol"]),
        )
    )

    # 7. Timing (section 8).
    by_case = {t.case: t for t in timing}
    slowest = min(by_case[m].points_per_s for m in METHODS if m in by_case)
    have = [m for m in PAPER_METHODS if m in by_case]
    rho = rank_correlation(
        [by_case[m].median_s for m in have], [PAPER_RELATIVE_TIMES[m] for m in have]
    )
    claims.append(
        Claim(
            "7",
            "Relative speeds as in section 8, and all methods process several thousands of "
            "points per second.",
            f"every method >= {c['min_points_per_s']:g} points/s; Spearman rank correlation of "
            f"the relative times with the paper's >= {c['min_rank_correlation']}",
            f"slowest method {slowest:,.0f} points/s; rank correlation {rho:.2f}",
            _status(slowest >= c["min_points_per_s"] and rho >= c["min_rank_correlation"]),
        )
    )

    # 8. Real data (Graph 9).
    real_text = {
        "8": "Real data: Polynomial clearly better than Midpoint in the projective frame "
        "(Graph 9).",
        "8b": "Real data: Linear-LS, Linear-Eigen, Iterative-LS and Iterative-Eigen close to "
        "Polynomial (Graph 9).",
    }
    if real is None or real.skipped:
        reason = real.skipped if real is not None else "skipped: no real data"
        for number, text in real_text.items():
            claims.append(Claim(number, text, "-", reason, "SKIPPED"))
    else:
        rpos = real.sigmas > 0
        rp = real.curve("polynomial")[rpos]
        ratio8 = real.curve("midpoint")[rpos] / rp
        claims.append(
            Claim(
                "8",
                real_text["8"],
                f"mean 3D error of Midpoint >= {c['clear_ratio']:g} x Polynomial at every σ > 0",
                f"smallest Midpoint/Polynomial {_fmt(float(ratio8.min()))}",
                _status(bool(ratio8.size) and bool(np.all(ratio8 >= c["clear_ratio"]))),
            )
        )
        near = ("linear_ls", "linear_eigen", "iterative_ls", "iterative_eigen")
        means = {m: real.curve(m)[rpos] / rp for m in near}
        worst_m = max(near, key=lambda m: float(means[m].max()))
        r8b = float(means[worst_m].max())
        at = float(real.sigmas[rpos][int(np.argmax(means[worst_m]))])
        l8b = float(min(means[m].min() for m in near))
        high = real.sigmas[rpos] >= HIGH_NOISE_PX
        rpm = real.curve("polynomial", "err3d_median")[rpos]
        medians = [real.curve(m, "err3d_median")[rpos][high] / rpm[high] for m in near]
        med = (
            f"; medians at σ >= {HIGH_NOISE_PX:g} px: {float(min(r.min() for r in medians)):.3f}"
            f" to {float(max(r.max() for r in medians)):.3f} x Polynomial's"
            if high.any()
            else ""
        )
        claims.append(
            Claim(
                "8b",
                real_text["8b"],
                f"mean 3D error of each no worse than {c['close_ratio']} x Polynomial's at every "
                "σ > 0 (one-sided: the sentence says they are not much worse than the optimal "
                "method)",
                f"mean ratio to Polynomial at most {r8b:.3f} ({LABELS[worst_m]}, {at:g} px), "
                f"at least {l8b:.3f}{med}",
                _status(bool(rpos.any()) and r8b <= c["close_ratio"]),
            )
        )

    # 9. Non-convergence near the epipoles, in the projective frame (Graph 4's).
    above = sig > 2.0

    def rate(frame: str, method: str, column: str) -> float:
        return float(syn.convergence_curve("c1_near", frame, method, column)[pos][above].mean())

    paper_rates = {m: rate("projective", m, "nonconverged_rate_paper") for m in ITERATIVE}
    strict = {m: rate("projective", m, "nonconverged_rate") for m in ITERATIVE}
    canon = {m: rate("canonical", m, "nonconverged_rate_paper") for m in ITERATIVE}

    def listed(rates: dict[str, float]) -> str:
        return ", ".join(f"{LABELS[m]} {v:.2%}" for m, v in rates.items())

    claims.append(
        Claim(
            "9",
            "Iterative-LS and Iterative-Eigen fail to converge near the epipoles about 1 % of "
            "the time above 2 px (perhaps 5 %) (Graph 4, section 5.2).",
            f"for each, the mean rate over σ > 2 px in the projective frame (near points) is in "
            f"[{c['nonconv_low']:.1%}, {c['nonconv_high']:.0%}], stopping as the paper does "
            f"when the weights' ratio changes by at most {sci(c['paper_rtol'])} within 10 "
            "iterations",
            f"paper's stop: {listed(paper_rates)}; the core's stop (1e-10): {listed(strict)}; "
            f"canonical frame of F, paper's stop: {listed(canon)}",
            _status(
                bool(above.any())
                and all(c["nonconv_low"] <= v <= c["nonconv_high"] for v in paper_rates.values())
            ),
        )
    )

    # 10. Configuration 2 is benign.
    worst_rate = max(
        float(cur("c2", f, m, "nonconverged_rate").max()) for m in ITERATIVE for f in FRAMES
    )
    spread2 = float(_spread(cur("c2", "euclidean", m) for m in PAPER_METHODS).max())
    claims.append(
        Claim(
            "10",
            "Configuration 2 is benign: most methods work well and non-convergence is not a "
            "problem away from the epipoles (section 6, Graph 4).",
            f"Euclidean 3D max/min over the 7 methods <= {c['close_ratio']}; iterative "
            f"non-convergence < {c['nonconv_negligible']:.1%} in every frame, at every σ",
            f"max/min {_fmt(spread2)}; worst non-convergence {worst_rate:.2%}",
            _status(spread2 <= c["close_ratio"] and worst_rate < c["nonconv_negligible"]),
        )
    )
    return tuple(claims)
