"""Tests of ``tri_node soak``: options, the verdict, and a 60-second run of the real thing.

The 60-second run is the in-suite soak: the node as its own process, 30 Hz x 2000 matches
through DDS for 60 s, then SIGINT. It asserts that no frame was lost, that the sync queue
stayed within ``queue_size``, that the node's own counts agree and that it exited cleanly; it
asserts no time and no RSS figure (those are reported, and measured over 10 minutes in
docs/RELIABILITY.md). It is the one slow test of the reliability suite (about 65 s).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import pytest

from tri_node import cli
from tri_node.bench import soak
from tri_node.bench.soak import RssSample, SoakOptions, read_rss

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        ({"duration_sec": 0.0}, "duration_sec must be a finite number > 0, got 0.0"),
        ({"rate_hz": math.inf}, "rate_hz"),
        ({"points": 0}, "points must be an integer >= 1, got 0"),
        ({"points": 2.5}, "points must be an integer"),
        ({"method": "best"}, "method must be one of"),
        ({"qos": "fast"}, "qos must be 'reliable' or 'sensor'"),
        ({"warmup_sec": -1.0}, "warmup_sec"),
        ({"max_rss_growth_pct": -5.0}, "max_rss_growth_pct"),
    ],
)
def test_options_are_checked(options: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
        SoakOptions(**options)


def test_derived_options() -> None:
    ten = SoakOptions(duration_sec=600.0)
    assert ten.frames == 18_000 and ten.warmup == 60.0 and ten.report_every == 60.0
    assert ten.depth == 150  # 5 s of frames at 30 Hz
    short = SoakOptions(duration_sec=20.0, rate_hz=10.0, warmup_sec=2.0)
    assert (
        short.frames == 200 and short.warmup == 2.0 and short.report_every == pytest.approx(20 / 6)
    )


@pytest.mark.parametrize(
    "argv",
    [
        ["--seconds", "-1"],
        ["--minutes", "1", "--seconds", "5"],
        ["--method", "best"],
        ["--qos", "x"],
    ],
)
def test_usage_errors_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["soak", *argv]) == 2
    assert "tri_node soak" in capsys.readouterr().err


def test_read_rss_reads_proc() -> None:
    rss = read_rss(os.getpid())
    with open(f"/proc/{os.getpid()}/statm") as statm:
        pages = int(statm.read().split()[1])
    assert abs(rss - pages * os.sysconf("SC_PAGE_SIZE")) < 64 * 2**20
    with pytest.raises(OSError):
        read_rss(2**22 + 12345)  # above the default pid_max: no such process


def fake_driver(**changes: Any) -> Any:
    driver = SimpleNamespace(
        latencies=[0.004, 0.006],
        received={1, 2, 3},
        malformed=0,
        statuses=5,
        waiting_max=1,
        duplicates=0,
        priming={0},
        node_counts={"frames dropped": "0"},
        levels={"OK": 5},
        processing_max_ms=3.0,
        processing_median_ms=2.0,
    )
    for name, value in changes.items():
        setattr(driver, name, value)
    return driver


RSS = [RssSample(0.0, 100), RssSample(1.0, 100), RssSample(2.0, 104), RssSample(3.0, 103)]


def figures(driver: Any, samples: list[RssSample] = RSS, sent: int = 3) -> soak.SoakResult:
    options = SoakOptions(duration_sec=3.0, rate_hz=1.0, warmup_sec=1.0, queue_size=2)
    return soak._figures(options, cast(Any, driver), samples, seconds=3.0, sent=sent, died=False)


def test_the_verdict_passes_a_clean_run() -> None:
    result = figures(fake_driver())
    assert result.passed, result.failures
    assert result.frames_lost == 0 and result.rss_at_warmup == 100
    assert result.rss_growth_peak_pct == pytest.approx(4.0)
    assert result.rss_growth_final_pct == pytest.approx(3.0)
    assert result.latency_median_ms == pytest.approx(5.0)
    text = "\n".join(result.lines())
    assert "frames lost                  0" in text and "PASS" in text
    json.dumps(result.to_json())  # JSON-ready


@pytest.mark.parametrize(
    ("changes", "samples", "needle"),
    [
        ({"received": {1, 2}}, RSS, "1 of 3 frames lost"),
        ({"waiting_max": 3}, RSS, "sync queue reached 3 > queue_size 2"),
        ({"malformed": 1}, RSS, "wrong size"),
        ({"statuses": 0}, RSS, "no /diagnostics"),
        ({}, [*RSS, RssSample(4.0, 106)], "RSS grew by 6.00 %"),
        ({}, RSS[:1], "no RSS sample after the warm-up"),
    ],
)
def test_the_verdict_names_each_failure(
    changes: dict[str, Any], samples: list[RssSample], needle: str
) -> None:
    result = figures(fake_driver(**changes), samples)
    assert not result.passed
    assert any(needle in failure for failure in result.failures), result.failures
    assert "FAIL" in "\n".join(result.lines())


def test_a_sixty_second_soak_loses_no_frame(tmp_path: Path) -> None:
    """``tri_node soak --seconds 60``: 1800 frames of 2000 matches, all back, queues bounded."""
    report = tmp_path / "soak.json"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "tri_node",
            "soak",
            "--seconds",
            "60",
            "--max-rss-growth",
            "100",  # RSS is reported, not asserted here (see the module docstring)
            "--json",
            str(report),
        ],
        cwd=ROOT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(report.read_text())
    assert result["frames_sent"] == 1800
    assert result["clouds_received"] == 1800
    assert result["frames_lost"] == 0
    assert result["duplicate_clouds"] == 0 and result["malformed_clouds"] == 0
    assert result["waiting_max"] <= result["options"]["queue_size"] == 10
    counts = result["node_counts"]
    assert counts["frames dropped"] == "0"
    assert 1800 <= int(counts["frames published"]) <= 1800 + result["priming_frames"]
    assert result["node_exit_status"] == 0 and not result["node_traceback"]
    assert result["diagnostics_messages"] > 0 and set(result["levels"]) <= {"OK", "WARN"}
    assert len(result["rss"]) >= 2 and result["rss_growth_peak_pct"] is not None
    assert "frames lost                  0" in done.stdout
