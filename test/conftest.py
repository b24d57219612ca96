"""Project-wide pytest setup: a derandomized Hypothesis profile and an isolated ROS 2 graph.

The ROS variables are set at import time, before any test module can call ``rclpy.init``, so
the DDS traffic of a test run stays on this machine and on its own domain. Fixtures of a test
area belong in that area's own helper module, not here.
"""

import os
import secrets
import sys
from pathlib import Path

from hypothesis import settings


def _test_the_built_package() -> None:
    """Under ``colcon test``, import the package colcon built, not the source tree beside it.

    colcon runs ``python -m pytest`` in the package's source directory with the workspace's
    install on PYTHONPATH; ``-m`` puts that directory first on ``sys.path``, and there the
    compiled kernel was never built (colcon builds it into ``build/`` and installs it). When
    the source tree has no kernel and an installed copy on PYTHONPATH has one, the source
    directory leaves ``sys.path``, so the tests run what colcon built and installed.
    """
    root = Path(__file__).resolve().parents[1]
    if any((root / "tri_node" / "triangulation").glob("_kernel*.so")):
        return  # an in-place build: the editable install, colcon's --symlink-install
    installed = [
        entry
        for entry in os.environ.get("PYTHONPATH", "").split(os.pathsep)
        if entry and any((Path(entry) / "tri_node" / "triangulation").glob("_kernel*.so"))
    ]
    if installed and "tri_node" not in sys.modules:
        sys.path[:] = [p for p in sys.path if Path(p or os.curdir).resolve() != root]


_test_the_built_package()

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(secrets.randbelow(102)))  # 0..101

# Derandomized: every run explores the same examples, so a failure reproduces exactly; the
# example database is off because a derandomized run never replays from it.
settings.register_profile(
    "ci", derandomize=True, deadline=None, max_examples=50, print_blob=True, database=None
)
settings.load_profile("ci")


def pytest_report_header() -> list[str]:
    """Show the ROS graph settings in the pytest header (to reproduce a DDS failure)."""
    return [
        f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}"
    ]
