"""Pipeline config and cell files: round trips and clear errors."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from cellpose6d import registry
from cellpose6d.cell import Cell, default_cell
from cellpose6d.config import PipelineConfig, StageConfig
from cellpose6d.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_example_cell_matches_default():
    c = Cell.from_yaml(ROOT / "calibration" / "example_cell.yaml")
    d = default_cell()
    assert c.intrinsics == d.intrinsics
    assert np.allclose(c.T_base_cam, d.T_base_cam)
    assert c.bin.inner_size == d.bin.inner_size
    assert c.gripper.max_opening == d.gripper.max_opening
    assert len(c.bin.boxes()) == 5


def test_cell_missing_keys(tmp_path):
    d = default_cell().to_dict()
    del d["gripper"]["max_opening"]
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match="max_opening"):
        Cell.from_yaml(p)
    p.write_text("camera: [1, 2")
    with pytest.raises(ConfigError, match="not valid YAML"):
        Cell.from_yaml(p)
    with pytest.raises(ConfigError, match="does not exist"):
        Cell.from_yaml(tmp_path / "nope.yaml")


def test_config_yaml_roundtrip(tmp_path):
    cfg = PipelineConfig(refiner=StageConfig("kiss", {"voxel_size": 0.003}))
    cfg.to_yaml(tmp_path / "p.yaml")
    back = PipelineConfig.from_yaml(tmp_path / "p.yaml")
    assert back == cfg
    assert back.replace(refiner="icp-p2p").refiner.name == "icp-p2p"


def test_config_errors():
    with pytest.raises(ConfigError, match="unknown keys"):
        PipelineConfig.from_dict({"refinr": "icp-p2p"})
    with pytest.raises(ConfigError):
        PipelineConfig.from_dict({"refiner": {"params": {}}})
    with pytest.raises(ConfigError, match="registered"):
        registry.resolve("refiner", "no-such-refiner")
    with pytest.raises(ConfigError):
        registry.resolve("nope", "x")


def test_bin_boxes_enclose_inner_volume():
    b = default_cell().bin
    # The inner floor is the top of the floor box.
    size, T = b.boxes()[0]
    assert np.isclose(T[2, 3] + size[2] / 2, b.floor_height_base)
