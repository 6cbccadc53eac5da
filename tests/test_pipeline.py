"""End to end: estimate_and_refine / Pipeline on a generated bin frame, and bad input."""
from __future__ import annotations

import numpy as np
import pytest

import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
from cellpose6d.data.bop import gt_instances
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.errors import InputError, IntrinsicsError, UnknownObjectError
from cellpose6d.estimate.base import Estimator
from cellpose6d.eval.metrics import add_or_adds
from cellpose6d.objects.library import load_builtin

CFG = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh"), refiner=StageConfig("icp-p2l"))


@pytest.fixture(scope="module")
def lib():
    return load_builtin()


@pytest.fixture(scope="module")
def sample(lib):
    return next(iter(iter_synth_frames(lib, n_frames=1, seed=11, config=SynthConfig(min_parts=3, max_parts=3))))


def test_pipeline_poses_grasps_and_frames(lib, sample):
    cell = default_cell().with_camera(sample.frame.intrinsics, sample.frame.T_base_cam)
    given, _ = gt_instances(sample, lib, min_visib=0.3)
    pipe = cp.Pipeline(lib, cell, CFG)
    res = pipe(sample.frame, instances=given)
    assert len(res) == len(given) >= 1
    for r in res:
        g = sample.gt[r.instance_id]
        m = lib[r.obj_id]
        err = add_or_adds(r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3],
                          m.points, m.adds_symmetric)
        assert err < 0.1 * m.diameter, (r.obj_id, err)
        assert np.allclose(r.T_base_obj, sample.frame.T_base_cam @ r.T_cam_obj)
        assert r.fit is not None and r.fit.refiner == "icp-p2l" and r.fit.fitness > 0.5
        assert 0.0 <= r.score <= 1.0 and set(r.timings_ms) >= {"segment", "estimate", "refine", "verify", "collide"}
        for gr in r.grasps:  # feasible grasps come with base-frame TCP poses
            assert gr.T_base_tcp is not None and gr.width <= cell.gripper.max_opening
        assert r.grasp_ready == (r.score >= CFG.verify.min_score and r.collision_free and len(r.grasps) > 0)
    # grasp-ready parts first
    flags = [r.grasp_ready for r in res]
    assert flags == sorted(flags, reverse=True)
    # the one-shot function gives the same poses (deterministic stages)
    again = cp.estimate_and_refine(sample.frame, lib, cell, CFG, instances=given)
    assert [r.obj_id for r in again] == [r.obj_id for r in res]
    assert all(np.allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-9) for a, b in zip(again, res))


def test_empty_depth_gives_empty_result(lib, sample):
    K = sample.frame.intrinsics
    frame = cp.Frame(np.zeros((K.height, K.width), np.float32), K, T_base_cam=sample.frame.T_base_cam)
    cfg = PipelineConfig(segmenter=StageConfig("classical"), estimator=StageConfig("fpfh"))
    cell = default_cell().with_camera(K, sample.frame.T_base_cam)  # the frame's own camera
    assert cp.Pipeline(lib, cell, cfg)(frame) == []


def test_bad_input_is_typed(lib, sample):
    pipe = cp.Pipeline(lib, default_cell().with_camera(sample.frame.intrinsics, sample.frame.T_base_cam), CFG)
    with pytest.raises(InputError):
        pipe("not a frame")  # type: ignore[arg-type]
    with pytest.raises(UnknownObjectError):
        pipe(sample.frame, instances=[cp.Instance(sample.gt[0].mask_visib, ["no_such_part"])])
    small = cp.CameraIntrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
    with pytest.raises(IntrinsicsError):
        pipe(cp.Frame(np.full((240, 320), 0.7, np.float32), small))
    with pytest.raises(UnknownObjectError):
        cp.Pipeline(["no_such_part"])


def test_product_default_uses_shipped_weights_when_present():
    from cellpose6d.config import WEIGHTS_DIR

    cfg = PipelineConfig.product_default()
    if (WEIGHTS_DIR / "pixelfusion-rgbd.pt").is_file():
        assert cfg.estimator.name == "pixelfusion-rgbd" and cfg.refiner.name == "icp-multiscale"
        assert cfg.fallback_estimator.name == "fpfh" and cfg.fallback_max_violation == 0.3
    else:
        assert cfg.estimator.name == "fpfh"


def test_top_candidates_keeps_best_per_instance():
    from cellpose6d.pipeline import top_candidates

    hs = [cp.Hypothesis(f"o{j}", np.eye(4), score=s, instance_id=i)
          for i, scores in enumerate([[0.1, 0.9, 0.5, 0.7], [0.3]]) for j, s in enumerate(scores)]
    out = top_candidates(hs, 2)
    assert [(h.instance_id, h.obj_id) for h in out] == [(0, "o1"), (0, "o3"), (1, "o0")]
    assert top_candidates(hs, 0) == hs


class _TiltedGT(Estimator):
    """Test estimator: the GT pose turned 90 deg about the object's x axis (a wrong pose that
    ICP cannot undo), to exercise the verification-gated fallback."""

    name = "tilted-gt"
    needs_depth, needs_rgb = True, False

    def __init__(self, sample):
        self.sample = sample

    def estimate(self, frame, instances, library):
        Rx = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
        return [cp.Hypothesis(inst.obj_ids[0], self.sample.gt[inst.instance_id].T_cam_obj @ Rx, 0.9,
                              inst.instance_id, estimator=self.name) for inst in instances]


def test_verified_fallback_replaces_poses_that_see_through_the_model(lib, sample):
    given, _ = gt_instances(sample, lib, min_visib=0.3)
    # the main estimator is replaced below; its config only has to differ from the fallback's
    base = dict(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh", {"restarts": 1}),
                refiner=StageConfig("icp-multiscale"), fallback_estimator=StageConfig("fpfh"))
    base["collision"] = CollisionConfig(enabled=False)
    base["grasps"] = GraspConfig(enabled=False)

    def run(tau):
        pipe = cp.Pipeline(lib, None, PipelineConfig(**base, fallback_max_violation=tau))
        pipe.estimator = _TiltedGT(sample)
        return {r.instance_id: r for r in pipe(sample.frame, instances=given)}

    def errs(res):
        out = {}
        for k, r in res.items():
            g, m = sample.gt[k], lib[r.obj_id]
            out[k] = add_or_adds(r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3],
                                 m.points, m.adds_symmetric) / m.diameter
        return out

    off, on = run(None), run(0.2)
    e_off, e_on = errs(off), errs(on)
    assert len(on) == len(given)
    # without the gate the tilted poses stay (only failures fall back); with it they are replaced
    assert not any("fallback" in n for r in off.values() for n in r.notes)
    assert sum(e > 0.1 for e in e_off.values()) >= 2
    replaced = [k for k, r in on.items() if any("fallback to fpfh" in n for n in r.notes)]
    assert replaced, "no instance was re-estimated"
    assert all(e_on[k] < 0.1 for k in replaced)
    assert sum(e < 0.1 for e in e_on.values()) > sum(e < 0.1 for e in e_off.values())
    assert all(r.timings_ms["fallback"] >= 0.0 for r in on.values())


def test_fallback_max_violation_is_checked():
    with pytest.raises(cp.ConfigError):
        PipelineConfig(fallback_max_violation=1.5)
    assert PipelineConfig.from_dict({"fallback_max_violation": 0.25}).fallback_max_violation == 0.25
