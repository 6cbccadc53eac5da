"""Run the docstring examples of the network-block, loss, refiner-helper and segmentation-metric modules."""
import doctest
import importlib

import pytest

MODULES = ["cellpose6d.nn.losses", "cellpose6d.nn.crop_net", "cellpose6d.refine.common", "cellpose6d.eval.segmentation"]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    res = doctest.testmod(importlib.import_module(name))
    assert res.attempted > 0 and res.failed == 0
