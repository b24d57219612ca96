"""Setuptools script of the tri_node ament_python package.

Name, version, description, maintainer and license are read from package.xml, the one place
they are written, so that colcon, pip and ``tri_node --version`` cannot disagree.
"""

import xml.etree.ElementTree as ET
from glob import glob
from pathlib import Path

from setuptools import Extension, find_packages, setup

HERE = Path(__file__).resolve().parent
MANIFEST = ET.parse(HERE / "package.xml").getroot()
PACKAGE = MANIFEST.findtext("name", "").strip()
MAINTAINER = MANIFEST.find("maintainer")


def _text(tag: str) -> str:
    """Return the whitespace-normalised text of the first ``tag`` element of package.xml."""
    return " ".join(MANIFEST.findtext(tag, "").split())


setup(
    name=PACKAGE,
    version=_text("version"),
    description=_text("description"),
    maintainer=_text("maintainer"),
    maintainer_email=MAINTAINER.get("email", "") if MAINTAINER is not None else "",
    license=_text("license"),
    python_requires=">=3.11",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={"": ["py.typed", "*.pyi"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py", root_dir=HERE))),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml", root_dir=HERE))),
    ],
    # The compiled kernels of the core (the C files of tri_node/triangulation/kernel/, one module).
    # optional=True: without a C compiler the package still installs and the core runs its numpy
    # code, which the kernel reproduces bit for bit. -ffp-contract=off keeps the compiler from
    # fusing a * b + c, which numpy never does; -fno-math-errno / -fno-trapping-math only let
    # sqrt inline and selects vectorise: nothing here changes an IEEE result (no -ffast-math).
    ext_modules=[
        Extension(
            "tri_node.triangulation._kernel",
            sorted(glob("tri_node/triangulation/kernel/*.c", root_dir=HERE)),
            depends=sorted(glob("tri_node/triangulation/kernel/*.h", root_dir=HERE)),
            extra_compile_args=[
                "-O3",
                "-std=c99",
                "-ffp-contract=off",
                "-fno-math-errno",
                "-fno-trapping-math",
                "-pthread",
            ],
            extra_link_args=["-pthread"],
            optional=True,
        )
    ],
    install_requires=["setuptools"],
    # As the ament_python template declares it: `colcon test` runs pytest on packages whose
    # test requirements name it (and falls back to unittest, which finds nothing here).
    extras_require={"test": ["pytest"]},
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "triangulation_node = tri_node.ros.node:main",
            "feature_matcher_node = tri_node.matching.node:main",
            "tri_node = tri_node.cli:main",
        ],
    },
)
