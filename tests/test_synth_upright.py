"""The ``upright`` layout: parts rest on the support in one of their stable poses (up to yaw),
apart from each other, deterministically; the ``pile`` default is untouched. Small frames
(160x120) and the parts whose stable poses take a fraction of a second keep it fast."""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cellpose6d.cell import Cell, default_cell
from cellpose6d.data.synth.cli import add_arguments, build_config
from cellpose6d.data.synth.config import CameraConfig, SynthConfig, UprightConfig
from cellpose6d.data.synth.generator import SceneSampler, iter_synth_frames
from cellpose6d.data.synth.scene import sample_camera
from cellpose6d.data.synth.upright import library_stable_poses, polygon_gap, stable_poses
from cellpose6d.errors import ConfigError
from cellpose6d.objects.library import load_builtin

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
FAST = ["l_bracket", "housing", "hex_nut", "pipe_tee"]


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False).subset(FAST)


@pytest.fixture(scope="module")
def table_cell():
    return Cell.from_yaml(EXAMPLES / "tabletop_cell.yaml")


def upright_cfg(**kw) -> SynthConfig:
    base = dict(camera=dataclasses.replace(SynthConfig.tabletop().camera, width=160, height=120),
                views_per_scene=2, min_parts=3, max_parts=6, layout="upright",
                upright=UprightConfig(area_m=(0.4, 0.3)))
    base.update(kw)
    return SynthConfig(**base).validate()


def _layouts(lib, cell, cfg, n_scenes, seed=0):
    """(models, T_base_obj) of ``n_scenes`` layouts, as the generator draws them."""
    sampler = SceneSampler(lib, cell, cfg)
    out = []
    for s in range(n_scenes):
        rng = np.random.default_rng(np.random.SeedSequence([seed, s]))
        models, poses, _, _ = sampler.sample(rng)
        out.append((models, poses))
    sampler.close()
    return out


def test_parts_rest_on_the_table_in_one_of_their_stable_poses_up_to_yaw(lib, table_cell):
    cfg = upright_cfg()
    n = 0
    for models, poses in _layouts(lib, table_cell, cfg, 4):
        assert len(models) >= 2
        for m, T in zip(models, poses):
            z = np.asarray(m.mesh.vertices) @ T[:3, :3].T + T[:3, 3]
            assert abs(z[:, 2].min() - table_cell.table.height) < 1e-3  # resting, within a mm of the plane
            up_obj = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # the world's up in the part's frame
            sp = library_stable_poses(lib, m)
            ups = np.stack([Tk[:3, :3].T @ np.array([0.0, 0.0, 1.0]) for Tk in sp.transforms])
            assert np.max(ups @ up_obj) > 1 - 1e-9  # the same resting face: the pose differs by a yaw only
            n += 1
    assert n >= 10


def test_parts_do_not_overlap_and_stay_on_the_support(lib, table_cell):
    cfg = upright_cfg(min_parts=6, max_parts=8)
    for models, poses in _layouts(lib, table_cell, cfg, 3, seed=4):
        cm = trimesh.collision.CollisionManager()
        for k, (m, T) in enumerate(zip(models, poses)):
            cm.add_object(str(k), m.mesh, transform=T)
            v = np.asarray(m.mesh.vertices) @ T[:3, :3].T + T[:3, 3]
            c = np.array(table_cell.table.centre_xy)
            assert np.all(np.abs(v[:, :2] - c) <= np.array(cfg.upright.area_m) / 2 + 1e-9)
        assert not cm.in_collision_internal()
        assert cm.min_distance_internal() >= cfg.upright.gap_m - 1e-6  # footprints kept gap_m apart


def test_stable_poses_of_a_box_are_its_six_faces_weighted_by_size():
    box = trimesh.creation.box(extents=[0.1, 0.06, 0.02])
    sp = stable_poses(box)
    assert len(sp.probs) == 6 and abs(sp.probs.sum() - 1) < 1e-9
    heights = [float((np.asarray(box.vertices) @ T[:3, :3].T + T[:3, 3])[:, 2].max()) for T in sp.transforms]
    assert heights[0] == pytest.approx(0.02) and heights[1] == pytest.approx(0.02)  # lying flat: most likely
    assert sp.probs[0] > 0.3 and sp.probs[-1] < 0.1                                # on its smallest face: least
    assert len(stable_poses(box, min_probability=0.2).probs) == 2


def test_stable_poses_are_cached_per_library(lib):
    m = lib["housing"]
    assert library_stable_poses(lib, m) is library_stable_poses(lib, m)
    other = load_builtin(with_grasps=False).subset(["housing"])
    assert library_stable_poses(other, other["housing"]) is not library_stable_poses(lib, m)


def test_polygon_gap_separates_and_detects_overlap():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert polygon_gap(sq, sq + [1.5, 0]) == pytest.approx(0.5)
    assert polygon_gap(sq, sq + [0.5, 0.5]) < 0
    tri = np.array([[0, 0], [1, 0], [0, 1.0]])
    assert 0 < polygon_gap(tri, tri + [0.6, 0.6]) <= np.hypot(0.1, 0.1) + 1e-12  # a lower bound on the distance


def test_same_seed_same_frames_bitwise_other_seed_differs(lib, table_cell):
    cfg = upright_cfg()

    def digest(seed):
        h = hashlib.sha256()
        for s in iter_synth_frames(lib, 4, seed=seed, config=cfg, cell=table_cell):
            h.update(s.frame.depth.tobytes()), h.update(s.frame.rgb.tobytes())
            for g in s.gt:
                h.update(np.asarray(g.T_cam_obj).tobytes()), h.update(g.mask_visib.tobytes())
        return h.hexdigest()

    assert digest(3) == digest(3) != digest(4)


def test_frames_show_the_standing_parts_from_oblique_views(lib, table_cell):
    cfg = upright_cfg(views_per_scene=3)
    for s in iter_synth_frames(lib, 3, seed=1, config=cfg, cell=table_cell):
        assert s.gt and max(g.visib_fract for g in s.gt) > 0.5
        T = s.frame.T_base_cam
        tilt = np.degrees(np.arccos(-T[2, 2]))  # optical axis against straight down
        assert 20.0 - 1e-6 <= tilt <= 70.0 + 1e-6
        assert T[2, 1] < 0  # level horizon: image down (+y) points down in the world


def test_upright_in_a_bin_stands_on_the_floor(lib):
    cell = default_cell()
    cfg = upright_cfg(upright=UprightConfig())
    for models, poses in _layouts(lib, cell, cfg, 2):
        for m, T in zip(models, poses):
            T_bin_obj = np.linalg.inv(cell.bin.T_base_bin) @ T
            v = np.asarray(m.mesh.vertices) @ T_bin_obj[:3, :3].T + T_bin_obj[:3, 3]
            assert abs(v[:, 2].min() - cell.bin.floor) < 1e-3
            assert np.all(np.abs(v[:, :2]) <= np.array(cell.bin.inner_size[:2]) / 2)


def test_distractors_stand_apart_from_the_parts(lib, table_cell):
    cfg = upright_cfg().with_distractors((2, 3), kinds=("box", "cylinder"))
    s = next(iter(iter_synth_frames(lib, 1, seed=2, config=cfg, cell=table_cell)))
    assert s.extras["distractors"]
    T_base_cam = s.frame.T_base_cam
    cm = trimesh.collision.CollisionManager()
    for k, g in enumerate(s.gt):
        cm.add_object(f"p{k}", lib[g.obj_id].mesh, transform=T_base_cam @ g.T_cam_obj)
    for k, (d, T) in enumerate(zip(s.extras["distractors"], s.extras["distractor_poses"])):
        cm.add_object(f"d{k}", d.mesh, transform=T_base_cam @ T)
        v = np.asarray(d.mesh.vertices) @ (T_base_cam @ T)[:3, :3].T + (T_base_cam @ T)[:3, 3]
        assert abs(v[:, 2].min()) < 1e-3
    assert not cm.in_collision_internal()


def test_default_is_the_pile_and_upright_settings_do_not_touch_it(lib):
    assert SynthConfig().layout == "pile"
    small = CameraConfig(width=160, height=120)
    a = list(iter_synth_frames(lib, 2, seed=5, config=SynthConfig(camera=small, views_per_scene=1)))
    b = list(iter_synth_frames(lib, 2, seed=5, config=SynthConfig(
        camera=small, views_per_scene=1, upright=UprightConfig(gap_m=0.05, area_m=(0.2, 0.2), attempts=3))))
    for x, y in zip(a, b):
        assert np.array_equal(x.frame.depth, y.frame.depth) and np.array_equal(x.frame.rgb, y.frame.rgb)
        assert all(np.array_equal(g.T_cam_obj, h.T_cam_obj) for g, h in zip(x.gt, y.gt))
    # The default camera's draws are those the generator made before tilt bands and level rolls.
    rng = np.random.default_rng(0)
    T = [sample_camera(default_cell(), CameraConfig(), rng) for _ in range(3)][2]
    np.testing.assert_allclose(T[:3], [[-0.256725936, -0.963085346, -0.080984005, 0.724056979],
                                       [-0.95027733, 0.266813933, -0.160571856, 0.128469093],
                                       [0.176252063, 0.035734304, -0.983696228, 1.082763172]], atol=2e-9)
    assert int(rng.integers(2 ** 31)) == 172656924


def test_cli_reaches_the_layout_and_the_tabletop_preset():
    p = argparse.ArgumentParser()
    add_arguments(p)
    base = ["--frames", "1", "--out", "unused"]
    assert build_config(p.parse_args(base)).layout == "pile"
    assert build_config(p.parse_args(base + ["--layout", "upright"])).layout == "upright"
    cfg = build_config(p.parse_args(base + ["--tabletop"]))
    assert cfg.layout == "upright" and cfg.camera.min_tilt_deg == 20.0 and cfg.camera.level_roll
    assert build_config(p.parse_args(base + ["--tabletop", "--layout", "pile"])).layout == "pile"
    with pytest.raises(ConfigError):
        build_config(p.parse_args(base + ["--tabletop", "--randomised"]))


def test_yaml_reaches_the_layout(tmp_path):
    y = tmp_path / "s.yaml"
    y.write_text("layout: upright\nupright: {gap_m: 0.01, area_m: [0.3, 0.2]}\ncamera: {min_tilt_deg: 30, max_tilt_deg: 60}\n")
    cfg = SynthConfig().updated_from_yaml(y)
    assert cfg.layout == "upright" and cfg.upright.area_m == (0.3, 0.2) and cfg.upright.margin_m == 0.01
    assert cfg.camera.min_tilt_deg == 30 and cfg.camera.max_tilt_deg == 60 and cfg.camera.fx_range == (550.0, 650.0)
    y.write_text("upright: {gap: 0.01}\n")
    with pytest.raises(ConfigError, match="gap"):
        SynthConfig().updated_from_yaml(y)


@pytest.mark.parametrize("kw", [dict(layout="stacked"),
                                dict(upright=UprightConfig(min_probability=1.0)),
                                dict(upright=UprightConfig(gap_m=-0.001)),
                                dict(upright=UprightConfig(attempts=0)),
                                dict(upright=UprightConfig(area_m=(0.3, 0.0))),
                                dict(camera=CameraConfig(min_tilt_deg=30.0, max_tilt_deg=20.0))])
def test_bad_settings_raise_config_error(kw):
    with pytest.raises(ConfigError):
        SynthConfig(**kw).validate()


def test_bad_supports_raise_config_error(lib):
    cell = default_cell()
    bare = Cell(cell.intrinsics, cell.T_base_cam, bin=None, table=None)
    with pytest.raises(ConfigError, match="bin or a table"):
        SceneSampler(lib, bare, upright_cfg())
    with pytest.raises(ConfigError, match="no room"):
        SceneSampler(lib, cell, upright_cfg(upright=UprightConfig(margin_m=0.2)))


def test_ycbv_examples_upright_and_pile(lib):
    cfg = SynthConfig.randomised().updated_from_yaml(EXAMPLES / "ycbv_tabletop_synth.yaml")
    pile = SynthConfig.randomised().updated_from_yaml(EXAMPLES / "ycbv_tabletop_pile.yaml")
    assert cfg.layout == "upright" and cfg.camera.level_roll and cfg.camera.min_tilt_deg > 0
    assert pile.layout == "pile" and pile.camera.max_tilt_deg == 55.0 and pile.camera.min_tilt_deg == 0.0
    assert cfg.camera.fx_range == pile.camera.fx_range and cfg.look == pile.look and cfg.sensor == pile.sensor
    cell = Cell.from_yaml(EXAMPLES / "ycbv_tabletop_cell.yaml")
    cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, width=160, height=120))
    s = next(iter(iter_synth_frames(lib, 1, seed=3, config=cfg, cell=cell)))
    assert len(s.gt) >= cfg.min_parts
    for g in s.gt:
        T = s.frame.T_base_cam @ g.T_cam_obj
        v = np.asarray(lib[g.obj_id].mesh.vertices) @ T[:3, :3].T + T[:3, 3]
        assert abs(v[:, 2].min() - cell.bin.floor_height_base) < 1e-3  # standing on the tray's floor


def test_tabletop_config_survives_the_json_round_trip_of_the_render_workers():
    import json

    cfg = SynthConfig.tabletop()
    assert SynthConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert SynthConfig.from_dict(json.loads(json.dumps(SynthConfig().to_dict()))) == SynthConfig()
