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
    with pytest.raises(ConfigError, match=r"config\.refinr: unknown key"):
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


@pytest.mark.parametrize("bad, path", [
    ({"verify": {"min_score": "high"}}, "config.verify.min_score"),
    ({"verify": {"min_score": 1.5}}, "config.verify.min_score"),
    ({"verify": {"enabled": "no"}}, "config.verify.enabled"),
    ({"grasps": {"max_grasps": "five"}}, "config.grasps.max_grasps"),
    ({"grasps": {"max_grasps": 0}}, "config.grasps.max_grasps"),
    ({"grasps": {"max_grasp": 3}}, "config.grasps.max_grasp"),
    ({"grasps": {"max_free_grasps": 0}}, "config.grasps.max_free_grasps"),
    ({"grasps": {"max_free_grasps": 2.0}}, "config.grasps.max_free_grasps"),
    ({"grasps": {"max_free_grasp": 2}}, "config.grasps.max_free_grasp"),
    ({"collision": {"penetration_tol": -0.001}}, "config.collision.penetration_tol"),
    ({"num_threads": "2.5"}, "config.num_threads"),
    ({"num_threads": 2.5}, "config.num_threads"),
    ({"num_threads": 0}, "config.num_threads"),
    ({"max_candidates": -1}, "config.max_candidates"),
    ({"fallback_max_violation": 1.5}, "config.fallback_max_violation"),
    ({"device": "gpu"}, "config.device"),
    ({"estimator": {"name": "fpfh", "parms": {}}}, "config.estimator.parms"),
    ({"estimator": {"name": "fpfh", "params": [1, 2]}}, "config.estimator.params"),
    ({"estimator": 3}, "config.estimator"),
    ({"verify": "on"}, "config.verify"),
])
def test_config_bad_values_name_the_field(bad, path):
    with pytest.raises(ConfigError) as e:
        PipelineConfig.from_dict(bad)
    assert str(e.value).startswith(path + ":"), str(e.value)


def test_config_direct_construction_and_replace_are_validated():
    with pytest.raises(ConfigError, match="fallback_max_violation"):
        PipelineConfig(fallback_max_violation=1.5)
    with pytest.raises(ConfigError, match="max_grasps"):
        PipelineConfig().replace(grasps={"max_grasps": "five"})
    with pytest.raises(ConfigError, match="name"):
        StageConfig("")


def test_max_free_grasps_goes_from_yaml_to_the_grasp_filter(tmp_path):
    import cellpose6d as cp
    from cellpose6d.collide.grasps import GraspFilter

    assert PipelineConfig().grasps.max_free_grasps is None  # off: every grasp checked
    (tmp_path / "c.yaml").write_text("estimator: fpfh\nrefiner: icp-p2l\nsegmenter: classical\n"
                                     "fallback_estimator: null\nfallback_max_violation: null\n"
                                     "grasps: {max_grasps: 4, max_free_grasps: 2}\n")
    cfg = PipelineConfig.from_yaml(tmp_path / "c.yaml")
    assert (cfg.grasps.max_grasps, cfg.grasps.max_free_grasps) == (4, 2)
    with cp.Pipeline(["hex_nut"], config=cfg) as p:
        assert (p.grasp_filter.max_grasps, p.grasp_filter.max_free_grasps) == (4, 2)
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ConfigError, match="max_free_grasps"):
            GraspFilter(max_free_grasps=bad)


def test_default_config_is_the_product_default_and_the_pipeline_uses_it():
    """One definition: PipelineConfig(), product_default() and Pipeline() without a config agree;
    with the shipped estimator weights that is the learned path, else the classical one."""
    import cellpose6d as cp
    from cellpose6d.config import DEFAULT_ESTIMATOR, WEIGHTS_DIR

    assert PipelineConfig() == PipelineConfig.product_default()
    learned = (WEIGHTS_DIR / f"{DEFAULT_ESTIMATOR}.pt").is_file()
    assert PipelineConfig().estimator.name == (DEFAULT_ESTIMATOR if learned else "fpfh")
    with cp.Pipeline(["hex_nut"]) as p:
        assert p.config == PipelineConfig()
        assert p.estimator.name == PipelineConfig().estimator.name
    classical = PipelineConfig.classical()
    assert (classical.estimator.name, classical.segmenter.name, classical.fallback_estimator) == \
        ("fpfh", "classical", None)


def test_yaml_files_are_read_as_mappings_or_refused(tmp_path):
    from cellpose6d.errors import InputError
    from cellpose6d.yamlio import read_yaml_mapping

    (tmp_path / "empty.yaml").write_text("")
    assert read_yaml_mapping(tmp_path / "empty.yaml", "cell file") == {}
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping at top level, got list"):
        read_yaml_mapping(tmp_path / "list.yaml", "cell file")
    (tmp_path / "bytes.yaml").write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ConfigError, match="not valid YAML"):
        read_yaml_mapping(tmp_path / "bytes.yaml", "cell file")
    with pytest.raises(InputError, match="depth camera file .* does not exist"):
        read_yaml_mapping(tmp_path / "nope.yaml", "depth camera file", missing=InputError)


def test_parts_scored_on_averaged_depth_need_the_higher_threshold():
    from cellpose6d.config import VerifyConfig

    v = VerifyConfig()
    assert v.ready_threshold(False) == v.min_score == 0.75 and v.ready_threshold(True) == 0.85
    assert VerifyConfig(min_score=0.9).ready_threshold(True) == 0.9  # never below min_score
    with pytest.raises(ValueError):
        VerifyConfig(min_score_averaged=1.5)
