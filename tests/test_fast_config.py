"""The fast configuration (``PipelineConfig.fast``): it builds, runs on a generated bin frame
with GT masks, poses close to the truth, bitwise repeatable; and the strided ray casts it
uses hold exactly the full render's pixels on their grid."""
from __future__ import annotations

import numpy as np
import pytest

import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.config import PipelineConfig
from cellpose6d.data.bop import gt_instances
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.errors import ConfigError, InputError
from cellpose6d.eval.metrics import add, adds
from cellpose6d.objects.library import load_builtin
from cellpose6d.render.model_crop import grid_slices, projected_box, render_model_crop
from cellpose6d.verify.depth import DepthVerifier

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def lib():
    return load_builtin()


@pytest.fixture(scope="module")
def setup(lib):
    s = next(iter(iter_synth_frames(lib, n_frames=1, seed=23, config=SynthConfig(min_parts=4, max_parts=4))))
    cell = default_cell().with_camera(s.frame.intrinsics, s.frame.T_base_cam)
    given, gts = gt_instances(s, lib, min_visib=0.3)
    pipe = cp.Pipeline(lib, cell, PipelineConfig.fast().replace(segmenter="gt", num_threads=1))
    return pipe, s.frame, given, gts


def test_fast_is_the_learned_path_with_its_cheaper_stages():
    cfg = PipelineConfig.named("fast")
    assert cfg.estimator.name == "pixelfusion-rgbd" and cfg.estimator.params["backend"] == "onnx"
    assert cfg.segmenter.name == "auto" and cfg.segmenter.params["backend"] == "onnx"
    assert cfg.refiner.name == "icp-p2l" and not cfg.second_opinion_fallback
    assert cfg.second_opinion_turns == 0 and cfg.second_opinion_below_score is None  # the flips only
    assert cfg.verify.params["ray_stride"] == 2 and cfg.collision.params["render_stride"] == 2
    assert PipelineConfig.named("product") == PipelineConfig.product_default()
    with pytest.raises(ConfigError, match="unknown configuration 'fastest'"):
        PipelineConfig.named("fastest")


def test_fast_poses_are_close_to_the_truth_and_bitwise_repeatable(setup, lib):
    pipe, frame, given, gts = setup
    first = pipe(frame, instances=given)
    assert len(first) == len(given) >= 3
    by_inst = {r.instance_id: r for r in first}
    errs = []
    for inst, g in zip(given, gts):
        r, m = by_inst[inst.instance_id], lib[g.obj_id]
        assert r.obj_id == m.name
        f = adds if m.adds_symmetric else add
        errs.append(f(r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3],
                      m.points) / m.diameter)
    assert max(errs) < 0.1, f"ADD(S) / diameter {np.round(errs, 3)}"
    assert any(r.grasp_ready for r in first)
    assert not any(n.startswith("fallback to") for r in first for n in r.notes)  # flips only
    again = pipe(frame, instances=given)
    for a, b in zip(first, again):
        assert (a.instance_id, a.obj_id, a.grasp_ready) == (b.instance_id, b.obj_id, b.grasp_ready)
        assert a.T_cam_obj.tobytes() == b.T_cam_obj.tobytes() and a.score == b.score
        assert [g.T_cam_tcp.tobytes() for g in a.grasps] == [g.T_cam_tcp.tobytes() for g in b.grasps]
        assert [g.clearance for g in a.grasps] == [g.clearance for g in b.grasps]


def test_a_strided_render_is_the_full_render_on_its_grid(setup, lib):
    _, frame, given, gts = setup
    K = frame.intrinsics
    for g in gts:
        mesh = lib[g.obj_id].mesh
        full, box = render_model_crop(mesh, g.T_cam_obj, K)
        assert (full > 0).sum() > 100
        # an odd box, so the grid starts inside it rather than at its corner
        u0, v0, u1, v1 = box
        odd = (max(u0 - 3, 0), v0 + 1, min(u1 + 5, K.width), v1 - 1)
        for s in (2, 3):
            R, got_box = render_model_crop(mesh, g.T_cam_obj, K, odd, stride=s)
            ref, _ = render_model_crop(mesh, g.T_cam_obj, K, odd)
            assert got_box == odd and np.array_equal(R, ref[tuple(
                slice(sl.start - o, sl.stop - o, s) for sl, o in zip(grid_slices(odd, s), (odd[1], odd[0])))])
        assert projected_box(mesh, g.T_cam_obj, K) == box


def test_strided_verification_scores_as_the_full_one(setup, lib):
    _, frame, given, gts = setup
    full, half = DepthVerifier(), DepthVerifier(ray_stride=2)
    for inst, g in zip(given, gts):
        m = lib[g.obj_id]
        a = full.score_pose(frame.depth, frame.intrinsics, m, g.T_cam_obj, inst.mask)
        b = half.score_pose(frame.depth, frame.intrinsics, m, g.T_cam_obj, inst.mask)
        # the true pose passes min_score on a quarter of the rays too (small parts: few samples)
        assert a.score > 0.75 and b.score > 0.75 and abs(a.score - b.score) < 0.1
        T = g.T_cam_obj.copy()
        T[2, 3] -= 0.5 * m.diameter  # lifted towards the camera: the camera sees behind it
        assert half.score_pose(frame.depth, frame.intrinsics, m, T, inst.mask).free_space_violation > 0.3
    with pytest.raises(InputError, match="ray_stride"):
        DepthVerifier(ray_stride=0)


def test_a_strided_silhouette_stamp_is_the_full_silhouette_within_a_pixel(setup, lib):
    import cv2

    from cellpose6d.collide.scene import _stamp_silhouette

    _, frame, _, gts = setup
    K = frame.intrinsics
    grow = lambda m: cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # noqa: E731
    for g in gts:
        full = np.zeros(frame.shape, bool)
        _stamp_silhouette(full, *render_model_crop(lib[g.obj_id].mesh, g.T_cam_obj, K), 1)
        half = np.zeros(frame.shape, bool)
        _stamp_silhouette(half, *render_model_crop(lib[g.obj_id].mesh, g.T_cam_obj, K, stride=2), 2)
        assert full.sum() > 100 and abs(int(half.sum()) - int(full.sum())) < 0.2 * full.sum()
        assert not (full & ~grow(half)).any() and not (half & ~grow(full)).any()


def test_parts_that_cannot_be_grasp_ready_are_not_grasp_checked(setup, lib):
    """``grasps.skip_unready``: a part whose verification score rules out grasp-ready gets no
    grasps (a note says why); every other part's grasps and every grasp-ready flag are as
    with all parts checked."""
    pipe, frame, given, _ = setup
    base = PipelineConfig.fast().replace(segmenter="gt", num_threads=1)
    # a threshold between the parts' scores, so that some are ready and some not
    scores = sorted(r.score for r in cp.Pipeline(lib, pipe.cell, base)(frame, instances=given))
    cut = (scores[0] + scores[-1]) / 2
    assert scores[0] < cut < scores[-1]
    runs = {}
    for skip in (False, True):
        cfg = base.replace(verify={**base.verify.model_dump(), "min_score": cut, "min_score_averaged": cut},
                           grasps={**base.grasps.model_dump(), "skip_unready": skip})
        runs[skip] = {r.instance_id: r for r in cp.Pipeline(lib, pipe.cell, cfg)(frame, instances=given)}
    for i, full in runs[False].items():
        lean = runs[True][i]
        assert lean.grasp_ready == full.grasp_ready and lean.collision_free == full.collision_free
        if full.score >= cut:
            assert [g.T_cam_tcp.tobytes() for g in lean.grasps] == [g.T_cam_tcp.tobytes() for g in full.grasps]
        else:
            assert lean.grasps == [] and any("grasps not checked" in n for n in lean.notes)
    assert PipelineConfig.fast().grasps.skip_unready and not PipelineConfig().grasps.skip_unready
