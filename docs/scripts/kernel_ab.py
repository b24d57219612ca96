r"""Two builds of ``_kernel.records`` side by side in one process, on message-like pixels.

Used for item 10 of *What changed* in docs/BENCHMARKS.md (build the other tree's kernel with
``python setup.py build_ext --inplace`` there first)::

    cd /tmp && PYTHONPATH=<repo> <repo>/.venv/bin/python <repo>/docs/scripts/kernel_ab.py \\
        OLD/tri_node/triangulation/_kernel*.so NEW/tri_node/triangulation/_kernel*.so

Checks that both give the same bytes, then prints ns a row (median of ``--rounds``
alternations) and the ratio new / old at 2,000 and 5,000 rows.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import statistics
import timeit
from pathlib import Path
from types import ModuleType

import numpy as np

from tri_node.allocator import keep_freed_memory
from tri_node.bench.core import make_scene
from tri_node.pipeline import output_dtype
from tri_node.triangulation import _core


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"{name}._kernel", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    """Run the comparison and print it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    keep_freed_memory()
    builds = {"old": _load(args.old, "old"), "new": _load(args.new, "new")}
    rng = np.random.default_rng(0)
    for n in (2000, 5000):
        scene = make_scene(n, rng=rng, sigma_px=1.0)
        layout = [("u0", "<f4"), ("v0", "<f4"), ("u1", "<f4"), ("v1", "<f4"), ("id", "<u4")]
        records = np.zeros(n, dtype=layout)
        records["u0"], records["v0"] = scene.x0.T
        records["u1"], records["v1"] = scene.x1.T
        pixels = records.view(np.float32).reshape(n, 5)[:, :4]
        arguments = _core._records_arguments(scene.P0, scene.P1, pixels[:, :2], pixels[:, 2:])
        assert arguments is not None
        dtype, _ = output_dtype(np.dtype([("id", np.uint32)]))
        answers = set()
        for kernel in builds.values():
            out, error = np.zeros(n, dtype=dtype), np.zeros(n)
            assert kernel.records(*arguments, out, error, _core.MAX_PIXEL) == n
            answers.add((out.tobytes(), error.tobytes()))
        assert len(answers) == 1, "the builds disagree"
        times: dict[str, list[float]] = {name: [] for name in builds}
        for _ in range(args.rounds):
            for name, kernel in builds.items():
                out, error = np.empty(n, dtype=dtype), np.empty(n)
                call = functools.partial(
                    kernel.records, *arguments, out, error, _core.MAX_PIXEL
                )
                best = min(timeit.repeat(call, number=50, repeat=3)) / 50
                times[name].append(best / n * 1e9)
        ratio = statistics.median(b / a for a, b in zip(times["old"], times["new"], strict=True))
        medians = {name: round(statistics.median(v), 1) for name, v in times.items()}
        print(f"{n} rows: ns a row {medians}, new / old {ratio:.3f}")


if __name__ == "__main__":
    main()
