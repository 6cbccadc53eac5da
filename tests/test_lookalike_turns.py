"""The look-alike turns of a part (rotations mapping its principal axes onto each other) and
the second opinion that offers them: a part estimated a quarter turn out is recovered."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

import cellpose6d as cp
from conftest import TurnedGT
from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.data.bop import gt_instances
from cellpose6d.estimate.hypotheses import lookalike_turns, plausible_flips
from cellpose6d.eval.metrics import add
from cellpose6d.objects.library import load_builtin
from cellpose6d.objects.model import ObjectModel


def _box(ext) -> ObjectModel:
    return ObjectModel("box", 1, trimesh.creation.box(ext), float(np.linalg.norm(ext)))


def test_a_square_plate_turns_a_quarter_about_its_thin_axis():
    box = _box([0.10, 0.10, 0.03])
    turns = lookalike_turns(box)
    flips = [F for _, F in plausible_flips(box)]
    names = [n for n, _ in turns]
    assert len(names) == len(set(names)) > 0
    assert {"turn-90-minor", "turn-270-minor"} <= set(names)
    for _, F in turns:  # proper rotations about the centroid, none a single-axis half-turn
        R = F[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(F[:3, 3], 0.0, atol=3e-3)  # about the sampled surface's centroid (the origin)
        assert not any(np.allclose(R, G[:3, :3], atol=1e-6) for G in flips)  # those are the flips'


def test_only_a_plate_of_like_sides_turns_a_quarter_closely():
    # at 3 % of the diameter the square plate's quarter turns about its thin axis look alike,
    # a 2:1 plate's do not
    assert [n for n, _ in lookalike_turns(_box([0.10, 0.10, 0.03]), 0.03)] == ["turn-90-minor", "turn-270-minor"]
    assert lookalike_turns(_box([0.12, 0.06, 0.02]), 0.03) == []


def _errors(lib, sample, insts, gts, turns: int, below: float | None = None) -> tuple[list[float], list]:
    cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh", {"restarts": 1}),
                         refiner=StageConfig("icp-multiscale"), fallback_estimator=StageConfig("fpfh"),
                         fallback_max_violation=0.3, second_opinion_fallback=False, second_opinion_turns=turns,
                         second_opinion_below_score=below,
                         collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False))
    pipe = cp.Pipeline(lib, None, cfg)
    pipe.estimator = TurnedGT(sample, lambda m: lookalike_turns(m)[0][1])
    res = {r.instance_id: r for r in pipe(sample.frame, instances=insts)}
    out = []
    for i, g in zip(insts, gts):
        m, T = lib[g.obj_id], res[i.instance_id].T_cam_obj
        out.append(add(T[:3, :3], T[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3], m.points) / m.diameter)
    return out, [res[i.instance_id] for i in insts]


def test_the_second_opinion_recovers_a_quarter_turned_part():
    # two L brackets, each estimated a quarter turn about its major axis out (its legs swapped):
    # the half-turn flips do not undo that, the look-alike turns do where the pose sees through
    lib = load_builtin()
    assert not lib["l_bracket"].adds_symmetric and lookalike_turns(lib["l_bracket"])
    s = next(iter(iter_synth_frames(lib.subset(["l_bracket"]), n_frames=1, seed=2,
                                    config=SynthConfig(min_parts=2, max_parts=2))))
    insts, gts = gt_instances(s, lib, 0.3)
    (flips_only, _), (with_turns, _) = _errors(lib, s, insts, gts, 0), _errors(lib, s, insts, gts, 2)
    assert all(b <= a + 1e-6 for a, b in zip(flips_only, with_turns))
    assert any(a > 0.1 and b < 0.02 for a, b in zip(flips_only, with_turns))
    # the one left turned does not see through its model, but verifies low: by its score it
    # gets the second opinion as well
    left = [k for k, b in enumerate(with_turns) if b > 0.1]
    assert left
    below, res = _errors(lib, s, insts, gts, 2, below=0.6)
    assert all(b < 0.02 for b in below)
    assert all(any("verified at" in n for n in res[k].notes) for k in left)
