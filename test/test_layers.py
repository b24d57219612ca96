"""The layer rules of docs/architecture.md, read from the import graph of the source tree.

Every ``import`` and ``from ... import`` of every module under ``tri_node/`` and
``msg_adapters/`` is read with ``ast`` (imports inside functions too), resolved to an absolute
module name, and held against the rules:

- the core (``tri_node.triangulation``) imports no rclpy, rosbags, mcap, cv2, ``msg_adapters``
  and nothing of ``tri_node`` outside itself;
- ``msg_adapters`` imports nothing of ``tri_node``, nor rclpy or rosbags;
- ``tri_node.pipeline`` imports no rclpy and no bag code (``tri_node.bag``, rosbags, mcap);
- the product (``ros``, ``pipeline``, ``bag``, ``matching``, the core, ``msg_adapters``) imports
  nothing of the tooling (``bench``, ``paper``, ``data``, ``demo``);
- no module imports a ``_private`` module of another package, nor a ``_private`` name of another
  module, nor reaches one through an imported module's attribute.

The tests of the rules themselves run them on small trees written to ``tmp_path``, so a rule
that could never fail would be caught.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tri_node", "msg_adapters")

CORE = "tri_node.triangulation"
PRODUCT = (
    "tri_node.ros",
    "tri_node.pipeline",
    "tri_node.bag",
    "tri_node.matching",
    CORE,
    "msg_adapters",
)
TOOLING = ("tri_node.bench", "tri_node.paper", "tri_node.data", "tri_node.demo")


@dataclass(frozen=True)
class Import:
    """One imported module or name: ``module`` (absolute), ``name`` (None for ``import m``)."""

    source: str  # the importing module
    path: str  # its file, relative to the root, and the line
    module: str
    name: str | None


def module_name(path: Path, root: Path) -> str:
    """Dotted module name of a source file (``pkg/a/__init__.py`` -> ``pkg.a``)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_of(module: str, path: Path) -> str:
    """Return the package a module belongs to (itself for an ``__init__.py``)."""
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def imports(path: Path, root: Path) -> Iterator[Import]:
    """Every import of one file, resolved to absolute module names."""
    source = module_name(path, root)
    package = package_of(source, path)
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        where = (
            f"{path.relative_to(root).as_posix()}:{node.lineno}" if hasattr(node, "lineno") else ""
        )
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(source, where, alias.name, None)
        elif isinstance(node, ast.ImportFrom):
            module = resolve_from(node, package)
            for alias in node.names:
                yield Import(source, where, module, alias.name)


def resolve_from(node: ast.ImportFrom, package: str) -> str:
    """Return the absolute module of ``from M import ...`` written in ``package``."""
    if not node.level:
        return node.module or ""
    base = package.split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def module_attributes(path: Path, root: Path, modules: set[str]) -> Iterator[tuple[str, str, str]]:
    """``(where, module, attribute)`` for ``m._private`` where ``m`` is an imported module."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    source = module_name(path, root)
    package = package_of(source, path)
    bound: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname:
                    bound[alias.asname] = alias.name
        elif isinstance(node, ast.ImportFrom):
            parent = resolve_from(node, package)
            for alias in node.names:
                full = f"{parent}.{alias.name}"
                if full in modules:
                    bound[alias.asname or alias.name] = full
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in bound
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            where = f"{path.relative_to(root).as_posix()}:{node.lineno}"
            yield where, bound[node.value.id], node.attr


def sources(root: Path) -> list[Path]:
    return sorted(
        p
        for package in PACKAGES
        if (root / package).is_dir()
        for p in (root / package).rglob("*.py")
    )


def within(module: str, prefixes: tuple[str, ...] | str) -> bool:
    prefixes = (prefixes,) if isinstance(prefixes, str) else prefixes
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def private_part(module: str) -> str | None:
    """Return the package holding the first ``_private`` part of a dotted name, or None."""
    parts = module.split(".")
    for i, part in enumerate(parts):
        if part.startswith("_") and not part.startswith("__"):
            return ".".join(parts[:i])
    return None


def violations(root: Path) -> list[str]:
    """Every breach of the layer rules in the tree at ``root``."""
    files = sources(root)
    # Modules: the sources, and compiled extensions known by their stubs (``_kernel.pyi``).
    stubs = [
        p
        for package in PACKAGES
        if (root / package).is_dir()
        for p in (root / package).rglob("*.pyi")
    ]
    modules = {module_name(p, root) for p in files + stubs}
    found: list[str] = []
    for path in files:
        for imp in imports(path, root):
            target = imp.module
            targets = [target] + ([f"{target}.{imp.name}"] if imp.name else [])
            # Which of those is a module of this tree: "from a import b" may import module a.b.
            src = imp.source
            ours = within(target, PACKAGES)
            if within(src, CORE):
                top = target.split(".")[0]
                if top in ("rclpy", "rosbags", "mcap", "cv2", "msg_adapters") or (
                    top == "tri_node" and not within(target, CORE)
                ):
                    found.append(f"{imp.path}: the core imports {target}")
            if within(src, "msg_adapters"):
                if target.split(".")[0] in ("tri_node", "rclpy", "rosbags"):
                    found.append(f"{imp.path}: msg_adapters imports {target}")
            if within(src, "tri_node.pipeline"):
                if target.split(".")[0] in ("rclpy", "rosbags", "mcap") or within(
                    target, "tri_node.bag"
                ):
                    found.append(f"{imp.path}: the pipeline imports {target}")
            if within(src, PRODUCT) and any(within(t, TOOLING) for t in targets):
                found.append(f"{imp.path}: product module {src} imports tooling {target}")
            if ours:
                for t in [target] + [t for t in targets[1:] if t in modules]:
                    hidden = private_part(t)
                    if hidden is not None and not within(src, hidden):
                        found.append(f"{imp.path}: {src} imports the private module {t}")
                        break
                if (
                    imp.name
                    and imp.name.startswith("_")
                    and not imp.name.startswith("__")
                    and f"{target}.{imp.name}" not in modules
                ):
                    found.append(f"{imp.path}: {src} imports the private name {target}.{imp.name}")
        for where, module, attribute in module_attributes(path, root, modules):
            if f"{module}.{attribute}" not in modules or private_part(f"{module}.{attribute}"):
                if not within(module_name(path, root), module):
                    found.append(f"{where}: reaches the private {module}.{attribute}")
    return list(dict.fromkeys(found))


def test_the_tree_keeps_its_layers() -> None:
    found = violations(ROOT)
    assert found == [], "\n".join(found)


def test_the_graph_sees_the_tree() -> None:
    files = sources(ROOT)
    modules = {module_name(p, ROOT) for p in files}
    for package in (
        "tri_node.triangulation",
        "tri_node.pipeline",
        "tri_node.ros",
        "tri_node.bag",
        "tri_node.matching",
        "tri_node.data",
        "tri_node.bench",
        "tri_node.paper",
    ):
        assert package in modules, package
    edges = {(i.source, i.module) for p in files for i in imports(p, ROOT)}
    # The node and the replay meet in the pipeline.
    assert ("tri_node.ros.node", "tri_node.pipeline") in edges
    assert ("tri_node.bag.replay", "tri_node.pipeline") in edges


def _write(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for package in PACKAGES:
        (root / package).mkdir(exist_ok=True)
        (root / package / "__init__.py").touch()
    return root


LAYERED = {
    "tri_node/triangulation/__init__.py": "from ._core import triangulate\n",
    "tri_node/triangulation/_core.py": "import numpy as np\n\ndef triangulate(): ...\n",
    "tri_node/pipeline/__init__.py": "from tri_node.triangulation import triangulate\n",
    "tri_node/ros/__init__.py": "",
    "tri_node/ros/node.py": "import rclpy\nfrom tri_node.pipeline import triangulate\n",
    "tri_node/bag/__init__.py": "",
    "tri_node/bag/replay.py": "from tri_node import pipeline\n",
    "tri_node/bench/__init__.py": "from tri_node.ros import node\n",
    "msg_adapters/_wire.py": "def parse(): ...\n",
}


@pytest.mark.parametrize(
    ("name", "text", "expected"),
    [
        ("tri_node/triangulation/_extra.py", "import rclpy\n", "the core imports rclpy"),
        ("tri_node/triangulation/_extra.py", "import cv2\n", "the core imports cv2"),
        (
            "tri_node/triangulation/_extra.py",
            "from tri_node.pipeline import x\n",
            "the core imports",
        ),
        ("tri_node/triangulation/_extra.py", "from msg_adapters import x\n", "the core imports"),
        ("msg_adapters/extra.py", "from tri_node.bag import x\n", "msg_adapters imports"),
        ("tri_node/pipeline/extra.py", "import rclpy.node\n", "the pipeline imports rclpy.node"),
        (
            "tri_node/pipeline/extra.py",
            "def f():\n    from tri_node.bag import r\n",
            "the pipeline imports",
        ),
        (
            "tri_node/pipeline/extra.py",
            "from rosbags.rosbag2 import Reader\n",
            "the pipeline imports",
        ),
        ("tri_node/bag/extra.py", "from tri_node.bench import x\n", "imports tooling"),
        ("tri_node/ros/extra.py", "from tri_node import demo\n", "imports tooling"),
        (
            "tri_node/ros/extra.py",
            "from tri_node.triangulation._core import triangulate\n",
            "private module",
        ),
        ("tri_node/ros/extra.py", "from tri_node.triangulation import _core\n", "private module"),
        ("tri_node/ros/extra.py", "from tri_node.pipeline import _helper\n", "private name"),
        (
            "tri_node/bag/extra.py",
            "from tri_node import pipeline\npipeline._start = 1\n",
            "reaches the private",
        ),
        ("tri_node/bag/extra.py", "from msg_adapters._wire import parse\n", "private module"),
    ],
)
def test_a_breach_of_each_rule_is_found(
    tmp_path: Path, name: str, text: str, expected: str
) -> None:
    root = _write(tmp_path, {**LAYERED, name: text})
    found = violations(root)
    assert any(expected in line for line in found), found


def test_a_tree_that_keeps_the_rules_passes(tmp_path: Path) -> None:
    assert violations(_write(tmp_path, LAYERED)) == []
