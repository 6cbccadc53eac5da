"""PipelineConfig.flip_challenge: every chosen pose contends with its plausible half-turn flips."""
from __future__ import annotations

import numpy as np
import pytest

import cellpose6d as cp
from conftest import TurnedGT
from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
from cellpose6d.data.bop import gt_instances
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.estimate.hypotheses import plausible_flips
from cellpose6d.geometry.symmetry import symmetric_pose_distance
from cellpose6d.objects.library import load_builtin


@pytest.fixture(scope="module")
def lib():
    return load_builtin()


@pytest.fixture(scope="module")
def sample(lib):
    # two housings; without the challenge one of them verifies at 0.94 turned round
    cfg = SynthConfig(min_parts=2, max_parts=2)
    return next(iter(iter_synth_frames(lib.subset(["housing"]), n_frames=1, seed=2, config=cfg)))


def _pipe(lib, sample, on: bool) -> cp.Pipeline:
    cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh", {"restarts": 1}),
                         refiner=StageConfig("icp-multiscale"), fallback_estimator=None, fallback_max_violation=None,
                         collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False),
                         flip_challenge=on)
    p = cp.Pipeline(lib, None, cfg)
    p.estimator = TurnedGT(sample, lambda m: plausible_flips(m)[0][1])
    return p


def _turned_deg(lib, sample, results) -> dict[int, float]:
    return {r.instance_id: float(np.degrees(symmetric_pose_distance(
        r.T_cam_obj, sample.gt[r.instance_id].T_cam_obj, lib[r.obj_id])[0])) for r in results}


def test_flip_challenge_turns_housings_the_right_way_round(lib, sample):
    given, _ = gt_instances(sample, lib, min_visib=0.5)
    assert len(given) == 2
    off = _pipe(lib, sample, False)(sample.frame, instances=given)
    on_pipe = _pipe(lib, sample, True)
    on = on_pipe(sample.frame, instances=given)
    d_off, d_on = _turned_deg(lib, sample, off), _turned_deg(lib, sample, on)
    assert all(d > 150 for d in d_off.values()), d_off
    # depth verification alone would pass a turned-round housing (the gripper would not)
    assert max(r.score for r in off) > 0.75
    assert all(d < 5 for d in d_on.values()), d_on
    assert all(any(n.startswith("flip challenge: flip-") for n in r.notes) for r in on)
    assert on_pipe.last_timings_ms["flips"] > 0


def test_flip_challenge_is_bitwise_repeatable(lib, sample):
    given, _ = gt_instances(sample, lib, min_visib=0.5)

    def sig(results):
        return [(r.instance_id, r.T_cam_obj.tobytes(), np.float64(r.score).tobytes()) for r in results]

    a = _pipe(lib, sample, True)
    first = sig(a(sample.frame, instances=given))
    assert sig(a(sample.frame, instances=given)) == first
    assert sig(_pipe(lib, sample, True)(sample.frame, instances=given)) == first


def test_flip_challenge_skipped_when_it_would_pass_the_time_budget(lib, sample):
    given, _ = gt_instances(sample, lib, min_visib=0.5)
    p = _pipe(lib, sample, True)
    p._part_s["flips"] = 60.0  # last measured: a minute per part, far beyond the budget below
    res = p(sample.frame, instances=given, time_budget_ms=20_000)
    assert p.last_timed_out and all(r.timed_out for r in res)
    assert all("flip challenge skipped: the time budget ran out" in r.notes for r in res)
    assert all(d > 150 for d in _turned_deg(lib, sample, res).values())


def test_flip_challenge_is_a_strict_bool():
    assert PipelineConfig().flip_challenge is False
    assert PipelineConfig.from_dict({"flip_challenge": True}).flip_challenge is True
    with pytest.raises(cp.ConfigError, match="flip_challenge"):
        PipelineConfig.from_dict({"flip_challenge": "yes"})
