"""Centre-voting scene segmenter: clustering on planted votes, the class list, a tiny training run
that learns to separate two touching parts of one class, resizing, bad input, metrics."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cellpose6d.data.bop import BopSample, GTInstance
from cellpose6d.errors import CheckpointError, ConfigError, InputError
from cellpose6d.eval.segmentation import GTMask, match_frame
from cellpose6d.objects.library import load_builtin
from cellpose6d.segment.centervote import CenterVoteSegmenter, cluster_votes, network_input, rank_classes
from cellpose6d.train.segmenter import SegTrainConfig, sample_targets, train_segmenter
from cellpose6d.train.toy import toy_library
from cellpose6d.types import CameraIntrinsics, Frame, Instance

REPO = Path(__file__).resolve().parents[1]
W, H = 128, 96
K = CameraIntrinsics(120.0, 120.0, 64.0, 48.0, W, H)
BG_Z, TOP_Z = 0.80, 0.76
SQ = 18  # side of a toy part, px


def _toy_sample(rng: np.random.Generator, touching_pair: bool = True, n_wedges: int = 2) -> BopSample:
    """A flat table at 0.8 m with square blocks 4 cm high: a touching pair of 'toy_bracket'
    squares (side by side, one pixel-thin seam line in colour) and 'toy_wedge' discs."""
    depth = np.full((H, W), BG_Z, np.float32)
    rgb = np.full((H, W, 3), 90, np.uint8)
    gt, placed = [], []

    def free(u0, v0, u1, v1):
        return all(u1 + 3 <= a or a1 + 3 <= u0 or v1 + 3 <= b or b1 + 3 <= v0 for a, b, a1, b1 in placed)

    tries = 0
    if touching_pair:
        while True:
            u0, v0 = int(rng.integers(4, W - 2 * SQ - 4)), int(rng.integers(4, H - SQ - 4))
            if free(u0, v0, u0 + 2 * SQ, v0 + SQ):
                break
        placed.append((u0, v0, u0 + 2 * SQ, v0 + SQ))
        for k in range(2):
            m = np.zeros((H, W), bool)
            m[v0:v0 + SQ, u0 + k * SQ:u0 + (k + 1) * SQ] = True
            depth[m] = TOP_Z + 0.004 * k
            rgb[m] = (200, 80, 60)
            gt.append(GTInstance(1, np.eye(4), m, 1.0, len(gt)))
        rgb[v0:v0 + SQ, u0 + SQ] = (120, 50, 40)  # the seam
    for _ in range(n_wedges):
        while tries < 200:
            tries += 1
            r = 9
            cu, cv = int(rng.integers(r + 3, W - r - 3)), int(rng.integers(r + 3, H - r - 3))
            if free(cu - r, cv - r, cu + r, cv + r):
                break
        else:
            break
        placed.append((cu - r, cv - r, cu + r, cv + r))
        yy, xx = np.mgrid[0:H, 0:W]
        m = (xx - cu) ** 2 + (yy - cv) ** 2 <= r * r
        depth[m] = TOP_Z
        rgb[m] = (60, 120, 200)
        gt.append(GTInstance(2, np.eye(4), m, 1.0, len(gt)))
    depth = depth + rng.normal(0, 0.0005, depth.shape).astype(np.float32)
    return BopSample(0, 0, Frame(depth=depth, intrinsics=K, rgb=rgb), gt)


@pytest.fixture(scope="module")
def toy_weights(tmp_path_factory) -> Path:
    lib = toy_library()
    names = [m.name for m in lib]
    idn = {int(m.obj_id): m.name for m in lib}
    rng = np.random.default_rng(0)
    items = [sample_targets(_toy_sample(rng), names, idn, (W, H)) for _ in range(40)]
    data = {k: np.stack([it[k] for it in items]) for k in items[0]}
    out = tmp_path_factory.mktemp("cv")
    # no photometric jitter: the touching pair is told apart by the colour of its seam
    cfg = SegTrainConfig(epochs=20, batch_size=8, lr=1e-2, seed=0, threads=1, input_size=(W, H), progress=False,
                         augment=False)
    return train_segmenter("centervote-rgbd", lib, data, out, cfg,
                           net_kwargs={"widths": [8, 16, 16, 16], "dec_widths": [16, 16, 16, 16], "ppm_bins": [1]})


def test_cluster_votes_separates_planted_centres_and_rejects_a_stray_vote():
    # two centres 6 cm apart, 9 votes each on a +-3 mm grid around them (mean = the centre), one stray vote
    grid = np.array([(dx, dy, 0.0) for dx in (-0.003, 0, 0.003) for dy in (-0.003, 0, 0.003)])
    a, b = np.array([0.0, 0.0, 1.0]), np.array([0.06, 0.0, 1.0])
    pts = np.concatenate([a + grid, b + grid, [[0.30, 0.0, 1.0]]])
    modes, lab = cluster_votes(pts, bandwidth=0.02, min_votes=5)
    assert modes.shape == (2, 3)
    got = sorted(map(tuple, np.round(modes, 9)))
    assert np.allclose(got, [tuple(a), tuple(b)], atol=1e-9)
    ia = int(np.argmin(np.linalg.norm(modes - a, axis=1)))
    assert (lab[:9] == ia).all() and (lab[9:18] == 1 - ia).all() and lab[18] == -1
    # deterministic: the same votes in another order give the same modes
    perm = np.random.default_rng(1).permutation(len(pts))
    m2, l2 = cluster_votes(pts[perm], bandwidth=0.02, min_votes=5)
    assert np.allclose(sorted(map(tuple, m2)), got)
    assert cluster_votes(np.zeros((0, 3)), 0.02)[0].shape == (0, 3)
    with pytest.raises(InputError):
        cluster_votes(pts, bandwidth=0.0)


def test_rank_classes_keeps_the_probable_alternatives_only():
    names = ["a", "b", "c"]
    assert rank_classes(np.array([0.1, 0.7, 0.2]), names, 3, 0.05, 0.95) == (["b", "c", "a"], [0.7, 0.2, 0.1])
    assert rank_classes(np.array([0.01, 0.97, 0.02]), names, 3, 0.05, 0.95) == (["b"], [0.97])
    assert rank_classes(np.array([0.5, 0.46, 0.04]), names, 3, 0.05, 0.95) == (["a", "b"], [0.5, 0.46])
    with pytest.raises(InputError):
        Instance(mask=np.zeros((4, 4), bool), obj_ids=["a", "b"], obj_probs=[1.0])


def test_network_input_channels_follow_the_modality():
    rng = np.random.default_rng(0)
    s = _toy_sample(rng)
    x, zf = network_input(s.frame.rgb, s.frame.depth, K, "rgbd")
    assert x.shape == (9, H, W) and zf.shape == (H, W)
    assert np.allclose(x[:3], s.frame.rgb.transpose(2, 0, 1) / 255.0)
    # near the principal point the table's normal points back at the camera: angle pi to z (channel 5 ~ 1),
    # pi/2 to x (channel 3 ~ 0.5)
    c = (slice(H // 2 - 2, H // 2 + 2), slice(W // 2 - 2, W // 2 + 2))
    assert x[5][c].mean() > 0.95 and abs(x[3][c].mean() - 0.5) < 0.05
    xd, _ = network_input(None, s.frame.depth, K, "depth")
    assert xd.shape == (6, H, W) and np.allclose(xd, x[3:])
    with pytest.raises(InputError):
        network_input(None, s.frame.depth, K, "rgbd")


def test_tiny_training_separates_two_touching_parts_of_one_class(toy_weights):
    lib = toy_library()
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights)
    rng = np.random.default_rng(123)  # frames never trained on
    hits, recall = 0, []
    for _ in range(3):
        s = _toy_sample(rng)
        pred = seg.segment(s.frame, lib)
        c = match_frame(pred, [GTMask(g.mask_visib, "toy_bracket" if g.obj_id == 1 else "toy_wedge") for g in s.gt])
        pair = [g for g in s.gt if g.obj_id == 1]
        cp = match_frame(pred, [GTMask(g.mask_visib, "toy_bracket") for g in pair])
        # both touching parts found as separate instances of their class (no merged blob)
        hits += cp.n_matched_required == 2 and cp.n_class_correct == 2
        recall.append(c.n_matched_required / c.n_required)
        for p in pred:
            assert p.mask.shape == (H, W) and len(p.obj_probs) == len(p.obj_ids) >= 1
            assert p.obj_probs == sorted(p.obj_probs, reverse=True) and sum(p.obj_probs) <= 1 + 1e-6
    assert hits >= 2 and np.mean(recall) >= 0.6


def test_confidence_gated_passes_give_the_results_of_the_mode_they_choose(toy_weights):
    """tta_below 0: one pass (as without mirroring); 1: always both; between: the first pass's
    mean foreground class probability decides, and the instances are those of the mode chosen."""
    lib = toy_library()

    def run(**kw):
        seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, **kw)
        out = seg.segment(s.frame, lib)
        return seg.last_passes, [(np.flatnonzero(i.mask).tolist(), i.obj_ids, i.obj_probs, i.score) for i in out]

    s = _toy_sample(np.random.default_rng(7))
    one, two = run(mirror=False), run()
    assert one[0] == 1 and two[0] == 2 and one[1] != two[1]  # the mirrored pass changes the result here
    assert run(tta_below=0.0) == one and run(tta_below=1.0) == two
    # just above the frame's first-pass confidence: both passes; at it: the first alone
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, tta_below=0.999)
    seg.segment(s.frame, lib)
    conf = seg.last_confidence
    assert 0.0 < conf < 0.999 and seg.last_passes == 2
    assert run(tta_below=min(conf + 1e-6, 1.0)) == two and run(tta_below=conf) == one
    with pytest.raises(InputError, match="tta_below"):
        CenterVoteSegmenter(modality="rgbd", weights=toy_weights, tta_below=1.5)


def test_frame_of_another_size_is_resized_and_masks_come_back_at_its_resolution(toy_weights):
    import cv2

    lib = toy_library()
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights)
    s = _toy_sample(np.random.default_rng(7))
    W2, H2 = 2 * W, 2 * H
    depth = cv2.resize(s.frame.depth, (W2, H2), interpolation=cv2.INTER_NEAREST)
    rgb = cv2.resize(s.frame.rgb, (W2, H2), interpolation=cv2.INTER_NEAREST)
    f2 = Frame(depth=depth, rgb=rgb, intrinsics=K.scaled(2.0))
    pred = seg.segment(f2, lib)
    assert pred and all(p.mask.shape == (H2, W2) for p in pred)
    gts = [GTMask(cv2.resize(g.mask_visib.astype(np.uint8), (W2, H2), interpolation=cv2.INTER_NEAREST) > 0,
                  "toy_bracket" if g.obj_id == 1 else "toy_wedge") for g in s.gt]
    assert match_frame(pred, gts).n_matched_required >= 2


def test_segment_runs_the_network_on_its_threads_and_restores_the_callers(toy_weights):
    import torch

    lib = toy_library()
    s = _toy_sample(np.random.default_rng(7))
    before = torch.get_num_threads()
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, threads=before + 1)
    seen = []
    net = seg.net
    seg.net = lambda x: (seen.append(torch.get_num_threads()), net(x))[1]
    assert seg.segment(s.frame, lib) and torch.get_num_threads() == before
    assert seen and set(seen) == {before + 1}


def test_empty_bin_gives_no_instances_and_other_library_raises(toy_weights):
    lib = toy_library()
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights)
    empty = _toy_sample(np.random.default_rng(3), touching_pair=False, n_wedges=0)
    assert seg.segment(empty.frame, lib) == []
    with pytest.raises(CheckpointError, match=r"toy_bracket.*cellpose6d train --segmenter centervote-rgbd"):
        seg.segment(empty.frame, load_builtin(with_grasps=False))
    with pytest.raises(CheckpointError):
        CenterVoteSegmenter(modality="depth", weights=toy_weights)  # an RGB-D checkpoint


def test_match_frame_counts_hand_worked():
    a = np.zeros((10, 10), bool); a[:, :5] = True   # 50 px
    b = np.zeros((10, 10), bool); b[:, 5:] = True   # 50 px
    c = np.zeros((10, 10), bool); c[:2, :2] = True  # a barely visible part
    p1 = np.zeros((10, 10), bool); p1[:, :4] = True  # IoU with a = 40/50
    p2 = np.zeros((10, 10), bool); p2[:, 7:] = True  # IoU with b = 30/50
    p3 = c.copy()                                    # matches the unrequired part
    preds = [Instance(p1, ["x"]), Instance(p2, ["z"]), Instance(p3, ["x"])]
    gts = [GTMask(a, "x", 1.0), GTMask(b, "y", 0.9), GTMask(c, "x", 0.1)]
    r = match_frame(preds, gts, ms=12.0).summary()
    assert r["recall"] == 1.0 and r["precision"] == 1.0 and r["class_accuracy"] == 0.5
    assert r["mean_iou"] == pytest.approx((0.8 + 0.6) / 2) and r["ms_median"] == 12.0
    r = match_frame(preds[:1], gts[:2]).summary()
    assert r["recall"] == 0.5 and r["mean_iou"] == pytest.approx(0.4)


def test_train_cli_rejects_an_unknown_segmenter(tmp_path, capsys):
    from cellpose6d.cli import main as cli_main
    from cellpose6d.train.segmenter import run_cli

    rc = cli_main(["train", "--segmenter", "nope", "--objects", "toy", "--synth", "2", "--out", str(tmp_path)])
    assert rc != 0 and "trainable segmenters are centervote-rgbd, centervote-depth" in capsys.readouterr().err
    with pytest.raises(ConfigError):
        run_cli(type("A", (), {"segmenter": "nope"})(), toy_library(), "")
    missing = tmp_path / "cache-none.npz"
    rc = cli_main(["train", "--segmenter", "centervote-rgbd", "--objects", "toy", "--synth", "2", "--cache", str(missing),
                   "--out", str(tmp_path / "run")])
    assert rc != 0 and "no such file" in capsys.readouterr().err and not (tmp_path / "run").exists()  # refused before rendering


@pytest.mark.skipif(not (REPO / "objects/weights/centervote-rgbd.pt").is_file(), reason="no shipped segmenter weights")
def test_shipped_weights_find_the_parts_of_unseen_generated_frames():
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.train.segmenter import gt_masks

    lib = load_builtin(with_grasps=False)
    seg = CenterVoteSegmenter(modality="rgbd")
    idn = {int(m.obj_id): m.name for m in lib}
    tot = None
    for s in iter_synth_frames(lib, 4, seed=9901, config=SynthConfig(views_per_scene=1, max_parts=6)):
        c = match_frame(seg.segment(s.frame, lib), gt_masks(s, idn))
        tot = c if tot is None else (tot.add(c) or tot)
    r = tot.summary()
    # floors well under the shipped weights' benchmark figures (docs/segmentation.md)
    assert r["n_required"] >= 8 and r["recall"] >= 0.6 and r["precision"] >= 0.5 and r["class_accuracy"] >= 0.5


def test_weights_fit_library_tells_which_library_the_weights_serve(toy_weights, tmp_path):
    from cellpose6d.segment.centervote import weights_fit_library

    assert weights_fit_library(toy_library(), "rgbd", toy_weights)
    assert not weights_fit_library(load_builtin(with_grasps=False), "rgbd", toy_weights)
    assert not weights_fit_library(toy_library(), "depth", toy_weights)
    assert not weights_fit_library(toy_library(), "rgbd", tmp_path / "missing.pt")


def test_class_geometry_is_the_diameter_and_cauchy_mean_silhouette():
    import trimesh
    from types import SimpleNamespace

    from cellpose6d.segment.centervote import class_geometry

    # a 10 cm cube: hull area 6 a^2, mean projected area a quarter of it (1.5 a^2)
    lib = {"cube": SimpleNamespace(diameter=0.1 * 3 ** 0.5, mesh=trimesh.creation.box((0.1, 0.1, 0.1)))}
    diam, area = class_geometry(lib, ["cube"])
    assert diam[0] == pytest.approx(0.1732, abs=1e-4) and area[0] == pytest.approx(0.015)


def _planted_maps(discs, shape=(60, 80), z=0.5, fx=150.0):
    """Network outputs by hand: on a plane at ``z`` m, each disc (u, v, radius in output cells,
    class index) is foreground of that class and every one of its pixels votes for its centre."""
    from cellpose6d.types import CameraIntrinsics

    h, w = shape
    Kin = CameraIntrinsics(fx, fx, w, h, 2 * w, 2 * h)  # the input grid is twice the output grid
    n_cls = 1 + max(d[3] for d in discs) + 1
    probs = np.zeros((n_cls, h, w), np.float32)
    probs[0] = 1.0
    off = np.zeros((3, h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    for cu, cv, r, c in discs:
        m = (xx - cu) ** 2 + (yy - cv) ** 2 <= r * r
        probs[:, m] = 0.0
        probs[1 + c, m] = 1.0
        off[0][m] = (cu - xx[m]) * 2.0  # input pixels
        off[1][m] = (cv - yy[m]) * 2.0
    return {"probs": probs, "offsets": off, "depth_filled": np.full((2 * h, 2 * w), z, np.float32), "K": Kin}


def test_masks_are_cut_to_the_reach_of_their_class_and_fragments_are_dropped(toy_weights):
    from cellpose6d.segment.centervote import class_geometry

    lib = toy_library()
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, min_pixels=10)
    seg.check_library(lib)
    diam, area = class_geometry(lib, seg.obj_names)
    fx_full, z = 300.0, 0.3  # the frame is twice the input grid
    reach_px = fx_full * (seg.sphere_factor * diam[0] + 0.003) / z
    # class 0 bleeds over a disc of twice its reach; class 1 shows a fragment of ~1/10 of its silhouette
    frag_limit_px = seg.min_area_frac * fx_full ** 2 * area[1] / z ** 2
    r_frag = 1.0  # 5 output cells of 4 x 4 px
    assert 5 * 16 < 0.8 * frag_limit_px
    maps = _planted_maps([(25, 30, 2 * reach_px / 4.0, 0), (68, 30, r_frag, 1)], z=z)
    seg.last_notes = []
    out = seg.instances_from_maps(maps, (240, 320))
    assert [p.obj_ids[0] for p in out] == [seg.obj_names[0]]
    vs, us = np.nonzero(out[0].mask)
    cu, cv = (25 + 0.5) * 4 - 0.5, (30 + 0.5) * 4 - 0.5
    assert np.sqrt((us - cu) ** 2 + (vs - cv) ** 2).max() <= reach_px + 2
    assert out[0].mask.sum() > 0.8 * np.pi * reach_px ** 2  # cut to the reach, not below it
    assert any("fragment" in n and seg.obj_names[1] in n for n in seg.last_notes)
    # both checks off: the whole bleeding disc and the fragment come back
    seg_off = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, min_pixels=10, sphere_factor=0, min_area_frac=0)
    seg_off.check_library(lib)
    out = seg_off.instances_from_maps(maps, (240, 320))
    assert len(out) == 2 and out[0].mask.sum() > 3 * np.pi * reach_px ** 2
    with pytest.raises(InputError):
        CenterVoteSegmenter(modality="rgbd", weights=toy_weights, min_area_frac=1.5)


def test_augment_rgb_jitters_colours_deterministically_and_keeps_range():
    import torch

    from cellpose6d.train.segmenter import augment_rgb

    rgb = torch.rand(6, 3, 8, 10, generator=torch.Generator().manual_seed(0))
    a = augment_rgb(rgb, np.random.default_rng(3))
    b = augment_rgb(rgb, np.random.default_rng(3))
    assert a.shape == rgb.shape and torch.equal(a, b)
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    assert float((a - rgb).abs().mean()) > 0.02  # colours really change
    # a hue rotation leaves grey grey: only the per-channel gains (+-15 %) and noise separate the channels
    grey = torch.full((1, 3, 4, 4), 0.5)
    g = augment_rgb(grey, np.random.default_rng(1))
    assert float((g[0, 0] - g[0, 1]).abs().max()) < 0.35


def test_masks_grow_into_depth_continuous_free_foreground_within_reach(toy_weights):
    from cellpose6d.segment.centervote import class_geometry

    lib = toy_library()
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, grow_px=60)
    seg.check_library(lib)
    diam, _ = class_geometry(lib, seg.obj_names)
    H, W, fx, z_floor, z_a, z_b = 240, 320, 300.0, 0.30, 0.28, 0.25
    Kf = CameraIntrinsics(fx, fx, (W - 1) / 2, (H - 1) / 2, W, H)
    reach_px = fx * (seg.sphere_factor * diam[0] + 0.003) / z_a
    S = int(reach_px * 1.2)  # square part A: its corners within reach of its centre
    u0, v0 = 60, (H - S) // 2
    depth = np.full((H, W), z_floor, np.float32)
    depth[v0:v0 + S, u0:u0 + S] = z_a
    depth[v0 + S // 2 - 2:v0 + S // 2 + 2, 0:u0] = z_a  # a bar at A's height, continuous with it, out of reach
    depth[v0:v0 + S, u0 + S:u0 + 2 * S] = z_b  # part B touching A, 3 cm higher: a depth step
    core = np.zeros((H, W), bool)
    core[v0 + S // 4:v0 + 3 * S // 4, u0 + S // 4:u0 + 3 * S // 4] = True
    frame = Frame(depth=depth, intrinsics=Kf)
    out = seg._grow(frame, lambda idx: depth.reshape(-1)[idx] < z_floor - 0.002, [Instance(mask=core, obj_ids=[seg.obj_names[0]])])
    m = out[0].mask
    square = np.zeros((H, W), bool)
    square[v0:v0 + S, u0:u0 + S] = True
    assert m[square].mean() > 0.97  # A's whole face
    assert not m[:, u0 + S:].any()  # not across the depth step into B
    assert not m[depth >= z_floor - 0.002].any()  # not onto the floor
    vs, us = np.nonzero(m)
    cu, cv = u0 + S / 2 - 0.5, v0 + S / 2 - 0.5
    assert np.sqrt((us - cu) ** 2 + (vs - cv) ** 2).max() <= reach_px + 2  # the bar only up to the reach
    assert m[:, :u0].any()
    with pytest.raises(InputError):
        CenterVoteSegmenter(modality="rgbd", weights=toy_weights, grow_px=-1)


def test_growth_takes_depthless_pixels_only_where_allowed(toy_weights):
    """A part whose right half has no depth (a dark, specular face): with ``holes`` the mask
    grows over the allowed hole pixels next to it, and never into a hole it does not touch."""
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, grow_px=280)  # 70 rings at 120 rows
    seg.check_library(toy_library())
    H, W, fx = 120, 160, 200.0
    Kf = CameraIntrinsics(fx, fx, (W - 1) / 2, (H - 1) / 2, W, H)
    depth = np.full((H, W), 0.30, np.float32)
    depth[40:80, 40:70] = 0.28  # the part's face with depth
    depth[40:80, 70:100] = 0.0  # its face without depth
    depth[5:15, 5:15] = 0.0  # a hole in the floor far from it
    core = np.zeros((H, W), bool)
    core[50:70, 50:60] = True
    holes = (depth == 0).reshape(-1)
    frame = Frame(depth=depth, intrinsics=Kf)
    found = [Instance(mask=core, obj_ids=[seg.obj_names[0]])]
    on_floor = lambda idx: depth.reshape(-1)[idx] < 0.295  # noqa: E731
    plain = seg._grow(frame, on_floor, found)[0].mask
    grown = seg._grow(frame, on_floor, found, holes=holes)[0].mask
    assert plain[40:80, 40:70].mean() > 0.97 and not plain[:, 70:].any()
    assert grown[40:80, 40:100].mean() > 0.97  # both faces
    assert not grown[5:15, 5:15].any() and not grown[depth == 0.30].any()
    allowed = holes.copy()
    allowed.reshape(H, W)[:, 85:] = False  # the network calls the far half of the dark face background
    part = seg._grow(frame, on_floor, found, holes=allowed)[0].mask
    assert part[40:80, 70:85].all() and not part[:, 85:].any()
    with pytest.raises(InputError):
        CenterVoteSegmenter(modality="rgbd", weights=toy_weights, hole_bg=1.5)


def _grow_by_rings(lab, depth, free, centre, reach2, steps, K):
    """The growth rule of ``CenterVoteSegmenter._grow`` pixel by pixel: each ring, every free
    pixel takes the label of its first labelled, depth-continuous 4-neighbour (right, left,
    down, up; labels as before the ring) if it lies within that label's reach."""
    H, W = lab.shape
    lab, free = lab.copy(), free.copy()
    for _ in range(steps):
        took = {}
        for v, u in zip(*np.nonzero(free)):
            z = float(depth[v, u])
            for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                vn, un = v + dv, u + du
                if 0 <= vn < H and 0 <= un < W and lab[vn, un] >= 0 and abs(float(depth[vn, un]) - z) < 0.004 + 0.01 * z:
                    k = lab[vn, un]
                    p = np.array([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z])
                    if ((p - centre[k]) ** 2).sum() <= reach2[k]:
                        took[(v, u)] = k
                    break
        if not took:
            break
        for (v, u), k in took.items():
            lab[v, u], free[v, u] = k, False
    return lab


def test_growth_matches_the_ring_by_ring_rule_on_a_cluttered_patch(toy_weights):
    lib = toy_library()
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, grow_px=40)
    seg.check_library(lib)
    H, W, fx = 48, 64, 120.0
    Kf = CameraIntrinsics(fx, fx, (W - 1) / 2, (H - 1) / 2, W, H)
    rng = np.random.default_rng(5)
    # terraces of random height (some steps continuous, some not), holes, a forbidden strip
    depth = (0.30 + 0.004 * rng.integers(0, 3, (H // 4, W // 4))).astype(np.float32).repeat(4, 0).repeat(4, 1)
    depth[rng.random((H, W)) < 0.05] = 0.0
    on_cell = np.zeros((H, W), bool)
    on_cell[:, 30:32] = True
    masks = [np.zeros((H, W), bool) for _ in range(3)]
    masks[0][20:26, 8:14] = True
    masks[1][20:26, 40:46] = True
    masks[2][4:8, 24:28] = True
    found = [Instance(mask=m, obj_ids=[seg.obj_names[k % 2]]) for k, m in enumerate(masks)]
    out = seg._grow(Frame(depth=depth, intrinsics=Kf), lambda idx: ~on_cell.reshape(-1)[idx], found)
    # the reference, from the same centres and reaches
    diam = seg._geometry[0]
    lab = np.full((H, W), -1)
    centre, reach2 = np.zeros((3, 3)), np.zeros(3)
    v, u = np.mgrid[0:H, 0:W]
    P = np.stack([(u - Kf.cx) * depth / Kf.fx, (v - Kf.cy) * depth / Kf.fy, depth], -1).astype(np.float64)
    for k, m in enumerate(masks):
        lab[m] = k
        centre[k] = np.median(P[m & (depth > 0)], 0)
        reach2[k] = (seg.sphere_factor * diam[seg.obj_names.index(found[k].obj_ids[0])] + 0.003) ** 2
    steps = int(round(40 * H / 480.0))
    band = np.zeros((H, W), bool)
    for vv, uu in zip(*np.nonzero(lab >= 0)):
        band[max(vv - steps, 0):vv + steps + 1, max(uu - steps, 0):uu + steps + 1] = True
    ref = _grow_by_rings(lab, depth, band & (lab < 0) & (depth > 0) & ~on_cell, centre, reach2, steps, Kf)
    for k in range(3):
        assert out[k].mask.sum() > masks[k].sum()  # they grew
        np.testing.assert_array_equal(out[k].mask, ref == k)


def test_cell_roi_holds_the_bin_and_crops_keep_the_camera():
    from cellpose6d.cell import default_cell, default_T_base_cam
    from cellpose6d.segment.centervote import cell_roi, resize_frame

    cell = default_cell()
    Kf = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)
    far = default_T_base_cam(height=1.6)
    roi = cell_roi(Kf, far, cell, above_m=0.1, aspect=4 / 3, max_zoom=2.0)
    assert roi is not None
    u0, v0, u1, v1 = roi
    assert 0 <= u0 < u1 <= 640 and 0 <= v0 < v1 <= 480
    assert abs((u1 - u0) / (v1 - v0) - 4 / 3) < 0.02 and u1 - u0 >= 320  # the input's ratio, <= 2x zoom
    b = cell.bin
    L, Wb, Hb = b.inner_size
    for sx in (-1, 1):  # every corner of the bin's rim projects into the box
        for sy in (-1, 1):
            p = np.linalg.inv(far) @ b.T_base_bin @ np.array([sx * (L / 2 + b.wall), sy * (Wb / 2 + b.wall), b.floor + Hb, 1])
            u, v = Kf.fx * p[0] / p[2] + Kf.cx, Kf.fy * p[1] / p[2] + Kf.cy
            assert u0 <= u <= u1 and v0 <= v <= v1
    assert cell_roi(Kf, default_T_base_cam(height=0.5), cell, 0.1, 4 / 3, 2.0) is None  # the bin fills the frame
    assert cell_roi(Kf, far, dataclasses.replace(cell, bin=None), 0.1, 4 / 3, 2.0) is None
    # a crop resized to the input is the same camera: a point projects to the same place
    depth = np.full((480, 640), 1.5, np.float32)
    _, d, Kc = resize_frame(Frame(depth=depth, intrinsics=Kf), (320, 240), roi)
    assert d.shape == (240, 320)
    X = np.array([0.05, -0.03, 1.5])
    u_full = Kf.fx * X[0] / X[2] + Kf.cx
    assert abs((Kc.fx * X[0] / X[2] + Kc.cx) - (u_full - u0) * 320 / (u1 - u0)) < 1e-9


@pytest.mark.skipif(not (REPO / "objects/weights/centervote-rgbd.pt").is_file(), reason="no shipped segmenter weights")
def test_zoomed_segmentation_returns_frame_masks_inside_the_bin_box():
    from cellpose6d.cell import default_cell
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.segment.centervote import cell_roi
    from cellpose6d.train.segmenter import gt_masks, heldout_look_config

    lib = load_builtin(with_grasps=False)
    cell = default_cell()
    seg = CenterVoteSegmenter(modality="rgbd")
    idn = {int(m.obj_id): m.name for m in lib}
    s = next(iter(iter_synth_frames(lib, 1, seed=9911, config=heldout_look_config())))  # camera 1.3-1.5 m away
    seg.check_library(lib)
    roi = cell_roi(s.frame.intrinsics, s.frame.T_base_cam, cell, float(seg._geometry[0].max()), 4 / 3, 2.0)
    assert roi is not None
    out = seg.segment(s.frame, lib, cell)
    assert out and all(i.mask.shape == s.frame.shape for i in out)
    inside = np.zeros(s.frame.shape, bool)
    inside[roi[1]:roi[3], roi[0]:roi[2]] = True
    assert all(i.mask[inside].sum() > 0.9 * i.mask.sum() for i in out)  # growth may step a little past it
    assert match_frame(out, gt_masks(s, idn)).summary()["recall"] > 0.3


def test_mirrored_input_is_the_input_of_the_mirrored_frame():
    import torch

    from cellpose6d.segment.centervote import mirrored_input

    h, w = 60, 80
    Kp = CameraIntrinsics(70.0, 70.0, (w - 1) / 2, (h - 1) / 2, w, h)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    depth = (0.8 + 0.002 * u + 0.001 * v + 0.03 * np.sin(u / 9.0) * np.cos(v / 7.0)).astype(np.float32)  # tilted, curved
    rgb = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    x, _ = network_input(rgb, depth, Kp, "rgbd")
    xm, _ = network_input(np.ascontiguousarray(rgb[:, ::-1]), np.ascontiguousarray(depth[:, ::-1]), Kp, "rgbd")
    got = mirrored_input(torch.from_numpy(x)[None], "rgbd")[0].numpy()
    inner = (slice(None), slice(2, -2), slice(2, -2))
    assert np.abs(got[inner] - xm[inner]).max() <= 2.0 / 255 + 1e-6  # 8-bit angles: one level either way
    assert torch.allclose(mirrored_input(mirrored_input(torch.from_numpy(x)[None], "rgbd"), "rgbd")[0], torch.from_numpy(x), atol=1e-6)


def test_flipped_inputs_are_the_inputs_of_the_flipped_frames():
    """Upside down and turned half a turn: the input of the frame flipped so (the principal
    point at the centre, as a flip about the image centre needs), to 8-bit angle levels and
    the relative depth's reference."""
    import torch

    from cellpose6d.segment.centervote import flipped_input

    h, w = 60, 80
    Kp = CameraIntrinsics(70.0, 70.0, (w - 1) / 2, (h - 1) / 2, w, h)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    depth = (0.8 + 0.002 * u + 0.001 * v + 0.03 * np.sin(u / 9.0) * np.cos(v / 7.0)).astype(np.float32)
    rgb = np.random.default_rng(1).integers(0, 255, (h, w, 3), dtype=np.uint8)
    x, _ = network_input(rgb, depth, Kp, "rgbd")
    inner = (slice(None), slice(2, -2), slice(2, -2))
    for fw, fh in ((False, True), (True, True)):
        sl = (slice(None, None, -1 if fh else 1), slice(None, None, -1 if fw else 1))
        want, _ = network_input(np.ascontiguousarray(rgb[sl]), np.ascontiguousarray(depth[sl]), Kp, "rgbd")
        got = flipped_input(torch.from_numpy(x)[None], "rgbd", fw, fh)[0].numpy()
        d = got[inner] - want[inner]
        rel = 6  # depth less the median of every third pixel: other pixels once flipped, so a constant apart
        assert np.abs(np.delete(d, rel, 0)).max() <= 2.0 / 255 + 1e-6
        assert np.ptp(d[rel]) < 1e-5
        # the y-angle channel does change (a tilted surface), so the test can fail
        assert np.abs(got[4] - x[4]).max() > 0.01
        twice = flipped_input(flipped_input(torch.from_numpy(x)[None], "rgbd", fw, fh), "rgbd", fw, fh)[0]
        assert torch.allclose(twice, torch.from_numpy(x), atol=1e-6)


def test_distractor_frames_are_cached_apart_and_their_pixels_are_background(tmp_path):
    import cv2

    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.train.segmenter import build_synth_cache

    lib = toy_library()
    cfg = SynthConfig.randomised().with_distractors((2, 3))
    paths = build_synth_cache("toy", lib, 1, 5, tmp_path, (64, 48), workers=1, config=cfg)
    assert len(paths) == 1 and paths[0].name.startswith("cache-s5-n1-") and paths[0].is_file()  # named apart
    assert build_synth_cache("toy", lib, 1, 5, tmp_path, (64, 48), workers=1, config=cfg) == paths  # and reused
    s = next(iter(iter_synth_frames(lib, 1, seed=5, config=cfg)))
    names = [m.name for m in lib]
    t = sample_targets(s, names, {int(m.obj_id): m.name for m in lib}, (64, 48))
    lab = cv2.resize(s.extras["distractor_labels"].astype(np.int32), (32, 24), interpolation=cv2.INTER_NEAREST)
    parts = cv2.resize(np.any([g.mask_visib for g in s.gt], 0).astype(np.uint8), (32, 24), interpolation=cv2.INTER_NEAREST)
    assert (lab >= 0).any() and (t["cls"][(lab >= 0) & (parts == 0)] == 0).all()


def test_train_segmenter_renders_with_a_synth_config_file_and_a_cell(tmp_path):
    import dataclasses as dc

    import yaml

    from cellpose6d.cell import BinGeometry, default_cell
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.train.segmenter import build_synth_cache, load_cache

    y = tmp_path / "synth.yaml"
    y.write_text(yaml.safe_dump({"camera": {"width": 96, "height": 72}, "max_parts": 2}))
    cfg = SynthConfig.randomised().updated_from_yaml(y)
    assert (cfg.camera.width, cfg.camera.height, cfg.max_parts) == (96, 72, 2)
    assert cfg.camera.fx_range == SynthConfig.randomised().camera.fx_range  # the rest of the preset kept
    cell = dc.replace(default_cell(), bin=BinGeometry(inner_size=(0.3, 0.25, 0.05)))
    lib = toy_library()
    a = build_synth_cache("toy", lib, 1, 3, tmp_path, (64, 48), workers=1, config=cfg)
    b = build_synth_cache("toy", lib, 1, 3, tmp_path, (64, 48), workers=1, config=cfg, cell=cell)
    assert a != b and load_cache(a)["cls"].shape == (1, 24, 32)  # another cell, another cache
    with pytest.raises(ConfigError):
        SynthConfig.randomised().updated_from_yaml(tmp_path / "missing.yaml")


def test_cell_clearance_hand_worked_points():
    from cellpose6d.cell import default_cell
    from cellpose6d.segment.classical import cell_clearance

    cell = default_cell()
    b = cell.bin
    fz = b.floor_height_base
    L, Wb, Hb = b.inner_size
    x0 = b.T_base_bin[0, 3]
    pts = np.array([[x0, 0.0, fz + 0.01],                        # 1 cm above the floor's middle
                    [x0, 0.0, fz - 0.005],                       # inside the floor slab
                    [x0 + L / 2 - 0.02, 0.0, fz + 0.10],         # 2 cm in front of the +x wall
                    [x0 + L / 2 + b.wall / 2, 0.0, fz + Hb + 0.05],  # 5 cm above that wall's top
                    [x0 + 1.0, 0.0, cell.table.height - 0.01]])  # below the table top
    d = cell_clearance(pts, np.eye(4), cell)  # the points given in the base frame
    np.testing.assert_allclose(d, [0.01, 0.0, 0.02, 0.05, 0.0], atol=1e-6)


def test_clusters_on_an_offset_floor_are_not_parts(toy_weights):
    """A sensor that sees the bin floor 1 cm too near: the network's blob on the floor passes the
    cell test (its pixels lie 1 cm off the true floor) but not the clearance test, which compares
    with the measured background; a blob on something 3 cm high stays."""
    from cellpose6d.cell import default_T_base_cam, default_cell

    cell = default_cell()
    H, W, fx, h = 240, 320, 300.0, 0.8
    K = CameraIntrinsics(fx, fx, (W - 1) / 2, (H - 1) / 2, W, H)
    z_floor = h - cell.bin.floor_height_base - 0.010  # measured 1 cm too near
    depth = np.full((H, W), z_floor, np.float32)
    depth[110:130, 180:200] = z_floor - 0.03  # a part 3 cm high
    frame = Frame(depth=depth, rgb=np.full((H, W, 3), 128, np.uint8), intrinsics=K, T_base_cam=default_T_base_cam(h))
    seg = CenterVoteSegmenter(modality="rgbd", weights=toy_weights, max_zoom=1.0, grow_px=0)
    n_cls = len(seg.obj_names) + 1
    probs = np.zeros((n_cls, H // 2, W // 2), np.float32)
    probs[0] = 0.95
    probs[1] = 0.05
    off = np.zeros((3, H // 2, W // 2))
    for (u0, v0) in ((120, 110), (180, 110)):  # two 20 x 20 px blobs, votes at their centres
        rows, cols = slice(v0 // 2, v0 // 2 + 10), slice(u0 // 2, u0 // 2 + 10)
        probs[0, rows, cols], probs[1, rows, cols] = 0.05, 0.95
        gy, gx = np.mgrid[rows, cols]
        off[0, rows, cols] = (u0 + 9.5) - (2 * gx + 0.5)
        off[1, rows, cols] = (v0 + 9.5) - (2 * gy + 0.5)
    maps = {"probs": probs, "offsets": off, "depth_filled": depth.copy(), "K": K}
    seg.predict_maps = lambda frame, roi=None: maps
    lib = toy_library()
    on = seg.segment(frame, lib, cell)
    assert len(on) == 1 and on[0].mask[110:130, 180:200].mean() > 0.9
    assert any("lies on the bin or table" in n for n in seg.last_notes)
    seg.min_clearance_m = 0.0
    off_ = seg.segment(frame, lib, cell)
    assert len(off_) == 2 and any(i.mask[110:130, 120:140].mean() > 0.9 for i in off_)
    with pytest.raises(InputError):
        CenterVoteSegmenter(modality="rgbd", weights=toy_weights, min_clearance_m=-0.001)
