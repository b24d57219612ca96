"""The shape of the tree: file sizes, the top-level package, docs for users with working links.

- No source file outside ``test/`` is over 900 lines (Python and the C kernel alike).
- ``tri_node/`` itself holds ``__init__``, ``__main__``, ``cli`` and at most three more modules;
  everything else lives in a subpackage of its concern.
- The docs describe the software as it is: no development diary words anywhere in the tree
  (the words are built below so that this file does not match itself), no commit hashes in the
  docs, the page sizes docs/architecture.md states, and every relative link resolves.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 900
SOURCE_SUFFIXES = {".py", ".c", ".h", ".pyi"}

#: The story of how the code came to be belongs in git history, not in the tree.
DIARY = re.compile(
    r"\b(?:" + "sess" + r"ions?" + r"|is" + r"sues? \d+|it" + r"ems? \d+)\b", re.IGNORECASE
)
#: Seven to twelve hex digits with at least one letter and one digit: a quoted commit.
COMMIT = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,12}\b")
#: docs pages and their line limits.
PAGE_LIMITS = {"docs/BENCHMARKS.md": 300, "docs/RELIABILITY.md": 300, "docs/architecture.md": 150}


def tracked() -> list[Path]:
    """Files git tracks, or every file when the tree is not a checkout (as in a colcon build)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=30
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return [p for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts]
    return [ROOT / name for name in out.decode().split("\0") if name and (ROOT / name).is_file()]


def text_files() -> list[Path]:
    files = []
    for path in tracked():
        if path.suffix in {".mcap", ".png", ".so"} or "bags" in path.relative_to(ROOT).parts:
            continue
        try:
            path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        files.append(path)
    return files


def test_no_source_file_outside_the_tests_is_too_long() -> None:
    long = []
    for path in tracked():
        rel = path.relative_to(ROOT)
        if path.suffix in SOURCE_SUFFIXES and rel.parts[0] != "test":
            lines = path.read_text(encoding="utf-8").count("\n")
            if lines > MAX_LINES:
                long.append(f"{rel}: {lines} lines")
    assert long == []


def test_the_top_level_package_is_small() -> None:
    modules = sorted(p.name for p in (ROOT / "tri_node").glob("*.py"))
    assert {"__init__.py", "__main__.py", "cli.py"} <= set(modules)
    assert len(modules) <= 6, modules


def test_the_tree_keeps_no_development_diary() -> None:
    found = []
    for path in text_files():
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if DIARY.search(line):
                found.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert found == [], "\n".join(found[:40])


def _docs() -> list[Path]:
    return [*sorted((ROOT / "docs").rglob("*.md")), ROOT / "README.md"]


def test_the_docs_quote_no_commits() -> None:
    found = []
    for path in _docs():
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for match in COMMIT.finditer(line):
                found.append(f"{path.relative_to(ROOT)}:{number}: {match.group()}")
    assert found == []


@pytest.mark.parametrize("page", sorted(PAGE_LIMITS))
def test_the_reference_pages_stay_short(page: str) -> None:
    lines = (ROOT / page).read_text(encoding="utf-8").count("\n")
    assert lines <= PAGE_LIMITS[page]


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def test_every_relative_link_of_the_docs_resolves() -> None:
    broken = []
    for path in _docs():
        for target in LINK.findall(path.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            file = target.split("#", 1)[0]
            if not (path.parent / file).exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
    assert broken == []


@pytest.mark.parametrize(
    ("line", "caught"),
    [
        ("measured in the third " + "sess" + "ion", True),
        ("see is" + "sue 22", True),
        ("It" + "em 15 of the list", True),
        ("a ROS context and its executor", False),
    ],
)
def test_the_diary_pattern(line: str, caught: bool) -> None:
    assert bool(DIARY.search(line)) is caught


@pytest.mark.parametrize(
    ("line", "caught"), [("commit 3bad878", True), ("0x00ff00ff", False), ("decade", False)]
)
def test_the_commit_pattern(line: str, caught: bool) -> None:
    assert bool(COMMIT.search(line)) is caught
