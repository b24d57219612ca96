"""The ``Examples`` sections of the public API run, and every public name has one.

Sections: the examples of each module (doctest, with the compiled kernels and without), every
public function and class of a package face has an Examples section, every module defining one
is run here.

To cover a new module, add it to ``DOCTEST_MODULES``; a package face, or a public module
with its own ``__all__`` (``tri_node.triangulation.records``), also goes in ``FACES``.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import re
from contextlib import AbstractContextManager, nullcontext

import pytest

from tri_node.triangulation.records import use_kernel

#: Package faces: every function or class named in their ``__all__`` has an Examples section.
FACES = ("msg_adapters", "tri_node.triangulation")

#: Modules whose examples run; each must hold at least one.
DOCTEST_MODULES = (
    "msg_adapters._camera_info",
    "msg_adapters._image",
    "msg_adapters._matches",
    "msg_adapters._point_cloud",
    "msg_adapters._protocols",
    "msg_adapters._wire",
    "msg_adapters.errors",
    "tri_node.triangulation._core",
    "tri_node.triangulation._fundamental",
    "tri_node.triangulation._multiview",
    "tri_node.triangulation._polynomial",
    "tri_node.triangulation._result",
    "tri_node.triangulation.records",
    "tri_node.matching.matcher",
    "tri_node.data.stereo",
    "tri_node.bag.messages",
    "tri_node.bag.summary",
)

#: The core's examples run again on the numpy path, as on a machine without a C compiler.
CORE = "tri_node.triangulation."

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE

#: A numpydoc Examples heading followed (somewhere in the section) by a doctest prompt.
EXAMPLES = re.compile(r"^Examples\n-{8,}\n(?:.*\n)*?>>> ", re.MULTILINE)


def _kernel_cases() -> list[object]:
    cases: list[object] = [pytest.param(name, True, id=name) for name in DOCTEST_MODULES]
    cases += [
        pytest.param(name, False, id=f"{name}-numpy")
        for name in DOCTEST_MODULES
        if name.startswith(CORE)
    ]
    return cases


def _public_objects() -> list[tuple[str, object]]:
    """``(face.name, object)`` for every function or class in the faces' ``__all__``."""
    found: list[tuple[str, object]] = []
    for face in FACES:
        package = importlib.import_module(face)
        for name in package.__all__:
            obj = getattr(package, name)
            if inspect.isfunction(obj) or inspect.isclass(obj):
                found.append((f"{face}.{name}", obj))
    return found


# --------------------------------------------------------------------------------------------
# The examples run
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("module_name", "kernel"), _kernel_cases())
def test_examples_pass(module_name: str, kernel: bool) -> None:
    module = importlib.import_module(module_name)
    # globs={}: every example imports what it uses, as a reader copying it has to.
    tests = doctest.DocTestFinder().find(module, globs={})
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    report: list[str] = []
    switch: AbstractContextManager[None] = nullcontext() if kernel else use_kernel(False)
    with switch:
        for test in tests:
            runner.run(test, out=report.append, clear_globs=True)
    assert runner.tries > 0, f"{module_name} holds no examples"
    assert runner.failures == 0, "".join(report)


# --------------------------------------------------------------------------------------------
# Every public name has examples
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("qualified_name", "obj"), [pytest.param(*case, id=case[0]) for case in _public_objects()]
)
def test_public_name_has_examples(qualified_name: str, obj: object) -> None:
    doc = inspect.getdoc(obj) or ""
    assert EXAMPLES.search(doc), f"{qualified_name} has no Examples section with a >>> example"


def test_every_module_with_public_names_runs_its_examples() -> None:
    modules = {getattr(obj, "__module__", None) for _, obj in _public_objects()}
    missing = sorted(str(name) for name in modules - set(DOCTEST_MODULES))
    assert not missing, f"add {missing} to DOCTEST_MODULES"


def test_examples_heading_pattern() -> None:
    # The check above is only as good as its pattern: it finds a section and misses prose.
    assert EXAMPLES.search("Text.\n\nExamples\n--------\n>>> 1 + 1\n2\n")
    assert EXAMPLES.search("Examples\n--------\nTwo cameras:\n\n>>> 1\n1\n")
    assert not EXAMPLES.search("Examples are below.\n\n>>> 1\n1\n")
    assert not EXAMPLES.search("Examples\n--------\nNone yet.\n")
