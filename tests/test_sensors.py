"""Depth-sensor models of the generator (docs/sensors.md), effect by effect on hand-built depth
maps whose answer is worked out by hand: quantisation steps, emitter shadows, flying pixels,
edge fattening, textureless holes, multipath, intensity noise; then model choice and seeds."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cellpose6d.cli import main as cli_main
from cellpose6d.data.synth.config import DepthNoiseConfig, KinectConfig, StereoConfig, SynthConfig, TofConfig
from cellpose6d.data.synth.look import view_sensor
from cellpose6d.data.synth.noise import (apply_sensor, dark_dropout, disparity_quantise, edge_decay_dropout,
                                         emitter_shadow, fatten_edges, flying_pixels, intensity_noise,
                                         multipath_bias, shift_image, stereo_depth, textureless_holes,
                                         tof_amplitude)
from cellpose6d.errors import ConfigError
from cellpose6d.types import CameraIntrinsics

K = CameraIntrinsics(500.0, 500.0, 79.5, 59.5, 160, 120)
FRONT = np.zeros((120, 160, 3), np.float32)
FRONT[..., 2] = -1.0  # normals facing the camera


def box_scene(near: float = 1.0, far: float = 2.0) -> np.ndarray:
    """Background at ``far``, a box at ``near`` in rows 40..79, columns 50..59."""
    z = np.full((120, 160), far, np.float32)
    z[40:80, 50:60] = near
    return z


def steps_of(z: np.ndarray) -> float:
    """Median spacing of the distinct depth values."""
    return float(np.median(np.diff(np.unique(z.astype(np.float64)))))


def test_structured_light_quantisation_grows_with_z_squared():
    # disparity_step 0.0029 / m: steps 0.0029 z^2 = 2.9 mm at 1 m, 11.6 mm at 2 m
    step = DepthNoiseConfig().disparity_step
    for z0, expect in ((1.0, 2.9e-3), (2.0, 11.6e-3)):
        z = np.linspace(z0 - 0.05, z0 + 0.05, 4001, dtype=np.float32)[None, :]
        assert steps_of(disparity_quantise(z, step)) == pytest.approx(expect, rel=0.03)


def test_structured_light_output_in_whole_millimetres_without_disparity_lattice():
    # the fitted default: no z^2 lattice, the driver's 1 mm output steps at 1 m and at 2 m alike
    off = KinectConfig(flying=False, shadow=False, dark=False, edge_decay=False, misregistration_px=0.0)
    for z0 in (1.0, 2.0):
        z = np.tile(np.linspace(z0 - 0.05, z0 + 0.05, 400, dtype=np.float32), (10, 1))
        out = apply_sensor("kinect", z, np.broadcast_to(FRONT[:1, :1], (10, 400, 3)), K, np.ones_like(z), z,
                           DepthNoiseConfig().all_off(), off, np.random.default_rng(0))
        assert steps_of(out) == pytest.approx(1e-3, rel=1e-3)
        np.testing.assert_allclose(out, np.round(z * 1000) / 1000, atol=1e-6)
    lattice = dataclasses.replace(off, disparity_quant=True, output_step_m=0.0)
    base = dataclasses.replace(DepthNoiseConfig().all_off(), disparity_quant=True)
    z = np.tile(np.linspace(1.95, 2.05, 400, dtype=np.float32), (10, 1))
    out = apply_sensor("kinect", z, np.broadcast_to(FRONT[:1, :1], (10, 400, 3)), K, np.ones_like(z), z, base,
                       lattice, np.random.default_rng(0))
    assert steps_of(out) == pytest.approx(11.6e-3, rel=0.03)


def test_stereo_disparity_rounding_steps_and_noise():
    # f b = 500 px * 0.05 m = 25 px m; 1/32 px disparity steps: z^2 / 32 / 25 = 1.25 mm at 1 m, 5 mm at 2 m
    rng = np.random.default_rng(0)
    for z0, expect in ((1.0, 1.25e-3), (2.0, 5.0e-3)):
        z = np.linspace(z0 - 0.05, z0 + 0.05, 4001, dtype=np.float32)[None, :]
        assert steps_of(stereo_depth(z, K, 0.05, 0.0, 1.0 / 32.0, rng)) == pytest.approx(expect, rel=0.03)
    # disparity noise 0.1 px: sigma_z = z^2 0.1 / 25 = 4 mm at 1 m, 16 mm at 2 m
    for z0, expect in ((1.0, 4e-3), (2.0, 16e-3)):
        z = np.full((200, 500), z0, np.float32)
        n = stereo_depth(z, K, 0.05, 0.1, 0.0, rng)
        assert float(np.std(n - z0)) == pytest.approx(expect, rel=0.05)
    assert (stereo_depth(np.zeros((2, 2), np.float32), K, 0.05, 0.1, 0.0, rng) == 0).all()


def test_emitter_shadow_is_the_hand_computed_band_beside_the_box():
    # f b / z: 37.5 px shift on the box (1 m), 18.75 px on the background (2 m): background columns
    # u with u - 18.75 > 50 - 37.5 (the box's first emitter column), i.e. u = 32..49, are shadowed
    z = box_scene()
    sh = emitter_shadow(z, K, 0.075)
    expect = np.zeros_like(sh)
    expect[40:80, 32:50] = True
    np.testing.assert_array_equal(sh, expect)
    # emitter on the other side: the band is on the right, columns 60..77
    expect = np.zeros_like(sh)
    expect[40:80, 60:78] = True
    np.testing.assert_array_equal(emitter_shadow(z, K, -0.075), expect)
    # a flat wall or a slanted plane casts no shadow
    ramp = np.tile(np.linspace(0.8, 1.6, 160, dtype=np.float32), (120, 1))
    assert not emitter_shadow(ramp, K, 0.075).any() and not emitter_shadow(np.full_like(z, 1.0), K, 0.075).any()


def test_flying_pixels_only_at_discontinuities_and_between_the_surfaces():
    z = box_scene()
    rng = np.random.default_rng(1)
    f = flying_pixels(z, 0.02, 1.0, rng)
    band = np.zeros(z.shape, bool)  # pixels whose 3x3 window straddles the box border
    band[39:81, 49:61] = True
    band[41:79, 51:59] = False
    changed = f != z
    assert not changed[~band].any()
    assert changed[band].mean() > 0.99  # t = 0 or 1 exactly is the only way to stay put
    assert (f[band] >= 1.0).all() and (f[band] <= 2.0).all()
    np.testing.assert_array_equal(flying_pixels(z, 0.02, 0.0, rng), z)
    # smooth surfaces (1 mm per px) and a 1.5 cm step below the 2 cm threshold: untouched
    ramp = np.tile(np.linspace(0.8, 0.96, 160, dtype=np.float32), (120, 1))
    np.testing.assert_array_equal(flying_pixels(ramp, 0.02, 1.0, rng), ramp)
    small = box_scene(1.0, 1.015)
    np.testing.assert_array_equal(flying_pixels(small, 0.02, 1.0, rng), small)


def test_dark_surfaces_drop_by_their_albedo():
    rng = np.random.default_rng(2)
    a = np.full((200, 200), 0.5, np.float32)
    a[:, :50], a[:, 50:100], a[:, 100:150] = 0.02, 0.08, 0.12
    d = dark_dropout(a, 0.04, 0.12, rng)
    assert d[:, :50].all() and not d[:, 100:].any()
    assert d[:, 50:100].mean() == pytest.approx(0.5, abs=0.03)  # half way between 0.04 and 0.12


def test_structured_light_edge_dropout_decays_with_distance_from_the_jump():
    # a vertical jump at column 80 of a large image: pixels d px away miss with p exp(-(d - 1) / L)
    z = np.full((2000, 160), 1.0, np.float32)
    z[:, 80:] = 1.5
    d = edge_decay_dropout(z, 0.02, 0.4, 2.0, np.random.default_rng(4))
    # depth_edges marks columns 79 and 80; column 80 + k is k px from column 80
    for k, expect in ((0, 0.4), (1, 0.4), (2, 0.4 * np.exp(-0.5)), (4, 0.4 * np.exp(-1.5))):
        assert d[:, 80 + k].mean() == pytest.approx(expect, abs=0.03)
        assert d[:, 79 - k].mean() == pytest.approx(expect, abs=0.03)
    assert d[:, :40].mean() < 0.001  # 39+ px away: exp(-19) * 0.4
    assert not edge_decay_dropout(np.full((50, 50), 1.0, np.float32), 0.02, 0.4, 2.0, np.random.default_rng(0)).any()


def test_misregistration_shifts_the_depth_image_by_whole_pixels():
    z = box_scene()
    s = shift_image(z, np.array([2.0, -1.0]))  # 2 px right, 1 px up
    np.testing.assert_array_equal(s[39:79, 52:62], 1.0)
    assert (s[:, :2] == 0).all() and (s[-1] == 0).all()  # uncovered: missing
    np.testing.assert_array_equal(s[:-1, 2:], z[1:, :-2])
    np.testing.assert_array_equal(shift_image(z, np.array([0.4, -0.4])), z)  # nearest pixel: no shift


def test_stereo_fattens_the_near_surface_into_the_background():
    z = box_scene()
    f = fatten_edges(z, 2, 0.01)
    fat = np.zeros(z.shape, bool)
    fat[38:82, 48:62] = True  # the box grown by 2 px (square window)
    np.testing.assert_array_equal(f[fat], 1.0)
    np.testing.assert_array_equal(f[~fat], 2.0)
    np.testing.assert_array_equal(fatten_edges(z, 0, 0.01), z)


def test_stereo_noise_does_not_fatten_a_flat_surface():
    # Fattening is decided on the scene's depth edges, not on the noise: a noisy plane keeps its
    # depth (the noise alone would make a pixel's 5 x 5 neighbourhood hold one 1 cm nearer often)
    rng = np.random.default_rng(3)
    plane = np.full((120, 160), 1.1, np.float32)
    off = DepthNoiseConfig().all_off()
    cfg = dataclasses.replace(StereoConfig(), disparity_sigma_px=0.3, occlusion=False, textureless=False)
    grey = np.full(plane.shape, 100.0, np.float32)
    out = apply_sensor("stereo", plane, FRONT, K, np.ones(plane.shape, np.float32), grey, off, cfg, rng)
    sigma = 1.1 ** 2 * 0.3 / (500.0 * 0.05)  # m
    assert abs(float(np.median(out[out > 0])) - 1.1) < 0.1 * sigma
    # a true edge still fattens: the box grows by fatten_px into the background, at the box's depth
    z = box_scene()
    out = apply_sensor("stereo", z, FRONT, K, np.ones(z.shape, np.float32), grey, off,
                       dataclasses.replace(cfg, disparity_sigma_px=0.0, subpixel=0.0), rng)
    np.testing.assert_allclose(out[38:82, 48:62], 1.0, atol=1e-6)
    np.testing.assert_allclose(out[:30], 2.0, atol=1e-6)


def test_textureless_holes_need_no_texture_and_no_pattern():
    cfg = StereoConfig(projector_x_m=0.0)
    z = np.full((120, 160), 2.0, np.float32)
    flat = np.full(z.shape, 100.0, np.float32)
    checker = ((np.indices(z.shape).sum(0) // 4) % 2 * 80.0 + 60.0).astype(np.float32)
    dark = np.full(z.shape, 0.1, np.float32)  # pattern 0.1 / 4 = 0.025 < 0.06
    bright = np.full(z.shape, 0.9, np.float32)  # 0.225 > 0.06
    assert textureless_holes(z, FRONT, K, dark, flat, cfg).all()
    assert not textureless_holes(z, FRONT, K, dark, checker, cfg).any()
    assert not textureless_holes(z, FRONT, K, bright, flat, cfg).any()
    # bright but in the projector's shadow: no pattern there, so the hole is exactly the shadow
    zb = box_scene()
    cfg_p = StereoConfig(projector_x_m=0.075)
    h = textureless_holes(zb, FRONT, K, bright, flat, cfg_p)
    np.testing.assert_array_equal(h, emitter_shadow(zb, K, 0.075))


def _v_shape(sign: float) -> np.ndarray:
    """Two planes meeting along column 80: inverse depth 1/1.2 +/- 0.001 |u - 80| (planar on each
    side); sign +1: the fold is the farthest line (concave corner), -1: the nearest (convex ridge)."""
    u = np.arange(160, dtype=np.float64)
    w = 1.0 / 1.2 + sign * 0.001 * np.abs(u - 80)
    return np.tile((1.0 / w).astype(np.float32), (120, 1))


def test_multipath_only_in_concave_corners():
    r = 6
    concave = multipath_bias(_v_shape(+1.0), r, 0.5, 0.03, 0.02)
    inner = np.zeros(concave.shape, bool)
    inner[r:-r, r:-r] = True
    near_fold = np.zeros(concave.shape, bool)
    near_fold[:, 80 - r:81 + r] = True
    assert (concave[inner & near_fold & (np.abs(np.arange(160) - 80) <= r - 1)[None, :]] > 1e-4).all()
    assert np.abs(concave[~near_fold]).max() < 1e-6  # exactly planar there
    # the fold pixel: mean |u - 80| over 13 columns is 42 / 13 px, c = 0.001 * 42/13 * 1.2, bias = 0.5 z c
    assert concave[60, 80] == pytest.approx(0.5 * 1.2 * (0.001 * 42 / 13 * 1.2), rel=1e-3)
    assert np.abs(multipath_bias(_v_shape(-1.0), r, 0.5, 0.03, 0.02)).max() < 1e-6  # convex ridge
    assert np.abs(multipath_bias(box_scene(), r, 0.5, 0.03, 0.02)).max() < 1e-6  # occlusion edge


def test_tof_noise_follows_the_returned_amplitude():
    rng = np.random.default_rng(3)
    z = np.full((300, 300), 1.0, np.float32)
    normals = np.zeros((300, 300, 3), np.float32)
    normals[..., 2] = -1.0
    Kb = CameraIntrinsics(5000.0, 5000.0, 149.5, 149.5, 300, 300)  # narrow field: cos ~ 1
    a = np.ones(z.shape, np.float32)
    a[:, 150:] = 0.25
    amp = tof_amplitude(z, normals, Kb, a)
    n = intensity_noise(z, amp, 0.002, 0.05, rng)
    s_white, s_grey = float(np.std(n[:, :150] - 1)), float(np.std(n[:, 150:] - 1))
    assert s_white == pytest.approx(0.002, rel=0.05) and s_grey == pytest.approx(0.004, rel=0.05)
    # at 2 m the amplitude falls by 4, the noise doubles
    n2 = intensity_noise(2 * z, tof_amplitude(2 * z, normals, Kb, a), 0.002, 0.05, rng)
    assert float(np.std(n2[:, :150] - 2)) == pytest.approx(0.004, rel=0.05)
    # too little light: missing
    out = apply_sensor("tof", z, normals, Kb, np.full(z.shape, 0.005, np.float32), np.zeros(z.shape, np.float32),
                       DepthNoiseConfig().all_off(), TofConfig(), rng)
    assert (out == 0).all()


@pytest.mark.parametrize("model", ["basic", "kinect", "stereo", "tof"])
def test_each_model_is_deterministic_per_seed(model):
    z = box_scene()
    albedo = np.full(z.shape, 0.5, np.float32)
    grey = np.full(z.shape, 100.0, np.float32)
    params = {"basic": None, "kinect": KinectConfig(), "stereo": StereoConfig(), "tof": TofConfig()}[model]
    run = [apply_sensor(model, z, FRONT, K, albedo, grey, DepthNoiseConfig(), params, np.random.default_rng(s))
           for s in (5, 5, 6)]
    assert run[0].dtype == np.float32 and run[0].shape == z.shape
    np.testing.assert_array_equal(run[0], run[1])
    assert not np.array_equal(run[0], run[2])
    valid = run[0] > 0
    assert 0.5 < valid.mean() < 1.0  # some artefact removes depth, most survives
    # nothing outside the scene's depth range, but for the noise
    assert z.min() - 0.08 < run[0][valid].min() and run[0][valid].max() < z.max() + 0.08


def test_mixed_draws_models_by_weight_and_config_errors():
    cfg = SynthConfig.randomised()
    assert cfg.sensor == "mixed" and SynthConfig().sensor == "basic"
    rng = np.random.default_rng(0)
    names = [view_sensor(cfg, rng)[0] for _ in range(600)]
    for n in ("kinect", "stereo", "tof"):
        assert names.count(n) / 600 == pytest.approx(1 / 3, abs=0.06)
    only = dataclasses.replace(cfg, kinect=KinectConfig(weight=0.0), tof=TofConfig(weight=0.0))
    assert {view_sensor(only, rng)[0] for _ in range(50)} == {"stereo"}
    # the look scales the model's own value noise within look.depth_noise_scale
    sig = [view_sensor(only, rng)[1].disparity_sigma_px / StereoConfig().disparity_sigma_px for _ in range(200)]
    lo, hi = cfg.look.depth_noise_scale
    assert lo <= min(sig) and max(sig) <= hi and max(sig) - min(sig) > 0.5 * (hi - lo)
    with pytest.raises(ConfigError, match="sensor must be one of"):
        SynthConfig(sensor="lidar").validate()
    with pytest.raises(ConfigError, match="positive weight"):
        dataclasses.replace(only, sensor="mixed", stereo=StereoConfig(weight=0.0)).validate()
    with pytest.raises(ConfigError, match="unknown key"):
        SynthConfig.from_dict({"tof": {"multipath_strength": 1.0}})
    assert SynthConfig.from_dict({"sensor": "tof", "tof": {"multipath_gain": 0.2}}).tof.multipath_gain == 0.2


def test_cli_synth_sensor_flag_writes_that_model(tmp_path):
    rc = cli_main(["synth", "--objects", "hex_nut,flange", "--frames", "2", "--seed", "1", "--out", str(tmp_path / "o"),
                   "--width", "160", "--height", "120", "--max-parts", "2", "--no-progress", "--randomised",
                   "--sensor", "tof"])
    assert rc == 0
    meta = json.loads((tmp_path / "o" / "synth_config.json").read_text())
    assert meta["config"]["sensor"] == "tof" and meta["config"]["look"]["enabled"] is True
    with pytest.raises(SystemExit) as e:  # argparse refuses an unknown model by name
        cli_main(["synth", "--objects", "hex_nut", "--frames", "1", "--out", str(tmp_path / "p"), "--sensor", "sonar"])
    assert e.value.code == 2


def test_cli_config_file_is_read_on_top_of_the_randomised_preset(tmp_path):
    import argparse

    from cellpose6d.data.synth.cli import add_arguments, build_config

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    (tmp_path / "s.yaml").write_text("tof: {multipath_gain: 0.2}\ncamera: {max_tilt_deg: 5.0}\n")
    base = ["--frames", "1", "--out", str(tmp_path / "o"), "--config", str(tmp_path / "s.yaml")]
    cfg = build_config(ap.parse_args(base + ["--randomised"]))
    assert cfg.sensor == "mixed" and cfg.look.enabled and cfg.tof.multipath_gain == 0.2
    assert cfg.camera.max_tilt_deg == 5.0 and cfg.camera.fx_range == SynthConfig.randomised().camera.fx_range
    cfg = build_config(ap.parse_args(base + ["--sensor", "stereo"]))  # without the preset: the defaults
    assert cfg.sensor == "stereo" and not cfg.look.enabled and cfg.tof.multipath_gain == 0.2
    (tmp_path / "bad.yaml").write_text("stereo: {baseline: 0.05}\n")
    with pytest.raises(ConfigError, match="unknown key"):
        build_config(ap.parse_args(["--frames", "1", "--out", "x", "--config", str(tmp_path / "bad.yaml")]))
