"""Distractors in the synthetic generator: objects outside the library that rest in the pile,
show in depth and colour and occlude the parts, but are no ground-truth instances; bitwise
repeatable, and with none the distractor settings change nothing. Small frames (160x120)."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from cellpose6d.cell import default_cell
from cellpose6d.data.bop import BopDataset
from cellpose6d.data.synth.config import CameraConfig, DistractorConfig, PhysicsConfig, SynthConfig
from cellpose6d.data.synth.distractors import DISTRACTOR_OBJ_ID, distractor_mesh, read_distractors
from cellpose6d.data.synth.generator import generate_dataset, iter_synth_frames
from cellpose6d.data.synth.physics import PhysicsDropper
from cellpose6d.data.synth.scene import static_meshes
from cellpose6d.errors import ConfigError, DatasetError
from cellpose6d.geometry.transforms import invert
from cellpose6d.objects.library import load_builtin
from cellpose6d.render.raycast import Renderer

CAM = CameraConfig(width=160, height=120)


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False)


def _cfg(**kw) -> SynthConfig:
    base = dict(camera=CAM, views_per_scene=2, min_parts=3, max_parts=5, rgb_ext=".png")
    return SynthConfig(**(base | kw)).with_distractors((2, 3))


@pytest.fixture(scope="module")
def samples(lib):
    return list(iter_synth_frames(lib, 6, seed=21, config=_cfg()))


def _digest(samples) -> str:
    h = hashlib.sha256()
    for s in samples:
        f = s.frame
        for a in (f.depth, f.rgb, f.T_base_cam, s.extras["depth_clean"]):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(repr((s.extras["px_count_all"], s.extras["bbox_obj"], s.extras["sensor"])).encode())
        for g in s.gt:
            h.update(np.ascontiguousarray(g.T_cam_obj).tobytes())
            h.update(g.mask_visib.tobytes())
            h.update(repr((g.obj_id, g.visib_fract, g.gt_index)).encode())
    return h.hexdigest()


def test_without_distractors_frames_do_not_depend_on_the_distractor_settings(lib):
    assert SynthConfig().distractors.count == (0, 0) and SynthConfig.randomised().distractors.count == (0, 0)
    default = SynthConfig(camera=CAM, views_per_scene=2, max_parts=6)
    rnd_cam = CameraConfig(width=160, height=120, fx_range=(480.0, 720.0), distance_m=(0.35, 1.3), max_tilt_deg=30.0,
                           pp_jitter_px=10.0)
    randomised = SynthConfig.randomised(camera=rnd_cam, views_per_scene=2)
    for cfg in (default, randomised):
        a = list(iter_synth_frames(lib, 4, seed=5, config=cfg))
        # no distractors drawn: the other distractor settings draw nothing from the scene's streams
        other = cfg.with_distractors((0, 0), kinds=("box",), size_m=(0.05, 0.06))
        assert _digest(iter_synth_frames(lib, 4, seed=5, config=other)) == _digest(a)
        assert all(s.extras["distractors"] == [] and (s.extras["distractor_labels"] == -1).all() for s in a)


def test_distractors_show_in_depth_and_colour_but_are_not_ground_truth(lib, samples):
    ids = set(lib.ids)
    n_px = 0
    for s in samples:
        dis, lab = s.extras["distractors"], s.extras["distractor_labels"]
        assert 2 <= len(dis) <= 3 and len(s.extras["distractor_poses"]) == len(dis)
        assert all(d.obj_id == DISTRACTOR_OBJ_ID and d.name not in lib for d in dis)
        assert s.gt and all(g.obj_id in ids for g in s.gt)
        assert len(s.gt) == len(s.extras["obj_names"]) and all(n in lib for n in s.extras["obj_names"])
        on = lab >= 0
        n_px += int(on.sum())
        assert (s.extras["depth_clean"][on] > 0).all()  # depth where no part is
        for g in s.gt:
            assert not (g.mask_visib & on).any()
        # the recorded poses place each distractor's mesh where its pixels are
        K, T_base_cam = s.frame.intrinsics, s.frame.T_base_cam
        alone = Renderer([d.mesh for d in dis]).render([T_base_cam @ T for T in s.extras["distractor_poses"]], K,
                                                       T_cam_world=invert(T_base_cam))
        np.testing.assert_allclose(alone.depth[on], s.extras["depth_clean"][on], atol=1e-5)
        np.testing.assert_array_equal(alone.ids[on], lab[on])
    assert n_px > 200


def test_distractors_occlude_parts_and_reduce_their_visibility(lib, samples):
    """Render each frame's parts without the distractors: pixels a distractor now covers are
    missing from the parts' visible masks, and visib_fract counts only what is left."""
    statics, _ = static_meshes(default_cell())
    occluded = 0
    for s in samples:
        K, T_base_cam = s.frame.intrinsics, s.frame.T_base_cam
        by_id = {m.obj_id: m for m in lib}
        parts = Renderer([by_id[g.obj_id].mesh for g in s.gt])
        ref = parts.render([T_base_cam @ g.T_cam_obj for g in s.gt], K, extra_static=statics,
                           T_cam_world=invert(T_base_cam))
        covered = s.extras["distractor_labels"] >= 0
        for k, g in enumerate(s.gt):
            was = ref.ids == k
            np.testing.assert_array_equal(g.mask_visib, was & ~covered)
            occluded += int((was & covered).sum())
            na = s.extras["px_count_all"][k]
            assert g.visib_fract == pytest.approx(g.mask_visib.sum() / na if na else 0.0)
    assert occluded > 0


def test_distractors_rest_in_the_bin_and_are_repeatable(lib, samples, tmp_path):
    cell = default_cell()
    b, by_id = cell.bin, {m.obj_id: m for m in lib}
    dropper = PhysicsDropper(cell, PhysicsConfig())
    for s in samples[::2]:  # one view per pile
        for d, T in zip(s.extras["distractors"], s.extras["distractor_poses"]):
            T_bin = invert(b.T_base_bin) @ s.frame.T_base_cam @ T
            z = (np.asarray(d.mesh.vertices) @ T_bin[:3, :3].T + T_bin[:3, 3])[:, 2]
            assert z.min() > b.floor - 0.004 and z.min() < b.floor + b.inner_size[2]
        # parts and distractors do not interpenetrate (true meshes)
        models = [by_id[g.obj_id] for g in s.gt] + s.extras["distractors"]
        poses = [s.frame.T_base_cam @ T for T in [g.T_cam_obj for g in s.gt] + s.extras["distractor_poses"]]
        assert dropper.max_penetration(models, poses) <= PhysicsConfig().max_penetration_m + 1e-6
    dropper.close()
    again = list(iter_synth_frames(lib, 6, seed=21, config=_cfg()))
    assert _digest(again) == _digest(samples)
    for a, c in zip(samples, again):
        np.testing.assert_array_equal(a.extras["distractor_labels"], c.extras["distractor_labels"])
        for Ta, Tc in zip(a.extras["distractor_poses"], c.extras["distractor_poses"]):
            assert Ta.tobytes() == Tc.tobytes()
        for da, dc in zip(a.extras["distractors"], c.extras["distractors"]):
            assert np.asarray(da.mesh.vertices).tobytes() == np.asarray(dc.mesh.vertices).tobytes()
    # the BOP writer lists library parts only; frames on disk are the frames in memory, and the
    # distractors are recorded beside them
    out = generate_dataset(lib, tmp_path / "ds", 2, seed=21, config=_cfg(), progress=False, write_models=False)
    for m, r in zip(samples[:2], BopDataset(out).samples()):
        np.testing.assert_array_equal(m.frame.depth, r.frame.depth)
        assert [g.obj_id for g in r.gt] == [g.obj_id for g in m.gt]
        for gm, gr in zip(m.gt, r.gt):
            np.testing.assert_array_equal(gm.mask_visib, gr.mask_visib)
        dis, poses, lab = read_distractors(out / "train_synth" / f"{r.scene_id:06d}", r.im_id)
        np.testing.assert_array_equal(lab, m.extras["distractor_labels"])
        assert [d.name for d in dis] == [d.name for d in m.extras["distractors"]]
        for d, dm, T, Tm in zip(dis, m.extras["distractors"], poses, m.extras["distractor_poses"]):
            np.testing.assert_allclose(T, Tm, atol=1e-9)
            assert d.mesh.volume == pytest.approx(dm.mesh.volume, rel=1e-9)
    with pytest.raises(DatasetError):
        read_distractors(generate_dataset(lib, tmp_path / "plain", 1, seed=21, config=SynthConfig(camera=CAM),
                                          progress=False, write_models=False) / "train_synth" / "000000", 0)


def test_shapes_and_config_validation():
    rng = np.random.default_rng(0)
    for kind in DistractorConfig().kinds:
        m = distractor_mesh(kind, 0.1, rng)
        assert m.is_watertight and m.is_convex and 0.05 <= m.extents.max() <= 0.1 + 1e-9, kind
    assert SynthConfig.distractor_look().distractors.count == (1, 4)
    d = SynthConfig.from_dict({"distractors": {"count": [1, 2], "kinds": ["box", "hull"]}}).distractors
    assert d.count == (1, 2) and d.kinds == ("box", "hull")
    for bad in ({"count": (3, 1)}, {"count": (-1, 2)}, {"size_m": (0.0, 0.1)}, {"kinds": ("torus",)}, {"kinds": ()}):
        with pytest.raises(ConfigError):
            SynthConfig(distractors=DistractorConfig(**bad)).validate()


def test_cli_flag_switches_distractors_on():
    import argparse

    from cellpose6d.data.synth.cli import add_arguments, build_config

    p = argparse.ArgumentParser()
    add_arguments(p)
    base = ["--frames", "1", "--out", "x"]
    assert build_config(p.parse_args(base)).distractors.count == (0, 0)
    cfg = build_config(p.parse_args(base + ["--randomised", "--distractors", "1", "4"]))
    assert cfg.distractors.count == (1, 4) and cfg.look.enabled
    with pytest.raises(ConfigError):
        build_config(p.parse_args(base + ["--distractors", "4", "1"]))
