"""The generic crop estimator (pixelfusion-rgbd / -depth): crops, batching, typed errors and
checkpoint checks. Untrained tiny networks: these tests are about behaviour, not accuracy
(learning is in test_train_learning.py)."""
from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
import torch
import trimesh

from cellpose6d import registry
from cellpose6d.errors import CheckpointError, ConfigError, StageError, UnknownObjectError
from cellpose6d.estimate.crops import (CropConfig, CropPoseEstimator, box_affine, build_crop, mask_box,
                                       region_normals, sample_indices)
from cellpose6d.estimate.pixelfusion import PixelFusionEstimator, PixelFusionNet
from cellpose6d.geometry.normals import normals_from_depth
from cellpose6d.objects.library import build_model
from cellpose6d.objects.model import ObjectLibrary
from cellpose6d.weights import FORMAT_ESTIMATOR, save_checkpoint
from cellpose6d.train.toy import TOY_K, tiny_pixelfusion_kwargs, toy_library, toy_samples
from cellpose6d.types import Frame, Instance

torch.set_num_threads(1)
CROP = CropConfig(crop_size=32, num_points=64, min_points=16)


@pytest.fixture(scope="module")
def toy():
    lib = toy_library()
    return lib, toy_samples(lib, 3, seed=7)


def _save(path, lib, modality="rgbd", arch="pixelfusion", cls_name="PixelFusionNet", names=None, diameters=None):
    kw = {"num_objects": len(lib), "num_points": CROP.num_points, "crop_size": CROP.crop_size,
          **tiny_pixelfusion_kwargs()}
    torch.manual_seed(0)
    net = PixelFusionNet(**kw)
    meta = {"format": FORMAT_ESTIMATOR, "architecture": arch, "network_class": cls_name, "modality": modality,
            "objects": names or lib.names, "diameters": diameters or [m.diameter for m in lib], "net_kwargs": kw,
            "crop": asdict(CROP)}
    save_checkpoint(path, net.state_dict(), meta)
    return path


def _instances(sample, lib):
    return [Instance(g.mask_visib, [lib[g.obj_id].name], instance_id=10 + k) for k, g in enumerate(sample.gt)]


def test_crop_geometry_maps_points_to_their_pixels(toy):
    lib, samples = toy
    f, g = samples[0].frame, samples[0].gt[0]
    K = f.intrinsics
    box = mask_box(g.mask_visib, 0.1)
    c = build_crop(f.depth, K.fx, K.fy, K.cx, K.cy, g.mask_visib, box, CROP, "rgbd", rgb=f.rgb)
    # Each point projects (with the crop's own intrinsics) onto the crop pixel it was given.
    P = c.points + c.centroid
    fx, fy, cx, cy = c.K_crop
    u = np.floor(fx * P[:, 0] / P[:, 2] + cx + 0.5).clip(0, 31)
    v = np.floor(fy * P[:, 1] / P[:, 2] + cy + 0.5).clip(0, 31)
    cu, cv = c.choose % 32, c.choose // 32
    assert np.abs(u - cu).max() <= 1 and np.abs(v - cv).max() <= 1     # float32 points: ties may round
    assert np.mean((u == cu) & (v == cv)) > 0.95
    assert np.allclose(c.points.mean(0), 0, atol=1e-6) and c.img.shape == (3, 32, 32)
    # Too few valid points: a reason, not a crop.
    tiny = np.zeros_like(g.mask_visib)
    tiny[np.nonzero(g.mask_visib)[0][:5], np.nonzero(g.mask_visib)[1][:5]] = True
    r = build_crop(f.depth, K.fx, K.fy, K.cx, K.cy, tiny, mask_box(tiny, 0.1), CROP, "rgbd", rgb=f.rgb)
    assert isinstance(r, str) and "valid depth" in r


def test_region_normals_match_full_image_normals(toy):
    """Crops use region_normals (off-image principal point); same as geometry.normals inside."""
    lib, samples = toy
    f = samples[0].frame
    K = f.intrinsics
    full = normals_from_depth(f.depth, K, step=2)
    u0, v0 = 100, 60
    reg = region_normals(f.depth[v0:v0 + 80, u0:u0 + 90], K.fx, K.fy, K.cx - u0, K.cy - v0, step=2)
    a, b = full[v0 + 3:v0 + 77, u0 + 3:u0 + 87], reg[3:77, 3:87]
    both = (np.abs(a).sum(-1) > 0) & (np.abs(b).sum(-1) > 0)
    assert both.mean() > 0.5
    assert np.median(np.sum(a[both] * b[both], -1)) > 0.999


def _region_normals_stacked(z, fx, fy, cx, cy, r, max_jump_rel=0.02):
    """The plain form: stacked camera points, np.cross, boolean-mask updates."""
    z = z.astype(np.float64)
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    P = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1)
    n = np.zeros_like(P)
    if h <= 2 * r or w <= 2 * r:
        return n.astype(np.float32)
    c = (slice(r, h - r), slice(r, w - r))
    zc = z[c]
    nb = [z[r:h - r, :w - 2 * r], z[r:h - r, 2 * r:], z[:h - 2 * r, r:w - r], z[2 * r:, r:w - r]]
    ok = (zc > 0) & np.all([(x > 0) & (np.abs(x - zc) <= max_jump_rel * zc) for x in nb], axis=0)
    nc = np.cross(P[r:h - r, 2 * r:] - P[r:h - r, :w - 2 * r], P[2 * r:, r:w - r] - P[:h - 2 * r, r:w - r])
    norm = np.linalg.norm(nc, axis=-1)
    ok &= norm > 1e-15
    nc = np.where(ok[..., None], nc / np.maximum(norm, 1e-15)[..., None], 0.0)
    nc[np.sum(nc * P[c], axis=-1) > 0] *= -1.0
    n[c] = nc
    return n.astype(np.float32)


def test_region_normals_bitwise_equal_to_the_stacked_form():
    rng = np.random.default_rng(3)
    for trial in range(40):
        h, w = (int(x) for x in rng.integers(1, 120, 2))
        z = (0.3 + rng.random((h, w)) * (0.005 if trial % 3 == 0 else 0.6)).astype(np.float32)
        z[rng.random((h, w)) < 0.05] = 0
        args = (z, rng.uniform(300, 1200), rng.uniform(300, 1200), rng.uniform(-300, 400), rng.uniform(-300, 400),
                int(rng.integers(1, 5)))
        a, b = region_normals(*args), _region_normals_stacked(*args)
        assert a.dtype == np.float32 and a.shape == (h, w, 3)
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), trial


def test_sample_indices_deterministic_and_padded():
    assert np.array_equal(sample_indices(10, 5, None), [0, 2, 4, 6, 8])
    assert len(sample_indices(3, 8, None)) == 8 and set(sample_indices(3, 8, None)) == {0, 1, 2}
    r = sample_indices(100, 10, np.random.default_rng(0))
    assert len(set(r.tolist())) == 10


def test_estimate_batches_all_instances(toy, tmp_path):
    lib, samples = toy
    est = PixelFusionEstimator.rgbd(weights=_save(tmp_path / "w.pt", lib), num_threads=None)
    assert est.name == "pixelfusion-rgbd" and est.needs_rgb
    s = samples[1]
    insts = _instances(s, lib)
    hyps = est.estimate(s.frame, insts, lib)
    assert [h.instance_id for h in hyps] == [i.instance_id for i in insts]
    for h, g in zip(hyps, s.gt):
        assert h.obj_id == lib[g.obj_id].name and 0 < h.score < 1
        R = h.T_cam_obj[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0
        # untrained, but the translation is anchored at the observed points (crop centroid + offset)
        assert abs(h.T_cam_obj[2, 3] - g.T_cam_obj[2, 3]) < 0.3
        assert h.crop.key == est.key
    # Unknown class: one hypothesis per object the network knows.
    anyobj = [Instance(insts[0].mask, [], instance_id=3)]
    assert sorted(h.obj_id for h in est.estimate(s.frame, anyobj, lib)) == sorted(lib.names)
    # Same input, same output (deterministic crops and inference).
    again = est.estimate(s.frame, insts, lib)
    assert all(np.array_equal(a.T_cam_obj, b.T_cam_obj) for a, b in zip(hyps, again))


def test_depth_variant_needs_no_rgb(toy, tmp_path):
    lib, samples = toy
    est = registry.create("estimator", "pixelfusion-depth", weights=_save(tmp_path / "d.pt", lib, "depth"),
                          num_threads=None)
    s = samples[0]
    frame = Frame(depth=s.frame.depth, intrinsics=s.frame.intrinsics)
    hyps = est.estimate(frame, _instances(s, lib), lib)
    assert len(hyps) == len(s.gt) and all(h.score > 0 for h in hyps)
    rgbd = PixelFusionEstimator.rgbd(weights=_save(tmp_path / "r.pt", lib), num_threads=None)
    with pytest.raises(StageError, match="RGB"):
        rgbd.estimate(frame, _instances(s, lib), lib)


def test_too_few_points_and_unknown_objects_get_score_zero_with_reason(toy, tmp_path):
    lib, samples = toy
    s = samples[0]
    bolt = build_model("extra_part", 99, trimesh.creation.box((0.03, 0.02, 0.01)))
    big = ObjectLibrary(list(lib) + [bolt])
    est = PixelFusionEstimator.rgbd(weights=_save(tmp_path / "w.pt", lib), num_threads=None)
    m = s.gt[0].mask_visib
    few = np.zeros_like(m)
    vs, us = np.nonzero(m)
    few[vs[:6], us[:6]] = True
    insts = [Instance(few, [lib.names[0]], instance_id=1), Instance(m, ["extra_part"], instance_id=2)]
    h_few, h_unknown = est.estimate(s.frame, insts, big)
    assert h_few.score == 0 and "valid depth" in h_few.notes[0]
    assert h_unknown.score == 0 and "not in the network's object list" in h_unknown.notes[0]
    strict = PixelFusionEstimator.rgbd(weights=tmp_path / "w.pt", num_threads=None, strict_objects=True)
    with pytest.raises(UnknownObjectError, match="extra_part"):
        strict.estimate(s.frame, insts[1:], big)
    with pytest.raises(UnknownObjectError):       # not even in the library
        est.estimate(s.frame, [Instance(m, ["nope"], instance_id=4)], lib)


def test_checkpoint_errors(toy, tmp_path):
    lib, _ = toy
    with pytest.raises(CheckpointError, match="does not exist"):
        PixelFusionEstimator.rgbd(weights=tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="readable"):
        PixelFusionEstimator.rgbd(weights=tmp_path / "junk.pt")
    w = _save(tmp_path / "w.pt", lib)
    with pytest.raises(CheckpointError, match="modality"):
        PixelFusionEstimator.depth(weights=w)
    with pytest.raises(CheckpointError, match="architecture"):
        PixelFusionEstimator.rgbd(weights=_save(tmp_path / "c.pt", lib, arch="cgaf", cls_name="CGAFNet"))
    with pytest.raises(CheckpointError, match="not for"):
        PixelFusionEstimator.rgbd(weights=w, objects=["hex_nut"])
    # A checkpoint for other objects: no library object known ...
    other = ObjectLibrary([build_model("other", 5, trimesh.creation.box((0.05, 0.03, 0.02)))])
    est = PixelFusionEstimator.rgbd(weights=w, num_threads=None)
    f = Frame(depth=np.full((TOY_K.height, TOY_K.width), 0.6, np.float32), intrinsics=TOY_K,
              rgb=np.zeros((TOY_K.height, TOY_K.width, 3), np.uint8))
    with pytest.raises(CheckpointError, match="none of them"):
        est.estimate(f, [], other)
    # ... or the same names with other sizes.
    w2 = _save(tmp_path / "w2.pt", lib, diameters=[0.5, 0.5])
    with pytest.raises(CheckpointError, match="diameter"):
        PixelFusionEstimator.rgbd(weights=w2, num_threads=None).estimate(f, [], lib)
    # Weights that do not fit the declared sizes.
    blob = torch.load(w, weights_only=True)
    blob["meta"]["net_kwargs"]["img_dim"] = 8
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        PixelFusionEstimator.rgbd(weights=tmp_path / "bad.pt")


def test_factories_and_device(tmp_path, toy):
    lib, _ = toy
    f = registry.resolve("estimator", "pixelfusion-rgbd")
    assert registry.stage_class(f) is PixelFusionEstimator and PixelFusionEstimator.uses_device
    assert issubclass(PixelFusionEstimator, CropPoseEstimator)
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="cuda"):
            PixelFusionEstimator.rgbd(weights=_save(tmp_path / "w.pt", lib), device="cuda")
    with pytest.raises(ConfigError, match="modality"):
        PixelFusionEstimator(weights=tmp_path / "w.pt", modality="thermal")


def test_box_affine_is_consistent():
    s, bu, bv = box_affine(np.array([50.0, 40.0, 20.0]), 32)
    # the box's left edge (u = 40 - 0.5 ... pixel edges) maps to crop x' = -0.5, right edge to 31.5
    assert np.isclose(s * 40.0 + bu, -0.5) and np.isclose(s * 60.0 + bu, 31.5)
    assert np.isclose(s * 30.0 + bv, -0.5)


def test_thread_count_is_the_estimators_own_and_restored(toy, tmp_path):
    """Building an estimator (or failing to) leaves torch's thread count alone; estimate() runs
    the network on ``num_threads`` and restores the caller's count."""
    lib, samples = toy
    before = torch.get_num_threads()
    assert before == 1
    with pytest.raises(CheckpointError):
        PixelFusionEstimator.rgbd(weights=tmp_path / "missing.pt", num_threads=3)
    est = PixelFusionEstimator(weights=_save(tmp_path / "w.pt", lib), modality="rgbd", num_threads=3)
    assert torch.get_num_threads() == 1
    seen = []
    run = est.run_network
    est.run_network = lambda batch: (seen.append(torch.get_num_threads()), run(batch))[1]
    hyps = est.estimate(samples[0].frame, _instances(samples[0], lib), lib)
    assert seen == [3] and torch.get_num_threads() == 1 and len(hyps) == len(samples[0].gt)
    est.num_threads = None   # None: the caller's count
    est.estimate(samples[0].frame, _instances(samples[0], lib), lib)
    assert seen == [3, 1]
