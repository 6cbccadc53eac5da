"""Synthetic generator: GT round trip, geometry of noise-free depth, noise model, determinism,
physics plausibility, cameras, CLI, bad input. Small frames (160x120) keep it fast."""
from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest

from cellpose6d.cell import Cell, default_cell
from cellpose6d.cli import main as cli_main
from cellpose6d.data.bop import BopDataset
from cellpose6d.data.synth.config import CameraConfig, DepthNoiseConfig, SynthConfig
from cellpose6d.data.synth.generator import generate_dataset, iter_synth_frames
from cellpose6d.data.synth.noise import apply_depth_noise, depth_edges
from cellpose6d.data.synth.physics import PhysicsDropper
from cellpose6d.errors import ConfigError, InputError, UnknownObjectError
from cellpose6d.geometry.transforms import backproject, invert, transform_points
from cellpose6d.objects.library import load_builtin
from cellpose6d.objects.model import ObjectLibrary


@pytest.fixture(scope="module")
def lib() -> ObjectLibrary:
    return load_builtin(with_grasps=False)


def small_cfg(**kw) -> SynthConfig:
    cam = CameraConfig(width=160, height=120)
    base = dict(camera=cam, views_per_scene=3, min_parts=2, max_parts=5, rgb_ext=".png")
    base.update(kw)
    return SynthConfig(**base)


def _scenes(lib: ObjectLibrary):
    out = {}
    for m in lib:
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3c.Tensor(np.asarray(m.mesh.vertices, np.float32)), o3c.Tensor(np.asarray(m.mesh.faces, np.uint32)))
        out[m.obj_id] = sc
    return out


def _md5_tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_on_disk_reproduces_in_memory_ground_truth(lib, tmp_path):
    cfg = small_cfg()
    out = generate_dataset(lib, tmp_path / "ds", 7, seed=11, config=cfg, progress=False)
    mem = list(iter_synth_frames(lib, 7, seed=11, config=cfg))
    disk = list(BopDataset(out).samples())
    assert len(disk) == len(mem) == 7 and [s.scene_id for s in disk] == [0, 0, 0, 1, 1, 1, 2]
    for a, b in zip(mem, disk):
        assert (a.scene_id, a.im_id) == (b.scene_id, b.im_id)
        assert a.frame.intrinsics == b.frame.intrinsics
        np.testing.assert_array_equal(a.frame.depth, b.frame.depth)  # storage quantisation applied in memory too
        np.testing.assert_array_equal(a.frame.rgb, b.frame.rgb)
        np.testing.assert_allclose(a.frame.T_base_cam, b.frame.T_base_cam, atol=1e-12)
        assert len(a.gt) == len(b.gt) >= 1
        for ga, gb in zip(a.gt, b.gt):
            assert ga.obj_id == gb.obj_id and ga.gt_index == gb.gt_index
            np.testing.assert_allclose(ga.T_cam_obj, gb.T_cam_obj, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(ga.mask_visib, gb.mask_visib)
            assert ga.visib_fract == gb.visib_fract
            assert gb.info["px_count_visib"] == int(ga.mask_visib.sum())
        assert [g.info["px_count_all"] for g in b.gt] == a.extras["px_count_all"]
    assert (out / "models" / "models_info.json").is_file() and (out / "synth_config.json").is_file()


def test_noise_free_depth_lies_on_posed_meshes_and_masks_are_consistent(lib):
    cfg = small_cfg(max_parts=6).noise_free()
    scenes = _scenes(lib)
    dists, n_checked = [], 0
    for s in iter_synth_frames(lib, 6, seed=5, config=cfg):
        f = s.frame
        union = np.zeros(f.shape, int)
        for g, n_all in zip(s.gt, s.extras["px_count_all"]):
            union += g.mask_visib
            assert 0.0 <= g.visib_fract <= 1.0 and g.mask_visib.sum() <= n_all
            pts = backproject(f.depth, f.intrinsics, g.mask_visib)
            if len(pts) < 10:
                continue
            p_obj = transform_points(invert(g.T_cam_obj), pts).astype(np.float32)
            dists.append(scenes[g.obj_id].compute_distance(o3c.Tensor(p_obj)).numpy())
            n_checked += 1
        assert union.max() <= 1  # visible masks are disjoint
        np.testing.assert_allclose(f.depth, s.extras["depth_clean"], atol=6e-5)  # only 0.1 mm storage steps
    d = np.concatenate(dists)
    assert n_checked >= 8
    assert np.median(d) < 0.5e-3 and np.percentile(d, 99) < 1e-3


def test_axial_noise_std_follows_sigma_of_z(lib):
    only_axial = dataclasses.replace(DepthNoiseConfig().all_off(), axial=True)
    cfg = small_cfg(noise=only_axial, rgb_enabled=False)
    res, zs = [], []
    for s in iter_synth_frames(lib, 6, seed=2, config=cfg):
        c = s.extras["depth_clean"].astype(np.float64)
        v = (c > 0) & (s.frame.depth > 0)
        res.append(s.frame.depth[v] - c[v]); zs.append(c[v])
    r, z = np.concatenate(res), np.concatenate(zs)
    zm = np.median(z)
    band = np.abs(z - zm) < 0.05
    expected = float(only_axial.sigma(zm))
    std = float(np.std(r[band]))
    assert abs(std - expected) < 0.3 * expected, (std, expected)
    assert abs(np.mean(r[band])) < 0.2 * expected  # unbiased
    # grows with distance as a + b (z - z0)^2: far pixels noisier than near ones
    near, far = z < np.percentile(z, 20), z > np.percentile(z, 80)
    ratio = np.std(r[far]) / np.std(r[near])
    exp_ratio = only_axial.sigma(np.median(z[far])) / only_axial.sigma(np.median(z[near]))
    assert abs(ratio - exp_ratio) < 0.3 * exp_ratio


def test_disparity_quantisation_lattice_and_step(lib):
    nc = dataclasses.replace(DepthNoiseConfig().all_off(), disparity_quant=True)
    s = next(iter_synth_frames(lib, 1, seed=4, config=small_cfg(noise=nc, rgb_enabled=False)))
    z = s.frame.depth[s.frame.depth > 0].astype(np.float64)
    k = 1.0 / (z * nc.disparity_step)  # inverse depth in units of the step: integers ...
    slack = 0.5e-4 / (z ** 2 * nc.disparity_step) * 1.05  # ... up to the 0.1 mm storage rounding
    assert np.median(slack) < 0.2 and np.all(np.abs(k - np.round(k)) <= slack)
    err = (s.frame.depth - s.extras["depth_clean"])[s.frame.depth > 0]
    zc = s.extras["depth_clean"][s.frame.depth > 0]
    assert np.all(np.abs(err) <= 0.5 * nc.disparity_step * zc ** 2 * 1.05 + 5e-5)


def test_each_dropout_effect_is_switchable_and_local():
    rng = np.random.default_rng(0)
    from cellpose6d.types import CameraIntrinsics
    K = CameraIntrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)
    depth = np.full((120, 160), 0.8, np.float32)
    depth[40:80, 50:110] = 0.7  # a box: depth jump 10 cm at its border
    normals = np.zeros((120, 160, 3), np.float32); normals[..., 2] = -1.0
    xu = (np.arange(10) - K.cx) / K.fx  # a strip seen at grazing incidence: normal (1, 0, -x) _|_ ray (x, y, 1)
    strip = np.stack([np.ones(10), np.zeros(10), -xu], 1) / np.sqrt(1 + xu[:, None] ** 2)
    normals[:, :10] = strip[None].astype(np.float32)
    off = DepthNoiseConfig().all_off()
    np.testing.assert_array_equal(apply_depth_noise(depth, normals, K, off, rng), depth)
    edges = depth_edges(depth, off.edge_jump_m, off.edge_width_px)
    e = apply_depth_noise(depth, normals, K, dataclasses.replace(off, edge_dropout=True, edge_p=0.5), rng)
    assert not (e[~edges] == 0).any() and 0.35 < (e[edges] == 0).mean() < 0.65
    g = apply_depth_noise(depth, normals, K, dataclasses.replace(off, grazing=True), rng)
    assert (g[:, :10] == 0).all() and (g[:, 10:] > 0).all()
    h = apply_depth_noise(depth, normals, K, dataclasses.replace(off, holes=True, holes_per_mpx=500.0), rng)
    assert 0 < (h == 0).mean() < 0.5
    r = apply_depth_noise(depth, normals, K, dataclasses.replace(off, range_limits=True, max_range_m=0.75), rng)
    assert (r[40:80, 50:110] > 0).all() and (r[:30] == 0).all()


def test_same_seed_gives_byte_identical_files(lib, tmp_path):
    cfg = small_cfg(rgb_ext=".jpg", views_per_scene=2)
    a = _md5_tree(generate_dataset(lib, tmp_path / "a", 4, seed=9, config=cfg, progress=False))
    b = _md5_tree(generate_dataset(lib, tmp_path / "b", 4, seed=9, config=cfg, progress=False))
    c = _md5_tree(generate_dataset(lib, tmp_path / "c", 4, seed=10, config=cfg, progress=False))
    assert len(a) > 10 and a == b
    assert a["train_synth/000000/depth/000000.png"] != c["train_synth/000000/depth/000000.png"]


def test_piles_rest_in_the_bin_without_interpenetration(lib):
    cell = default_cell()
    cfg = small_cfg(min_parts=8, max_parts=8, views_per_scene=1, rgb_enabled=False)
    floor = cell.bin.floor_height_base
    dropper = PhysicsDropper(cell, cfg.physics)
    L, W, _ = cell.bin.inner_size
    n_parts = 0
    for s in iter_synth_frames(lib, 3, seed=1, config=cfg):
        T_base_cam = s.frame.T_base_cam
        models = [lib[g.obj_id] for g in s.gt]
        poses = [T_base_cam @ g.T_cam_obj for g in s.gt]
        n_parts += len(models)
        for m, T in zip(models, poses):
            v = transform_points(invert(cell.bin.T_base_bin) @ T, m.mesh.vertices)
            assert v[:, 2].min() > floor - 1e-3  # nothing sinks through the floor
            assert np.abs(v[:, 0]).max() < L / 2 + 2e-3 and np.abs(v[:, 1]).max() < W / 2 + 2e-3  # inside the walls
            assert v[:, 2].min() < floor + 0.25  # fell into the bin, not floating above it
        assert dropper.max_penetration(models, poses) <= cfg.physics.max_penetration_m
    assert n_parts >= 18  # most of the 3 x 8 dropped parts stay in the bin
    # the penetration check itself detects an overlap: two copies of a part 1 cm apart
    m = lib["flange"]
    T2 = np.eye(4); T2[0, 3] = 0.01
    assert dropper.max_penetration([m, m], [np.eye(4), T2]) > 3e-3
    dropper.close()


def test_piles_of_one_part(lib):
    """same_class_p = 1: every pile holds one library object only, different piles different
    ones; the default 0 mixes them; outside 0..1 is refused."""
    cfg = small_cfg(min_parts=4, max_parts=4, views_per_scene=1, rgb_enabled=False)
    one = dataclasses.replace(cfg, same_class_p=1.0)
    kinds = []
    for s in iter_synth_frames(lib, 4, seed=3, config=one):
        names = {g.obj_id for g in s.gt}
        assert len(names) == 1 and len(s.gt) >= 2
        kinds.append(names.pop())
    assert len(set(kinds)) >= 2
    mixed = [{g.obj_id for g in s.gt} for s in iter_synth_frames(lib, 4, seed=3, config=cfg)]
    assert max(len(k) for k in mixed) >= 2
    with pytest.raises(ConfigError, match="same_class_p"):
        dataclasses.replace(cfg, same_class_p=1.5).validate()


def test_cameras_above_bin_looking_down_with_realistic_intrinsics(lib):
    cfg = small_cfg(views_per_scene=5, rgb_enabled=False)
    cell = default_cell()
    target = cell.bin.T_base_bin[:3, 3] + [0, 0, cell.bin.floor]
    for s in iter_synth_frames(lib, 10, seed=3, config=cfg):
        T = s.frame.T_base_cam
        d = np.linalg.norm(T[:3, 3] - target)
        assert 0.4 - 0.08 < d < 1.2 + 0.08
        assert T[:3, 2] @ np.array([0, 0, -1.0]) > np.cos(np.deg2rad(21))
        K = s.frame.intrinsics
        assert 550 / 4 <= K.fx <= 650 / 4 and abs(K.cx - 79.5) < 10  # 160 px wide = 640 / 4


def test_cli_synth_writes_a_readable_dataset(tmp_path):
    rc = cli_main(["synth", "--objects", "hex_nut,flange", "--frames", "2", "--seed", "1", "--out", str(tmp_path / "o"),
                   "--width", "160", "--height", "120", "--max-parts", "3", "--no-progress", "--no-noise"])
    assert rc == 0
    ds = BopDataset(tmp_path / "o")
    assert len(ds) == 2 and {g.obj_id for s in ds.samples() for g in s.gt} <= {2, 3}
    # unknown object name and an already-used output dir: typed errors -> exit code 2
    assert cli_main(["synth", "--objects", "nope", "--frames", "1", "--out", str(tmp_path / "p")]) == 2
    assert cli_main(["synth", "--objects", "hex_nut", "--frames", "1", "--out", str(tmp_path / "o"),
                     "--width", "160", "--height", "120", "--no-progress"]) == 2


def test_bad_inputs_raise_typed_errors(lib, tmp_path):
    with pytest.raises(ConfigError, match="min_parts"):
        small_cfg(min_parts=5, max_parts=2).validate()
    with pytest.raises(ConfigError, match="unknown key"):
        SynthConfig.from_dict({"noise": {"axial_sigma": 1}})
    with pytest.raises(ConfigError, match="rgb_ext"):
        small_cfg(rgb_ext=".bmp").validate()
    with pytest.raises(InputError, match="n_frames"):
        list(iter_synth_frames(lib, -1, config=small_cfg()))
    with pytest.raises(InputError, match="empty"):
        list(iter_synth_frames(ObjectLibrary([]), 1, config=small_cfg()))
    with pytest.raises(ConfigError, match="bin"):
        list(iter_synth_frames(lib, 1, config=small_cfg(), cell=Cell(default_cell().intrinsics, None, bin=None)))
    with pytest.raises(UnknownObjectError):
        lib.subset(["no_such_part"])
    (tmp_path / "x" / "train_synth").mkdir(parents=True)
    (tmp_path / "x" / "train_synth" / "junk").write_text("")
    with pytest.raises(ConfigError, match="already contains"):
        generate_dataset(lib, tmp_path / "x", 1, config=small_cfg(), progress=False)


def test_randomised_look_changes_appearance_not_geometry_and_is_deterministic(lib):
    from cellpose6d.data.synth.config import LookConfig

    cfg0 = small_cfg(views_per_scene=1, rgb_ext=".png")
    look = LookConfig(enabled=True, p_random_part_color=1.0, saturation=(0.8, 0.9), value=(200.0, 240.0))
    cfg1 = dataclasses.replace(cfg0, look=look)
    plain = list(iter_synth_frames(lib, 3, seed=4, config=cfg0))
    a = list(iter_synth_frames(lib, 3, seed=4, config=cfg1))
    b = list(iter_synth_frames(lib, 3, seed=4, config=cfg1))
    changed = total = 0
    for p, x, y in zip(plain, a, b):
        assert np.array_equal(x.frame.rgb, y.frame.rgb) and np.array_equal(x.frame.depth, y.frame.depth)
        # one view per pile: the same parts, poses and camera, so the same masks
        assert p.frame.intrinsics == x.frame.intrinsics
        for gp, gx in zip(p.gt, x.gt):
            assert np.array_equal(gp.mask_visib, gx.mask_visib) and np.allclose(gp.T_cam_obj, gx.T_cam_obj)
            if gx.mask_visib.sum() < 30:
                continue
            total += 1
            # saturated random colours (s >= 0.8) against the grey-ish model colours
            cx = np.median(x.frame.rgb[gx.mask_visib].astype(float), axis=0)
            changed += (cx.max() - cx.min()) > 60 or np.abs(cx - np.median(p.frame.rgb[gp.mask_visib], axis=0)).max() > 40
    assert total >= 4 and changed >= 0.75 * total


def test_look_scales_the_depth_noise(lib):
    from cellpose6d.data.synth.config import LookConfig

    only_axial = dataclasses.replace(DepthNoiseConfig().all_off(), axial=True)
    stds = []
    for scale in (1.0, 3.0):
        look = LookConfig(enabled=True, depth_noise_scale=(scale, scale), dropout_scale=(0.0, 0.0))
        cfg = small_cfg(noise=only_axial, look=look, rgb_enabled=False)
        r = [s.frame.depth[(s.frame.depth > 0)] - s.extras["depth_clean"][(s.frame.depth > 0)]
             for s in iter_synth_frames(lib, 3, seed=2, config=cfg)]
        stds.append(float(np.std(np.concatenate(r))))
    assert 2.5 < stds[1] / stds[0] < 3.5
    with pytest.raises(ConfigError):
        SynthConfig(look=LookConfig(ambient=(0.5, 0.1))).validate()
