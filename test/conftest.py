"""Project-wide pytest setup: a derandomized Hypothesis profile and an isolated ROS 2 graph.

The ROS variables are set at import time, before any test module can call ``rclpy.init``, so
the DDS traffic of a test run stays on this machine and on its own domain. Fixtures of a test
area belong in that area's own helper module, not here.
"""

import os
import secrets

from hypothesis import settings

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
