"""Packaging tests: package.xml, the colcon (ament_python) install, and the ROS-free core.

The colcon test builds a copy of the package in a temporary workspace with the environment's
colcon, exactly as ``colcon build`` does in a ROS 2 workspace, and runs what it installed.
"""

from __future__ import annotations

import importlib.machinery
import importlib.metadata
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import types
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import pytest

import tri_node
from tri_node import cli

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "tri_node"
#: What a ROS workspace holds of the package (a clone of the repository, without its git data).
SOURCES = (
    "README.md",
    "docs",
    ".ci",
    "package.xml",
    "setup.py",
    "setup.cfg",
    "resource",
    "tri_node",
    "msg_adapters",
    "launch",
    "config",
    "test",
    "bags",
)
#: The tests `colcon test` runs in the workspace: quick ones that need the compiled kernel
#: (which colcon builds into build/, not into the source tree), the bundled bags and the
#: package's data files.
COLCON_TEST_SUBSET = (
    "test/test_kernel.py::test_every_compiled_variant_gives_the_same_bits",
    "test/test_kernel.py::test_sample_median_is_the_pipelines_numpy_median_bit_for_bit",
    "test/test_doctests.py",
    "test/test_bags.py::test_the_expected_bags_are_bundled",
    "test/test_bags.py::test_every_frame_has_cameras_matches_and_aligned_ground_truth",
    "test/test_dependencies.py",
)
REQUIRED_EXEC_DEPENDS = {
    "rclpy",
    "sensor_msgs",
    "std_msgs",
    "diagnostic_msgs",
    "python3-numpy",
    "python3-opencv",
}
SITE_PACKAGES = f"lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages"


def _manifest() -> ET.Element:
    return ET.parse(ROOT / "package.xml").getroot()


# --- package.xml -----------------------------------------------------------------------------


def test_package_xml_is_format_3_ament_python() -> None:
    manifest = _manifest()
    assert manifest.tag == "package"
    assert manifest.get("format") == "3"
    assert manifest.findtext("name") == PACKAGE
    assert manifest.findtext("license") == "Apache-2.0"
    assert manifest.findtext("export/build_type") == "ament_python"
    maintainer = manifest.find("maintainer")
    assert maintainer is not None and maintainer.get("email"), "a maintainer needs an email"


def test_package_xml_passes_catkin_pkg_validation() -> None:
    # catkin_pkg is the parser colcon and rosdep use; validate() raises on a malformed manifest.
    from catkin_pkg.package import parse_package

    package = parse_package(str(ROOT / "package.xml"))
    package.validate()
    assert package.get_build_type() == "ament_python"
    assert {d.name for d in package.exec_depends} >= REQUIRED_EXEC_DEPENDS


def test_package_xml_declares_required_depends() -> None:
    manifest = _manifest()
    exec_depends = {e.text for e in manifest.findall("exec_depend")}
    missing = REQUIRED_EXEC_DEPENDS - exec_depends
    assert not missing, f"package.xml lacks exec_depend {sorted(missing)}"
    assert "python3-pytest" in {e.text for e in manifest.findall("test_depend")}


def test_versions_agree() -> None:
    version = _manifest().findtext("version")
    assert version == tri_node.__version__
    # The installed distribution (pip install -e . by .ci/bootstrap) reads package.xml too.
    assert importlib.metadata.version(PACKAGE) == version


def test_console_scripts_are_declared() -> None:
    scripts = {
        ep.name: ep.value
        for ep in importlib.metadata.distribution(PACKAGE).entry_points
        if ep.group == "console_scripts"
    }
    assert scripts["triangulation_node"] == "tri_node.ros.node:main"
    assert scripts["tri_node"] == "tri_node.cli:main"
    assert scripts["feature_matcher_node"] == "tri_node.matching.node:main"


def test_environment_has_the_console_scripts() -> None:
    bin_dir = Path(sys.executable).parent
    for script in ("tri_node", "triangulation_node"):
        assert (bin_dir / script).is_file(), f"{bin_dir / script} is missing (run .ci/bootstrap)"


# --- colcon build of the ament_python package ------------------------------------------------


def _colcon() -> Path:
    colcon = Path(sys.executable).parent / "colcon"
    if not colcon.is_file():
        pytest.fail(f"{colcon} is missing: install .ci/requirements.txt (bash .ci/bootstrap)")
    return colcon


def _installed_env(install: Path) -> dict[str, str]:
    """Environment in which the colcon-installed package shadows the editable checkout."""
    env = dict(os.environ)
    site = install / PACKAGE / SITE_PACKAGES
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site), env.get("PYTHONPATH")]))
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(
        filter(None, [str(install / PACKAGE), env.get("AMENT_PREFIX_PATH")])
    )
    return env


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Build a copy of the package with colcon; yield the workspace's install/ directory."""
    ws = tmp_path_factory.mktemp("colcon_ws")
    src = ws / "src" / PACKAGE
    src.mkdir(parents=True)
    # Not the checkout's compiled kernel either: colcon must build its own.
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "*.so", "*.pyd")
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        elif path.is_file():
            shutil.copy2(path, src / name)
    command = [
        *_colcon_command(ws),
        "build",
        "--base-paths",
        str(ws / "src"),
        "--build-base",
        str(ws / "build"),
        "--install-base",
        str(ws / "install"),
    ]
    env = _colcon_env(ws)
    done = subprocess.run(
        command, cwd=ws, env=env, capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, f"colcon build failed:\n{done.stdout}\n{done.stderr}"
    yield ws / "install"


def _colcon_command(ws: Path) -> list[str]:
    return [str(_colcon()), "--log-base", str(ws / "log")]


def _colcon_env(ws: Path) -> dict[str, str]:
    env = dict(os.environ, COLCON_HOME=str(ws / ".colcon"))
    env.pop("PYTEST_ADDOPTS", None)
    return env


def test_colcon_test_runs_the_tests_from_the_workspace(colcon_install: Path) -> None:
    # `colcon test` runs pytest in the package's source directory (declared in setup.py's
    # extras_require["test"]), where no kernel was compiled: test/conftest.py makes the tests
    # import the package colcon built. `colcon test-result` then reads the JUnit file.
    ws = colcon_install.parent
    paths = ["--build-base", str(ws / "build"), "--install-base", str(colcon_install)]
    env = _colcon_env(ws)
    env["ROS_LOG_DIR"] = str(ws / "ros_log")
    done = subprocess.run(
        [
            *_colcon_command(ws),
            "test",
            *paths,
            "--base-paths",
            str(ws / "src"),
            "--event-handlers",
            "console_direct+",
            "--return-code-on-test-failure",
            "--pytest-args",
            "-p",
            "no:cacheprovider",
            *COLCON_TEST_SUBSET,
        ],
        cwd=ws,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, f"colcon test failed:\n{done.stdout[-6000:]}\n{done.stderr}"
    assert "no tests ran" not in done.stdout and " passed" in done.stdout, done.stdout[-3000:]
    assert " failed" not in done.stdout, done.stdout[-6000:]
    result = subprocess.run(
        [*_colcon_command(ws), "test-result", "--test-result-base", str(ws / "build"), "--all"],
        cwd=ws,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, f"colcon test-result:\n{result.stdout}\n{result.stderr}"
    summary = result.stdout.strip().splitlines()[-1]
    tests = int(summary.split()[1]) if summary.startswith("Summary:") else 0
    assert tests >= 40 and "0 errors, 0 failures" in summary, result.stdout


def test_colcon_installs_ament_layout(colcon_install: Path) -> None:
    prefix = colcon_install / PACKAGE
    executable = prefix / "lib" / PACKAGE / "triangulation_node"
    assert executable.is_file() and os.access(executable, os.X_OK)
    assert (prefix / "lib" / PACKAGE / "tri_node").is_file()
    assert (prefix / "share" / PACKAGE / "package.xml").is_file()
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    assert marker.is_file(), "ros2 run finds packages through this ament index marker"
    site = prefix / SITE_PACKAGES
    for module in (
        "tri_node/__init__.py",
        "tri_node/triangulation/__init__.py",
        "msg_adapters/__init__.py",
    ):
        assert (site / module).is_file(), f"{module} was not installed"
    assert not (site / "test").exists(), "the test directory must not be installed as a package"


def test_colcon_builds_and_installs_the_compiled_kernel(colcon_install: Path) -> None:
    site = colcon_install / PACKAGE / SITE_PACKAGES / "tri_node" / "triangulation"
    assert list(site.glob("_kernel*.so")), "colcon did not build tri_node.triangulation._kernel"
    assert (site / "_kernel.pyi").is_file()
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            "from tri_node.triangulation import _accel, _kernel; "
            "print(_accel.enabled(), _kernel.__file__)",
        ],
        env=_installed_env(colcon_install),
        cwd=colcon_install,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    enabled, path = done.stdout.split()
    assert enabled == "True" and Path(path).is_relative_to(colcon_install), done.stdout


def test_colcon_installs_launch_and_config_files(colcon_install: Path) -> None:
    share = colcon_install / PACKAGE / "share" / PACKAGE
    expected = sorted(ROOT.glob("launch/*.launch.py")) + sorted(ROOT.glob("config/*.yaml"))
    if not expected:
        pytest.skip("no launch/*.launch.py or config/*.yaml in the source tree yet")
    for path in expected:
        installed = share / path.relative_to(ROOT)
        assert installed.is_file(), f"{path.relative_to(ROOT)} was not installed to {installed}"
        assert installed.read_bytes() == path.read_bytes()


def test_colcon_installed_cli_runs_the_installed_copy(colcon_install: Path) -> None:
    env = _installed_env(colcon_install)
    script = colcon_install / PACKAGE / "lib" / PACKAGE / "tri_node"
    done = subprocess.run(
        [str(script), "--version"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"tri_node {tri_node.__version__}"
    where = subprocess.run(
        [sys.executable, "-c", "import tri_node; print(tri_node.__file__)"],
        env=env,
        cwd=colcon_install,  # not the checkout: `python -c` puts the cwd first on sys.path
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert Path(where.stdout.strip()).is_relative_to(colcon_install)


def _wait_for_node(name: str, process: subprocess.Popen[str], timeout_s: float) -> bool:
    """Whether a node called ``name`` joins the ROS graph before ``timeout_s`` or an exit."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        probe = rclpy.create_node("packaging_probe", context=context)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and process.poll() is None:
                if name in {n for n, _ in probe.get_node_names_and_namespaces()}:
                    return True
                time.sleep(0.1)
            return False
        finally:
            probe.destroy_node()
    finally:
        rclpy.shutdown(context=context)


@pytest.mark.parametrize("executable", ["triangulation_node", "feature_matcher_node"])
def test_colcon_installed_node_starts_and_stops(colcon_install: Path, executable: str) -> None:
    # What `ros2 run tri_node EXECUTABLE` runs: the script colcon put in lib/tri_node.
    script = colcon_install / PACKAGE / "lib" / PACKAGE / executable
    env = _installed_env(colcon_install)
    env["ROS_LOG_DIR"] = str(colcon_install.parent / "ros_log")
    process = subprocess.Popen(
        [str(script)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        joined = _wait_for_node(executable, process, timeout_s=30)
        running = process.poll() is None
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert running, f"the node exited on its own ({process.returncode}):\n{stdout}\n{stderr}"
    assert joined, f"{executable} never appeared in the ROS graph:\n{stderr}"
    assert process.returncode == 0, f"exit status {process.returncode} on SIGINT:\n{stderr}"
    assert "Traceback" not in stderr, stderr


# --- the command line ------------------------------------------------------------------------


def test_python_m_tri_node_prints_version() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "tri_node", "--version"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"tri_node {tri_node.__version__}"


def test_cli_help_lists_subcommands_without_importing_numpy_or_rclpy() -> None:
    probe = (
        "import sys\n"
        "from tri_node.cli import main\n"
        "status = main(['--help'])\n"
        "print('heavy:', sorted({'numpy', 'rclpy', 'cv2'} & set(sys.modules)), status)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 0, done.stderr
    for name in ("demo", "bench", "replay", "simulate", "experiments", "play", "record", "soak"):
        assert f"  {name} " in done.stdout
    assert done.stdout.strip().endswith("heavy: [] 0")


@pytest.mark.parametrize(
    ("command", "given", "expected"),
    [("replay", None, "1"), ("replay", "3", "3"), ("simulate", None, None)],
)
def test_the_replay_runs_with_one_blas_thread_unless_told_otherwise(
    command: str, given: str | None, expected: str | None
) -> None:
    # The subcommand's module is replaced by one that reports the thread counts numpy's BLAS
    # would read: 1 for the replay unless the user set them, untouched for other commands.
    probe = (
        "import os, sys\n"
        "from tri_node import cli\n"
        "def report(argv):\n"
        "    print([os.environ.get(v) for v in cli.BLAS_THREAD_VARS])\n"
        "    return 0\n"
        "cli._load = lambda command: report\n"
        f"sys.exit(cli.main([{command!r}]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in cli.BLAS_THREAD_VARS}
    if given is not None:
        env.update({var: given for var in cli.BLAS_THREAD_VARS})
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str([expected] * len(cli.BLAS_THREAD_VARS))


def _fake_subcommand(monkeypatch: pytest.MonkeyPatch, module: str) -> None:
    fake = cli.Subcommand("fake", module, "a subcommand for this test")
    monkeypatch.setattr(cli, "SUBCOMMANDS", (*cli.SUBCOMMANDS, fake))
    monkeypatch.setitem(cli._BY_NAME, "fake", fake)


def test_cli_dispatches_arguments_and_exit_status(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[list[str]] = []

    def fake_main(argv: list[str]) -> int:
        calls.append(argv)
        return 7

    module = types.ModuleType("tri_node._fake_command")
    module.__spec__ = importlib.machinery.ModuleSpec(module.__name__, None)
    module.main = fake_main  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "tri_node._fake_command", module)
    _fake_subcommand(monkeypatch, "_fake_command")
    assert cli.main(["fake", "--flag", "value", "-x"]) == 7
    assert calls == [["--flag", "value", "-x"]]


def test_cli_reports_a_missing_subcommand_module(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _fake_subcommand(monkeypatch, "_no_such_module")
    assert cli.main(["fake"]) == cli.EXIT_UNAVAILABLE
    err = capsys.readouterr().err
    assert "tri_node fake: not implemented yet" in err
    assert "tri_node._no_such_module" in err


def test_cli_does_not_hide_a_broken_import_inside_a_subcommand(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _fake_subcommand(monkeypatch, "_broken")

    def import_module(name: str) -> types.ModuleType:
        raise ModuleNotFoundError("No module named 'some_dependency'", name="some_dependency")

    monkeypatch.setattr(cli.importlib, "import_module", import_module)
    with pytest.raises(ModuleNotFoundError, match="some_dependency"):
        cli.main(["fake"])


def test_cli_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["no_such_command"]) == 2
    assert "invalid choice: 'no_such_command'" in capsys.readouterr().err
    assert cli.main([]) == 2


# --- the ROS-free core -----------------------------------------------------------------------

_CORE_WITHOUT_ROS = textwrap.dedent(
    """
    import json, sys

    BLOCKED = ("rclpy", "rosbags", "cv2", "sensor_msgs", "std_msgs", "builtin_interfaces",
               "rosidl_runtime_py", "mcap", "mcap_ros2", "matplotlib", "msg_adapters")
    for name in BLOCKED:
        sys.modules[name] = None  # `import name` now raises ImportError
    before = set(sys.modules)

    import numpy as np
    from tri_node.triangulation import (
        METHODS, correct_matches, fundamental_from_projections, triangulate)

    # Call everything once, so imports hidden inside functions are exercised too.
    K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
    P0 = K @ np.eye(3, 4)
    P1 = K @ np.hstack((np.eye(3), [[-0.2], [0.0], [0.0]]))
    X = np.array([[0.1, -0.2, 4.0, 1.0], [-0.5, 0.3, 9.0, 1.0], [0.0, 0.0, 2.5, 1.0]])
    x0 = (X @ P0.T)[:, :2] / (X @ P0.T)[:, 2:] + 0.3
    x1 = (X @ P1.T)[:, :2] / (X @ P1.T)[:, 2:] - 0.3
    F = fundamental_from_projections(P0, P1)
    correct_matches(F, x0, x1, cost="l2")
    correct_matches(F, x0, x1, cost="l1")
    valid = {m: bool(triangulate(P0, P1, x0, x1, method=m).valid.all()) for m in METHODS}
    import tri_node.triangulation as core
    if hasattr(core, "triangulate_views"):
        for method in ("optimal", "linear_eigen"):
            result = core.triangulate_views(np.stack((P0, P1)), np.stack((x0, x1)), method=method)
            valid[f"views/{method}"] = bool(result.valid.all())

    stdlib = sys.stdlib_module_names
    new = {name.split(".")[0] for name in set(sys.modules) - before}
    foreign = sorted(n for n in new if n not in stdlib and n not in ("numpy", "tri_node"))
    print(json.dumps({"foreign": foreign, "valid": valid}))
    """
)


def test_core_imports_and_runs_without_ros_opencv_or_rosbags() -> None:
    done = subprocess.run(
        [sys.executable, "-c", _CORE_WITHOUT_ROS],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=ROOT,
    )
    assert done.returncode == 0, (
        f"the core failed with ROS, OpenCV and rosbags blocked:\n{done.stderr}"
    )
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["foreign"] == [], f"the core imported non-stdlib modules {report['foreign']}"
    assert all(report["valid"].values()), report["valid"]
