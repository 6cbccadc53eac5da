"""An instance's unlikely classes are estimated only where they could still be chosen
(``PipelineConfig.prune_classes``): the same choices as estimating every class (the poses
within float rounding: the networks then run on fewer crops per batch), and a class that
cannot win is never estimated."""
from __future__ import annotations

import numpy as np
import pytest

import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.config import PipelineConfig
from cellpose6d.data.bop import gt_instances
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.errors import InputError
from cellpose6d.objects.library import load_builtin
from cellpose6d.types import Instance

pytest.importorskip("onnxruntime")


def _with_classes(inst: Instance, ids: list[str], probs: list[float]) -> Instance:
    return Instance(mask=inst.mask, obj_ids=ids, obj_probs=probs, instance_id=inst.instance_id, source="detector")


def test_pruned_classes_give_the_same_choices():
    lib = load_builtin()
    s = next(iter(iter_synth_frames(lib, n_frames=1, seed=23, config=SynthConfig(min_parts=4, max_parts=4))))
    cell = default_cell().with_camera(s.frame.intrinsics, s.frame.T_base_cam)
    given, _ = gt_instances(s, lib, min_visib=0.3)
    names = [m.name for m in lib]
    true = [g.obj_ids[0] for g in given]
    other = [next(n for n in names if n != t) for t in true]
    # a confident instance (its second class cannot beat a well-verified first), an unsure one
    # whose first guess is wrong (its true class must still be estimated), the rest as given
    insts = [_with_classes(given[0], [true[0], other[0]], [0.93, 0.05]),
             _with_classes(given[1], [other[1], true[1]], [0.55, 0.45])] + list(given[2:])
    runs = {}
    for prune in (True, False):
        pipe = cp.Pipeline(lib, cell, PipelineConfig.fast().replace(segmenter="given", num_threads=1,
                                                                     prune_classes=prune))
        seen = []
        est = pipe.estimator.estimate

        def recording(frame, instances, library, _est=est, _seen=seen):
            _seen.extend((i.instance_id, c) for i in instances for c in i.obj_ids)
            return _est(frame, instances, library)

        pipe.estimator.estimate = recording
        runs[prune] = (pipe(s.frame, instances=insts), seen)
    (pruned, seen_p), (full, seen_f) = runs[True], runs[False]
    assert len(pruned) == len(full) == len(given)
    for a, b in zip(pruned, full):
        assert (a.instance_id, a.obj_id, a.grasp_ready, len(a.grasps)) == (b.instance_id, b.obj_id, b.grasp_ready,
                                                                             len(b.grasps))
        assert abs(a.score - b.score) < 1e-6
        np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-6)
        for g, h in zip(a.grasps, b.grasps):
            np.testing.assert_allclose(g.T_cam_tcp, h.T_cam_tcp, atol=1e-6)
    by_id = {r.instance_id: r for r in pruned}
    assert by_id[given[0].instance_id].obj_id == true[0] and by_id[given[0].instance_id].score > 0.5
    assert (given[0].instance_id, other[0]) in seen_f and (given[0].instance_id, other[0]) not in seen_p
    assert (given[1].instance_id, true[1]) in seen_p  # the unsure instance's second class was estimated
    assert by_id[given[1].instance_id].obj_id == true[1]


def test_class_probabilities_are_checked():
    m = np.zeros((4, 4), bool)
    m[1:3, 1:3] = True
    with pytest.raises(InputError, match=r"obj_probs must be probabilities in \[0, 1\]"):
        Instance(mask=m, obj_ids=["hex_nut", "flange"], obj_probs=[0.9, 1.5])
    with pytest.raises(InputError, match="one probability per candidate"):
        Instance(mask=m, obj_ids=["hex_nut", "flange"], obj_probs=[0.9])
