"""Limits: ``max_points`` bounds the work per message; nothing from a message is ever run.

Sections: ``max_points`` on the live node over DDS (the boundary, a cloud claiming billions of
points dropped before it is read, the diagnostics counts) and in the shared pipeline (the
replay); then a scan of the source for anything that evaluates, compiles, unpickles or imports
what a message or a bag says, and a field named like code going through the whole pipeline.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_helpers import Feeder, RosContext, matches_message, next_stamp

from msg_adapters import read_matches
from tri_node.demo import camera_info_message, demo_scene
from tri_node.pipeline import (
    LEFT,
    RIGHT,
    FrameAssembler,
    FrameError,
    PipelineConfig,
    Problem,
    process_frame,
)
from tri_node.ros.node import TriangulationNode

ROOT = Path(__file__).resolve().parents[1]
SCENE = demo_scene(np.random.default_rng(3), n=20, sigma=0.5)
LIMIT = 12


@pytest.fixture(scope="module")
def ros() -> Iterator[RosContext]:
    with RosContext() as ros:
        yield ros


@pytest.fixture(scope="module")
def feeder(ros: RosContext) -> Feeder:
    return Feeder(ros, name="limits_feeder")


@pytest.fixture(scope="module")
def node(ros: RosContext, feeder: Feeder) -> Iterator[TriangulationNode]:
    started = TriangulationNode(
        "limited_node",
        context=ros.context,
        parameter_overrides=[Parameter("max_points", value=LIMIT)],
    )
    ros.add(started)
    feeder.wait_connected(started)
    try:
        yield started
    finally:
        ros.remove(started)


def send(feeder: Feeder, stamp: int, msg: object) -> None:
    for publisher, P in ((feeder.left, SCENE.P0), (feeder.right, SCENE.P1)):
        publisher.publish(camera_info_message(P, stamp_ns=stamp, frame_id="cam"))
    feeder.matches.publish(msg)
    feeder.ros.spin_for(0.02)


def test_max_points_is_inclusive(node: TriangulationNode, feeder: Feeder) -> None:
    at_limit, above = next_stamp(), next_stamp()
    send(feeder, at_limit, matches_message(at_limit, SCENE.x0[:LIMIT], SCENE.x1[:LIMIT]))
    send(feeder, above, matches_message(above, SCENE.x0[: LIMIT + 1], SCENE.x1[: LIMIT + 1]))
    cloud = feeder.cloud_for(at_limit)
    assert cloud is not None and cloud.width == LIMIT
    log = feeder.log_with("[too_many_points]", str(above))
    assert log is not None
    assert f"{LIMIT + 1} matches > max_points={LIMIT}" in log.msg
    assert feeder.clouds_for(above) == []


def test_a_cloud_claiming_billions_of_points_is_dropped_unread(
    node: TriangulationNode, feeder: Feeder
) -> None:
    """The claim (width x height) is checked before the cloud is read: too_many_points.

    Read first, the same cloud (4 GiB claimed, 320 bytes present) would be malformed_matches;
    the reason proves that nothing of it was read or allocated.
    """
    before = node.diagnostics().dropped
    stamp = next_stamp()
    msg = matches_message(stamp, SCENE.x0, SCENE.x1)
    msg.width = 2**32 - 1
    send(feeder, stamp, msg)
    # (The warning itself is throttled: the previous test logged this kind of problem.)
    assert feeder.ros.spin_until(
        lambda: (
            node.diagnostics().dropped[Problem.TOO_MANY_POINTS]
            == before[Problem.TOO_MANY_POINTS] + 1
        )
    )
    after = node.diagnostics().dropped
    assert after[Problem.MALFORMED_MATCHES] == before[Problem.MALFORMED_MATCHES]
    good = next_stamp()
    send(feeder, good, matches_message(good, SCENE.x0[:5], SCENE.x1[:5]))
    assert feeder.cloud_for(good) is not None


def test_max_points_in_the_shared_pipeline() -> None:
    """The replay's path: process_frame rejects the frame before triangulating it."""
    config = PipelineConfig(camera_sync="latest", max_points=LIMIT)
    assembler: FrameAssembler[object] = FrameAssembler(config)
    for camera, P in ((LEFT, SCENE.P0), (RIGHT, SCENE.P1)):
        assembler.add_camera_info(camera, 1, camera_info_message(P, stamp_ns=1, frame_id="c"))
    matches = read_matches(matches_message(7, SCENE.x0, SCENE.x1))
    (frame,) = assembler.add_matches(7, matches).frames
    with pytest.raises(FrameError) as info:
        process_frame(frame, config)
    assert info.value.problem is Problem.TOO_MANY_POINTS
    assert "20 matches > max_points=12" in str(info.value)


# --------------------------------------------------------------------------------------------
# Nothing from a message is evaluated, compiled, unpickled or imported
# --------------------------------------------------------------------------------------------

#: Calls that run or load code or objects from data.
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__", "breakpoint"}
FORBIDDEN_MODULES = {"pickle", "cPickle", "dill", "marshal", "shelve", "jsonpickle", "joblib"}
UNSAFE_YAML = {"load", "load_all", "unsafe_load", "full_load", "unsafe_load_all"}
#: Modules allowed to import a module by name, and why.
IMPORT_BY_NAME = {
    "tri_node/cli.py": "subcommand modules, from the constant SUBCOMMANDS table",
    "tri_node/bench/cli.py": "benchmark suites, from the constant SUITES table",
    "tri_node/bag/play.py": "the message package named by a bag's type (see the xfail below)",
}


def sources() -> list[Path]:
    files = [p for package in ("tri_node", "msg_adapters") for p in (ROOT / package).rglob("*.py")]
    assert len(files) > 20
    return files


def offences(path: Path, root: Path = ROOT) -> list[str]:
    """List what in ``path`` runs or loads code or objects from data (``file:line: what``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        where = f"{path.relative_to(root)}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import | ast.ImportFrom):
            modules = (
                [alias.name for alias in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
            )
            for module in modules:
                if module.split(".")[0] in FORBIDDEN_MODULES:
                    found.append(f"{where}: imports {module}")
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if isinstance(func, ast.Name) and func.id in FORBIDDEN_CALLS:
            found.append(f"{where}: calls {func.id}()")
        if isinstance(func, ast.Attribute):
            owner = func.value.id if isinstance(func.value, ast.Name) else ""
            if owner == "yaml" and func.attr in UNSAFE_YAML:
                found.append(f"{where}: yaml.{func.attr} (use yaml.safe_load)")
            if func.attr == "import_module" and _posix(path, root) not in IMPORT_BY_NAME:
                found.append(f"{where}: importlib.import_module")
            for keyword in node.keywords:
                if keyword.arg == "allow_pickle" and not (
                    isinstance(keyword.value, ast.Constant) and keyword.value.value is False
                ):
                    found.append(f"{where}: allow_pickle")
        for keyword in node.keywords:
            if keyword.arg == "dtype" and isinstance(keyword.value, ast.Name):
                if keyword.value.id == "object":
                    found.append(f"{where}: dtype=object")
    return found


def test_no_source_evaluates_or_unpickles_anything() -> None:
    found = [offence for path in sources() for offence in offences(path)]
    assert found == []


def test_the_scan_finds_what_it_looks_for(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import pickle\nimport yaml\nimport numpy as np\n"
        "eval('1')\nyaml.load(s)\nnp.load(f, allow_pickle=True)\nnp.zeros(3, dtype=object)\n"
    )
    found = offences(bad, tmp_path)
    assert len(found) == 5, found


def test_a_field_named_like_code_goes_through_the_pipeline_as_a_name(tmp_path: Path) -> None:
    marker = tmp_path / "evaluated"
    name = f"__import__('pathlib').Path({str(marker)!r}).touch()"
    extra = np.zeros(SCENE.x0.shape[0], dtype=[(name, np.float32)])
    extra[name] = np.arange(SCENE.x0.shape[0])
    matches = read_matches(matches_message(5, SCENE.x0, SCENE.x1, extra))
    config = PipelineConfig(camera_sync="latest")
    assembler: FrameAssembler[object] = FrameAssembler(config)
    for camera, P in ((LEFT, SCENE.P0), (RIGHT, SCENE.P1)):
        assembler.add_camera_info(camera, 1, camera_info_message(P, stamp_ns=1, frame_id="c"))
    (frame,) = assembler.add_matches(5, matches).frames
    output = process_frame(frame, config)
    assert output.points.dtype.names is not None and name in output.points.dtype.names
    np.testing.assert_array_equal(output.points[name], extra[name])
    assert not marker.exists()


def test_regression_a_bag_type_name_does_not_import_arbitrary_packages(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tri_node.bag.play import message_class

    marker = tmp_path / "imported"
    package = tmp_path / "tri_node_import_probe"
    package.mkdir()
    (package / "__init__.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).touch()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "tri_node_import_probe", raising=False)
    with pytest.raises(ValueError):
        message_class("tri_node_import_probe/msg/Anything")
    assert not marker.exists()


def _posix(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` with forward slashes (the keys of IMPORT_BY_NAME)."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.name
