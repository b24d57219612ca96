"""Every third-party import of the package is declared in package.xml by its rosdep key.

``rosdep install --from-paths src`` installs what package.xml declares and nothing else, so an
import that package.xml does not declare fails on a fresh ROS 2 Jazzy machine. The imports of
the installed code (``tri_node``, ``msg_adapters``, the launch files) must be ``exec_depend``
keys, the tests' imports ``test_depend`` (or ``exec_depend``) keys. A few imports have no rosdep
key at all (no Debian package and no pip key in rosdistro): they are listed in ``PIP_ONLY``,
installed by ``.ci/requirements.txt``, and named in the README for a ROS workspace.
"""

from __future__ import annotations

import ast
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Top-level import -> rosdep key (rosdistro's rosdep/python.yaml, or the ROS package's name).
IMPORT_KEYS = {
    "numpy": "python3-numpy",
    "cv2": "python3-opencv",
    "rosbags": "python3-rosbags-pip",
    "matplotlib": "python3-matplotlib",
    "skimage": "python3-skimage",
    "yaml": "python3-yaml",
    "hypothesis": "python3-hypothesis",
    "pytest": "python3-pytest",
    "catkin_pkg": "python3-catkin-pkg",
    "ruamel": "python3-ruamel.yaml",
    "rclpy": "rclpy",
    "sensor_msgs": "sensor_msgs",
    "std_msgs": "std_msgs",
    "diagnostic_msgs": "diagnostic_msgs",
    "rcl_interfaces": "rcl_interfaces",
    "builtin_interfaces": "builtin_interfaces",
    "rosgraph_msgs": "rosgraph_msgs",
    "launch": "launch",
    "launch_ros": "launch_ros",
}
#: Imports without any rosdep key, and where they are used. Each is pip-installable only.
PIP_ONLY = {
    "mcap": "tests read bags with the MCAP reference reader (pip: mcap)",
    "mcap_ros2": "tests decode MCAP messages (pip: mcap-ros2-support)",
    "pyinstrument": "optional profiles of `tri_node bench ... --profile` (pip: pyinstrument)",
}
#: Keys declared for what the code needs beyond its imports.
RUNTIME_ONLY = {"ros2launch": "`ros2 launch` runs the launch files"}
#: This repository's own top-level names (modules of test/ import each other).
OWN = {"tri_node", "msg_adapters"} | {p.stem for p in (ROOT / "test").glob("*.py")}


def declared(kind: str) -> set[str]:
    """Return the keys of the ``<kind>`` elements of package.xml (``exec_depend``, ...)."""
    manifest = ET.parse(ROOT / "package.xml").getroot()
    keys = {e.text.strip() for e in manifest.findall(kind) if e.text}
    # <depend> is build, exec and test at once.
    return keys | {e.text.strip() for e in manifest.findall("depend") if e.text}


def third_party_imports(paths: Iterable[Path]) -> dict[str, str]:
    """Return each imported top-level module that is not stdlib or ours, with one file using it."""
    found: dict[str, str] = {}
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in OWN:
                    where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                    found.setdefault(top, str(where))
    return found


def installed_sources() -> list[Path]:
    packages = [p for name in ("tri_node", "msg_adapters") for p in (ROOT / name).rglob("*.py")]
    return packages + sorted((ROOT / "launch").glob("*.py")) + [ROOT / "setup.py"]


def test_every_import_of_the_installed_code_is_an_exec_depend() -> None:
    exec_keys = declared("exec_depend")
    missing = []
    for module, where in sorted(third_party_imports(installed_sources()).items()):
        if module in PIP_ONLY or module == "setuptools":  # setuptools: buildtool_depend
            continue
        key = IMPORT_KEYS.get(module)
        if key is None:
            missing.append(f"{module} ({where}): no rosdep key known; add it to IMPORT_KEYS")
        elif key not in exec_keys:
            missing.append(f"{module} ({where}): <exec_depend>{key}</exec_depend> is missing")
    assert missing == []


def test_every_import_of_the_tests_is_declared() -> None:
    keys = declared("test_depend") | declared("exec_depend")
    imports = third_party_imports(sorted((ROOT / "test").glob("*.py")))
    missing = []
    for module, where in sorted(imports.items()):
        if module in PIP_ONLY:
            continue
        key = IMPORT_KEYS.get(module)
        if key is None:
            missing.append(f"{module} ({where}): no rosdep key known; add it to IMPORT_KEYS")
        elif key not in keys:
            missing.append(f"{module} ({where}): <test_depend>{key}</test_depend> is missing")
    assert missing == []


def test_no_declared_key_is_left_without_a_use() -> None:
    used = {
        IMPORT_KEYS[m]
        for m in third_party_imports([*installed_sources(), *(ROOT / "test").glob("*.py")])
        if m in IMPORT_KEYS
    }
    keys = declared("exec_depend") | declared("test_depend")
    assert keys - used - set(RUNTIME_ONLY) == set()


def test_pip_only_imports_are_named_in_the_readme_and_pinned() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    pins = (ROOT / ".ci" / "requirements.txt").read_text(encoding="utf-8")
    for why in PIP_ONLY.values():
        package = why.rsplit("pip: ", 1)[1].rstrip(")")
        assert package in readme, f"README.md should say to pip-install {package} ({why})"
        assert f"{package}==" in pins, f".ci/requirements.txt should pin {package}"
    assert "python3-rosbags-pip" in readme


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("import numpy as np\n", {"numpy"}),
        ("from rosbags.rosbag2 import Reader\nimport os\n", {"rosbags"}),
        ("def f():\n    import cv2\n", {"cv2"}),
        ("from . import x\nfrom tri_node.bag import y\n", set()),
    ],
)
def test_the_scan_finds_imports(tmp_path: Path, source: str, expected: set[str]) -> None:
    path = tmp_path / "probe.py"
    path.write_text(source)
    assert set(third_party_imports([path])) == expected
