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


def test_mask_variants_are_the_mask_eroded_dilated_and_halved():
    from cellpose6d.estimate.hypotheses import mask_variants

    m = np.zeros((40, 60), bool)
    m[10:30, 10:50] = True  # 20 x 40 px, centroid at row 19, column 29
    v = dict(mask_variants(m))
    assert list(v) == ["eroded-1", "eroded-2", "dilated-1", "left half", "right half", "upper half", "lower half"]
    assert v["eroded-1"].sum() == 18 * 38 and v["eroded-2"].sum() == 16 * 36 and v["dilated-1"].sum() == 22 * 42
    assert v["left half"].sum() == 20 * 19 and v["right half"].sum() == 20 * 21
    assert v["upper half"].sum() == 9 * 40 and v["lower half"].sum() == 11 * 40
    assert all(not (x & ~m).any() for k, x in v.items() if k != "dilated-1")
    small = np.zeros((40, 60), bool)
    small[5:12, 5:12] = True  # 49 px: only the dilation keeps 50
    assert [k for k, _ in mask_variants(small)] == ["dilated-1"]
    assert mask_variants(np.zeros((4, 4), bool)) == []


def test_the_second_opinion_asks_the_estimator_again_on_mask_variants():
    # the quarter-turned L brackets again: with variants the main estimator is asked on each
    # doubted part's mask variants, and their best refined poses join the choice
    lib = load_builtin()
    s = next(iter(iter_synth_frames(lib.subset(["l_bracket"]), n_frames=1, seed=2,
                                    config=SynthConfig(min_parts=2, max_parts=2))))
    insts, gts = gt_instances(s, lib, 0.3)
    cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh", {"restarts": 1}),
                         refiner=StageConfig("icp-multiscale"), fallback_estimator=StageConfig("fpfh"),
                         fallback_max_violation=0.3, second_opinion_fallback=False, second_opinion_turns=0,
                         second_opinion_variants=2, collision=CollisionConfig(enabled=False),
                         grasps=GraspConfig(enabled=False))
    pipe = cp.Pipeline(lib, None, cfg)
    pipe.estimator = TurnedGT(s, lambda m: lookalike_turns(m)[0][1])
    asked = []
    est = pipe.estimator.estimate
    pipe.estimator.estimate = lambda frame, instances, library: asked.append(len(instances)) or est(frame, instances, library)
    res = pipe(s.frame, instances=insts)
    assert len(res) == len(insts) and len(asked) == 2 and asked[1] > asked[0]  # the variants, all parts at once
    assert all(len(r.notes) > 0 for r in res)
