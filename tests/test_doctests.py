"""Every example in the package's docstrings runs and prints what it says
(issue 15: the examples are documentation, so they are tested)."""

import doctest
import importlib
import pkgutil
import warnings

import pytest

import vitraj

MODULES = sorted(m.name for m in pkgutil.walk_packages(vitraj.__path__, "vitraj.")
                 if not m.name.endswith("__main__"))
WITH_EXAMPLES = []
for _name in MODULES:
    with warnings.catch_warnings():  # the old import paths of moved modules warn
        warnings.simplefilter("ignore", DeprecationWarning)
        _module = importlib.import_module(_name)
    if any(t.examples for t in doctest.DocTestFinder().find(_module)):
        WITH_EXAMPLES.append(_name)


def test_the_examples_are_found():
    assert {"vitraj.model.model", "vitraj.playback.realtime"} <= set(WITH_EXAMPLES)


@pytest.mark.parametrize("name", WITH_EXAMPLES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                             verbose=False, report=False)
    assert result.attempted > 0
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (run python -m doctest)"
