"""Tests of the replay's summary in bounded memory (``tri_node.bag.summary``).

The streaming median against ``np.median`` on seeded data of several distributions, with its
stated bound; the evaluation's matching of output and ground truth in any order, within its
window; the memory it holds as frames are added; and the summary of every bundled bag against
a direct computation from the clouds the replay wrote.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_bags import BUNDLED

from msg_adapters import read_points
from tri_node.bag import BagReader, BagWriter, messages, normalize_topic, replay, summary
from tri_node.bag.summary import (
    EXACT_VALUES,
    RELATIVE_ERROR,
    EvaluationBuilder,
    StreamingMedian,
    Summary,
)

#: The bound stated for every median below 2**128.
ABSOLUTE = 2.0**-127

Draw = Callable[[np.random.Generator, int], np.ndarray]

DISTRIBUTIONS: dict[str, Draw] = {
    "uniform": lambda rng, n: rng.random(n),
    "lognormal, heavy tails": lambda rng, n: rng.lognormal(0.0, 4.0, n),
    "abs cauchy": lambda rng, n: np.abs(rng.standard_cauchy(n)),
    "pareto": lambda rng, n: rng.pareto(0.7, n),
    "ties": lambda rng, n: rng.integers(0, 5, n) / 4.0,
    "mostly zeros": lambda rng, n: np.where(rng.random(n) < 0.7, 0.0, rng.random(n)),
    "half zeros": lambda rng, n: np.concatenate([np.zeros(n // 2), 1.0 + rng.random(n - n // 2)]),
    "tiny, below 2**-126": lambda rng, n: rng.random(n) * 1e-45,
    "tiny and normal": lambda rng, n: rng.random(n) * 10.0 ** rng.integers(-300, 3, n),
    "float32 pixels": lambda rng, n: rng.gamma(2.0, 0.3, n).astype(np.float32),
    "one value": lambda rng, n: np.full(n, 0.123456789),
}


def with_nonfinite(rng: np.random.Generator, values: np.ndarray) -> np.ndarray:
    """Scatter NaN, inf (and nothing else) into a copy of ``values``."""
    out = values.astype(np.float64 if values.dtype != np.float32 else np.float32)
    bad = rng.random(out.shape[0]) < 0.05
    out[bad] = rng.choice(np.array([np.nan, np.inf], dtype=out.dtype), int(np.count_nonzero(bad)))
    return out


def add_in_batches(sketch: StreamingMedian, values: np.ndarray, rng: np.random.Generator) -> None:
    start = 0
    while start < values.shape[0]:
        size = int(rng.integers(1, 3000))
        sketch.add(values[start : start + size])
        start += size


# --------------------------------------------------------------------------------------------
# The streaming median
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(DISTRIBUTIONS))
@pytest.mark.parametrize("n", [20_001, 40_000])
def test_estimate_is_within_the_stated_bound_of_the_exact_median(name: str, n: int) -> None:
    rng = np.random.default_rng(zlib.crc32(f"{name} {n}".encode()))
    values = with_nonfinite(rng, DISTRIBUTIONS[name](rng, n))
    sketch = StreamingMedian(exact_values=1000)  # the histogram from the first batches on
    add_in_batches(sketch, values, rng)
    finite = values[np.isfinite(values)].astype(np.float64)
    exact = float(np.median(finite))
    got = sketch.estimate()
    assert got.count == finite.shape[0]
    assert not got.exact or got.value == exact
    assert abs(got.value - exact) <= got.bound
    assert got.bound <= RELATIVE_ERROR * exact + ABSOLUTE


def test_an_exact_zero_or_tie_median_from_the_histogram_is_exact_or_near() -> None:
    sketch = StreamingMedian(exact_values=10)
    sketch.add(np.zeros(51))
    sketch.add(np.ones(50))
    assert sketch.estimate().value == 0.0 and sketch.estimate().exact  # both middles are zeros
    sketch.add(np.ones(1))  # now 0 and 1 in the middle: 1 is estimated within its bin
    got = sketch.estimate()
    assert abs(got.value - 0.5) <= got.bound <= RELATIVE_ERROR * 0.5


def test_values_past_2_to_the_128_keep_a_stated_bound() -> None:
    sketch = StreamingMedian(exact_values=2)
    sketch.add(np.array([1e300, 1e300, 1e300, 1.0, 5e299]))
    got = sketch.estimate()
    assert abs(got.value - 1e300) <= got.bound


@pytest.mark.parametrize("dtype", [np.float32, np.float64, ">f4"])
def test_the_median_is_np_median_while_few_values(dtype: str) -> None:
    rng = np.random.default_rng(3)
    sketch = StreamingMedian(exact_values=5000)
    parts = [rng.random(size).astype(dtype) for size in (1, 1000, 2, 3000, 997)]
    for part in parts:
        sketch.add(part)
    got = sketch.estimate()
    assert got.exact and got.count == 5000
    assert got.value == float(np.median(np.concatenate(parts)))
    sketch.add(np.array([0.5]))  # one more: counted in the histogram, an estimate
    assert not sketch.estimate().exact


def test_the_estimate_does_not_change_the_sketch() -> None:
    rng = np.random.default_rng(4)
    sketch = StreamingMedian(exact_values=100)
    sketch.add(rng.random(1000))
    sketch.add(rng.random(10))  # some values buffered, not yet counted
    first, nbytes = sketch.estimate(), sketch.nbytes
    assert sketch.estimate() == first and sketch.nbytes == nbytes
    values = rng.random(5)
    sketch.add(values)
    assert sketch.estimate().count == first.count + 5


def test_no_values_give_nan_and_nonfinite_values_are_left_out() -> None:
    sketch = StreamingMedian()
    assert math.isnan(sketch.estimate().value) and sketch.estimate().count == 0
    sketch.add(np.array([np.nan, np.inf, 2.0, -0.0]))
    assert sketch.estimate() == summary.MedianEstimate(1.0, 0.0, 2)


@pytest.mark.parametrize(
    ("values", "needle"),
    [
        (np.array([1.0, -1.0]), "values must be >= 0"),
        (np.ones((2, 2)), "1-D real array"),
        (np.array(["a"]), "1-D real array"),
    ],
)
def test_bad_values_are_refused(values: np.ndarray, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        StreamingMedian().add(values)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_settings_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="exact_values"):
        StreamingMedian(exact_values=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="window"):
        EvaluationBuilder(window=bad)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# The evaluation: matching, window, memory
# --------------------------------------------------------------------------------------------

OUT_DTYPE = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reprojection_error", "<f4"), ("id", "<u4")]
GT_DTYPE = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("id", "<u4")]


def frame(
    rng: np.random.Generator, k: int, n: int, *, shuffle: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Return an output cloud and its ground truth (ids ``k * n + 0..n-1``)."""
    truth = np.zeros(n, dtype=GT_DTYPE)
    for name in "xyz":
        truth[name] = rng.normal(0.0, 1.0, n)
    truth["id"] = np.arange(n) + k * n
    out = np.zeros(n, dtype=OUT_DTYPE)
    for name in "xyz":
        out[name] = truth[name] + rng.normal(0.0, 0.01, n)
    out["reprojection_error"] = rng.gamma(2.0, 0.3, n)
    out["id"] = truth["id"]
    out["x"][::7] = np.nan  # invalid points
    if shuffle:
        truth = truth[rng.permutation(n)]
    return out, truth


def direct(outputs: list[np.ndarray], truths: list[np.ndarray]) -> tuple[float, float, float]:
    """Median reprojection, 3D and depth error, computed from every point at once."""
    errors, e3, ez = [], [], []
    for out, truth in zip(outputs, truths, strict=True):
        finite = np.isfinite(out["x"]) & np.isfinite(out["y"]) & np.isfinite(out["z"])
        errors.append(out["reprojection_error"][finite])
        row = {int(i): r for r, i in enumerate(truth["id"])}
        for p in out[finite]:
            if int(p["id"]) not in row:
                continue
            t = truth[row[int(p["id"])]]
            d = np.array([float(p[c]) - float(t[c]) for c in "xyz"])
            e3.append(float(np.linalg.norm(d)))
            ez.append(abs(d[2]))
    return float(np.median(np.concatenate(errors))), float(np.median(e3)), float(np.median(ez))


@pytest.mark.parametrize("order", ["truth first", "output first", "mixed"])
def test_output_and_truth_meet_in_any_order(order: str) -> None:
    rng = np.random.default_rng(8)
    frames = [frame(rng, k, 300, shuffle=k % 2 == 1) for k in range(12)]
    for exact_values in (EXACT_VALUES, 100):
        evaluation = EvaluationBuilder(window=2, exact_values=exact_values)
        for k, (out, truth) in enumerate(frames):
            first = order == "truth first" or (order == "mixed" and k % 3 == 0)
            if first:
                evaluation.add_ground_truth(k, truth)
            evaluation.add_output(k, out, n_matches=300)
            if not first:
                evaluation.add_ground_truth(k, truth)
            assert evaluation.waiting == (0, 0)
        got = evaluation.summary()
        expected = direct([o for o, _ in frames], [t for _, t in frames])
        assert got.compared == sum(int(np.isfinite(o["x"]).sum()) for o, _ in frames)
        medians = (got.median_reprojection_error, got.median_error_3d, got.median_depth_error)
        bounds = (got.reprojection_error_bound, got.error_3d_bound, got.depth_error_bound)
        for value, bound, exact in zip(medians, bounds, expected, strict=True):
            if exact_values == EXACT_VALUES:
                assert bound == 0.0 and value == pytest.approx(exact, rel=1e-6)
            else:
                assert abs(value - exact) <= bound + 1e-7 * exact  # float32 vs float64 middles
                assert bound <= RELATIVE_ERROR * exact + ABSOLUTE


def test_a_frame_whose_partner_does_not_come_within_the_window_is_not_compared() -> None:
    rng = np.random.default_rng(9)
    evaluation = EvaluationBuilder(window=3)
    frames = [frame(rng, k, 50) for k in range(10)]
    for k, (out, _) in enumerate(frames):
        evaluation.add_output(k, out, n_matches=50)
    assert evaluation.waiting == (3, 0)  # outputs 7, 8, 9 wait; 0..6 were given up
    for k, (_, truth) in enumerate(frames):
        evaluation.add_ground_truth(k, truth)
    # Frames 7..9 compared; the truths of 0..6 came too late and wait (the oldest given up).
    assert evaluation.waiting == (0, 3)
    got = evaluation.summary()
    assert got.frames == 10 and got.points == 500
    assert got.compared == sum(int(np.isfinite(out["x"]).sum()) for out, _ in frames[7:])


def test_every_cloud_counts_and_a_truth_meets_the_first_output_of_its_stamp() -> None:
    rng = np.random.default_rng(10)
    out, truth = frame(rng, 0, 40)
    evaluation = EvaluationBuilder()
    evaluation.add_ground_truth(5, truth)
    evaluation.add_output(5, out, n_matches=40)
    evaluation.add_output(5, out, n_matches=40)  # the same stamp again: counted, waits
    got = evaluation.summary()
    assert (got.frames, got.points, got.matches) == (2, 80, 80)
    assert got.compared == int(np.isfinite(out["x"]).sum())
    assert evaluation.waiting == (1, 0)


def test_without_compare_ground_truth_is_ignored() -> None:
    rng = np.random.default_rng(12)
    out, truth = frame(rng, 0, 40)
    evaluation = EvaluationBuilder(compare=False)
    evaluation.add_ground_truth(0, truth)
    evaluation.add_output(0, out, n_matches=40)
    assert evaluation.waiting == (0, 0) and evaluation.summary().compared == 0


def test_ground_truth_without_a_field_is_refused() -> None:
    truth = np.zeros(3, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    with pytest.raises(ValueError, match=r"missing \['id'\]"):
        EvaluationBuilder().add_ground_truth(0, truth)


def test_the_evaluation_holds_the_same_memory_after_10_and_after_1000_frames() -> None:
    rng = np.random.default_rng(13)
    evaluation = EvaluationBuilder(window=4, exact_values=10_000)
    held = {}
    for k in range(1000):
        out, truth = frame(rng, k, 2000)
        if k % 2:  # the truth first, or after its output
            evaluation.add_ground_truth(k, truth)
            evaluation.add_output(k, out, n_matches=2000)
        else:
            evaluation.add_output(k, out, n_matches=2000)
            evaluation.add_ground_truth(k, truth)
        if k % 50 == 49:  # a frame without ground truth, and a ground truth without output
            evaluation.add_output(-k, out, n_matches=2000)
            evaluation.add_ground_truth(10**9 + k, truth)
        if k + 1 in (10, 1000):
            held[k + 1] = evaluation.nbytes
    assert evaluation.summary().compared > 1_700_000  # 2 million points, 6/7 of them finite
    # 100 times the points, not 100 times the bytes: a histogram grows only by whole octaves
    # (64 KiB) as its values spread (here the smallest depth errors keep getting smaller),
    # the rest is fixed: the buffers, and at most 4 waiting clouds of each kind.
    assert held[1000] <= 2 * held[10]
    assert held[1000] < 0.1 * 1000 * 2000 * (16 + 28)  # what the points themselves would hold
    assert evaluation.waiting[0] <= 4 and evaluation.waiting[1] <= 4


def test_the_memory_of_a_median_is_bounded_whatever_the_values() -> None:
    # At most the buffer and 256 octaves of bins, however wide the values spread.
    rng = np.random.default_rng(14)
    sketch = StreamingMedian(exact_values=1000)
    for _ in range(20):
        sketch.add(rng.random(5000) * 10.0 ** rng.integers(-320, 308, 5000))
    assert sketch.nbytes <= 8 * 1000 + 8 * (257 * 2**13 + 1)


# --------------------------------------------------------------------------------------------
# The printed summary
# --------------------------------------------------------------------------------------------


def test_an_estimate_is_marked_only_where_it_can_show() -> None:
    base = Summary(
        frames=1,
        matches=10,
        points=10,
        valid=10,
        median_reprojection_error=0.4771,
        compared=10,
        median_error_3d=0.0068251,
        median_depth_error=0.0066491,
        reprojection_error_bound=0.4771 * RELATIVE_ERROR,
        error_3d_bound=0.0068251 * RELATIVE_ERROR,
        depth_error_bound=0.0066491 * RELATIVE_ERROR,
    )
    exact = Summary(**{**base.__dict__, "reprojection_error_bound": 0.0})
    assert base.lines() == exact.lines()
    assert not any("estimate" in line for line in base.lines(unit="mm", scale=1000.0))
    far = Summary(**{**base.__dict__, "median_reprojection_error": 40.0})
    far = Summary(**{**far.__dict__, "reprojection_error_bound": 40.0 * RELATIVE_ERROR})
    assert "40.000 px (estimate, ±0.0024 px)" in far.lines()[3]
    wide = Summary(**{**base.__dict__, "error_3d_bound": 0.001})
    assert "0.006825 world units (estimate, ±0.001 world units) (10 points" in wide.lines()[4]


# --------------------------------------------------------------------------------------------
# The bundled bags
# --------------------------------------------------------------------------------------------


def clouds(bag: Path, topic: str) -> list[tuple[int, np.ndarray]]:
    with BagReader(bag, require=[topic]) as reader:
        return [
            (messages.stamp_ns(msg), np.array(read_points(msg)))
            for msg in (m.decode() for m in reader.messages([topic]))
        ]


def printed_within_one_unit(value: float, exact: float, spec: str, scale: float = 1.0) -> bool:
    a, b = float(f"{value * scale:{spec}}"), float(f"{exact * scale:{spec}}")
    if spec == ".3f":
        return abs(a - b) <= 1e-3 * (1 + 1e-9)
    unit = 10.0 ** (math.floor(math.log10(min(abs(a), abs(b)))) - 3)
    return abs(a - b) <= unit * (1 + 1e-9)


@pytest.mark.parametrize("bag", BUNDLED, ids=[p.name for p in BUNDLED])
def test_the_summary_of_a_bundled_bag_is_the_direct_computation(bag: Path, tmp_path: Path) -> None:
    result = replay.replay(bag, tmp_path / "out")
    outputs = clouds(tmp_path / "out", "points")
    truths = dict(clouds(bag, "ground_truth/points"))
    expected = direct([o for _, o in outputs], [truths[s] for s, _ in outputs])
    got = result.summary
    medians = (got.median_reprojection_error, got.median_error_3d, got.median_depth_error)
    assert medians == pytest.approx(expected, rel=1e-6)  # exact: float32 errors, float64 here
    assert (got.reprojection_error_bound, got.error_3d_bound, got.depth_error_bound) == (0, 0, 0)
    assert got.frames == len(outputs)
    # The same clouds through the histogram (every value past the first 8): the printed
    # values within one unit of their last digit of the exact ones, and no mark.
    with BagReader(bag) as reader:
        order = [
            (normalize_topic(m.topic), messages.stamp_ns(m.decode()))
            for m in reader.messages(["matches", "ground_truth/points"])
        ]
    sketched = EvaluationBuilder(exact_values=8)
    by_stamp = dict(outputs)
    for topic, stamp in order:
        if topic == "matches":
            sketched.add_output(stamp, by_stamp[stamp], n_matches=by_stamp[stamp].shape[0])
        else:
            sketched.add_ground_truth(stamp, truths[stamp])
    estimate = sketched.summary()
    assert (estimate.frames, estimate.points, estimate.valid, estimate.compared) == (
        got.frames,
        got.points,
        got.valid,
        got.compared,
    )
    scale = 1000.0 if result.world_units == "m" else 1.0
    assert printed_within_one_unit(estimate.median_reprojection_error, expected[0], ".3f")
    assert printed_within_one_unit(estimate.median_error_3d, expected[1], ".4g", scale)
    assert printed_within_one_unit(estimate.median_depth_error, expected[2], ".4g", scale)
    assert not any("estimate" in line for line in estimate.lines(scale=scale))


def test_the_examples_of_the_module_run() -> None:
    import doctest

    failures, tries = doctest.testmod(summary, optionflags=doctest.ELLIPSIS)
    assert tries > 0 and failures == 0


@pytest.mark.parametrize("delay_ms", [-50, 450])
def test_the_replay_meets_ground_truth_logged_before_or_frames_after_its_matches(
    delay_ms: int, tmp_path: Path
) -> None:
    # The bundled bags log each ground truth just after its matches; here it comes before
    # them, or 4.5 frames (100 ms apart) later: every point is compared all the same.
    source = next(p for p in BUNDLED if p.name == "sim_config2")
    moved = tmp_path / "moved"
    with BagReader(source) as reader:
        infos = reader.topics
        shift = {"ground_truth/points": delay_ms * 1_000_000}
        records = [
            (m.log_time + shift.get(normalize_topic(m.topic), 0), m.topic, m.data)
            for m in reader.messages()
        ]
    with BagWriter(moved) as writer:
        for info in infos.values():
            writer.add_topic(info.name, info.msgtype, qos=info.qos)
        for log_time, topic, data in sorted(records, key=lambda r: r[0]):
            writer.write_raw(topic, log_time, data)
    expected = replay.replay(source, tmp_path / "a").summary
    got = replay.replay(moved, tmp_path / "b").summary
    assert got == expected
    assert got.compared == got.points == 400
