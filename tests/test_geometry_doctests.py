"""Run the docstring examples of the geometry and metrics modules."""
import doctest
import importlib

import pytest

# importlib: ``cellpose6d.geometry.kabsch`` as an attribute is the function (re-exported), not the module.
MODULES = ["cellpose6d.geometry.rotations", "cellpose6d.geometry.kabsch", "cellpose6d.geometry.normals",
           "cellpose6d.geometry.symmetry", "cellpose6d.eval.metrics"]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    res = doctest.testmod(importlib.import_module(name))
    assert res.attempted > 0 and res.failed == 0
