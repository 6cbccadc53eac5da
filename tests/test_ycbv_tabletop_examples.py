"""The YCB-Video table-top render settings (examples/ycbv_tabletop_*.yaml) load and render as
documented: the Kinect calibration, a shallow tray, randomised looks and the mixed sensor."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cellpose6d.cell import Cell
from cellpose6d.data.synth.cli import add_arguments, build_config
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.objects.library import load_builtin

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
YCBV_FX, YCBV_FY = 1066.778, 1067.487  # the dataset's scene_camera.json


def _config():
    p = argparse.ArgumentParser()
    add_arguments(p)
    return build_config(p.parse_args(["--frames", "1", "--out", "unused", "--randomised",
                                      "--config", str(EXAMPLES / "ycbv_tabletop_synth.yaml")]))


def test_config_keeps_the_randomised_look_with_the_kinect_calibration():
    cfg = _config()
    lo, hi = cfg.camera.fx_range
    assert lo <= YCBV_FX <= hi and hi - lo <= 20.0
    assert cfg.look.enabled and cfg.sensor == "mixed" and cfg.kinect.weight > cfg.stereo.weight
    assert cfg.camera.width == 640 and cfg.camera.height == 480


def test_cell_is_a_shallow_tray_with_the_dataset_camera():
    cell = Cell.from_yaml(EXAMPLES / "ycbv_tabletop_cell.yaml")
    assert cell.bin.inner_size[2] <= 0.03 and min(cell.bin.inner_size[:2]) >= 0.4
    assert abs(cell.intrinsics.fx - YCBV_FX) < 1e-6 and abs(cell.intrinsics.fy - YCBV_FY) < 1e-6


def test_rendered_frame_has_the_calibrated_focal_length_and_parts_on_the_tray():
    cfg, cell = _config(), Cell.from_yaml(EXAMPLES / "ycbv_tabletop_cell.yaml")
    lib = load_builtin(with_grasps=False)
    s = next(iter(iter_synth_frames(lib, 1, seed=3, config=cfg, cell=cell)))
    assert abs(s.frame.intrinsics.fx - YCBV_FX) < 10.0
    assert s.gt, "no part landed on the tray"
    floor = cell.bin.floor_height_base
    for g in s.gt:
        z_base = (s.frame.T_base_cam @ g.T_cam_obj)[2, 3]
        assert floor - 0.005 < z_base < floor + 0.25  # resting on the tray
