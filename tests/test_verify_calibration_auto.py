"""Verifier calibration on a segmenter's own segments: wrong-class and unmatched segments'
hypotheses are labelled wrong (unless the pose is of a real part of that class), rates by kind,
records saved and loaded."""
import numpy as np
import pytest
import trimesh

from cellpose6d.data.bop import GTInstance
from cellpose6d.errors import InputError
from cellpose6d.eval import verify_calibration as V
from cellpose6d.geometry.transforms import make_pose
from cellpose6d.objects.library import build_model
from cellpose6d.objects.model import ObjectLibrary
from cellpose6d.render.raycast import Renderer
from cellpose6d.types import CameraIntrinsics, Frame, Hypothesis, Instance

K = CameraIntrinsics(500.0, 500.0, 160.0, 120.0, 320, 240)


@pytest.fixture(scope="module")
def scene():
    """A 6 x 4 x 3 cm box (class "box") 0.6 m in front of the camera; the library also has a
    3 cm cube (class "cube") that is not in the scene. Segment 0 is the box's mask, segment 1
    a patch of the background."""
    box = build_model("box", 1, trimesh.creation.box((0.06, 0.04, 0.03)), n_points=400)
    cube = build_model("cube", 2, trimesh.creation.box((0.03, 0.03, 0.03)), n_points=400)
    lib = ObjectLibrary([box, cube])
    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    out = Renderer([box.mesh]).render([T], K)
    depth = out.depth.astype(np.float32)
    mask = out.ids == 0
    other = np.zeros_like(mask)
    other[5:25, 5:25] = True
    gt = [GTInstance(1, T, mask, 1.0, 0)]
    segs = [Instance(mask, ["box", "cube"], instance_id=10), Instance(other, ["box"], instance_id=11)]
    shifted = make_pose(np.eye(3), [0.0, 0.0, 0.64])
    hyps = [Hypothesis("box", T, 1.0, 10), Hypothesis("box", shifted, 1.0, 10), Hypothesis("cube", T, 1.0, 10),
            Hypothesis("box", T, 1.0, 11)]
    return lib, Frame(depth=depth, intrinsics=K), gt, segs, hyps, T


def test_wrong_class_and_unmatched_segments_are_labelled(scene):
    lib, frame, gt, segs, hyps, T = scene
    err, err_s, kind = V.label_hypotheses(lib, segs, hyps, gt)
    assert kind == ["pose", "pose", "class", "unmatched"]
    d = lib["box"].diameter
    assert err_s[0] < 1e-9 and err_s[1] / d > 0.1
    assert np.isinf(err_s[2]) and np.isinf(err[2])  # no cube in the scene: a cube pose is wrong wherever it is
    assert err_s[3] < 1e-9  # an unmatched segment's pose of a real part is still a right pose


def test_rates_by_kind_and_the_recorded_choice(scene, tmp_path):
    lib, frame, gt, segs, hyps, T = scene
    err, err_s, kind = V.label_hypotheses(lib, segs, hyps, gt)
    rec = V.FrameHypotheses(frame, [segs[0]], [T], [1], 0, np.array([0, 0, 0, 1]),
                            np.stack([h.T_cam_obj for h in hyps]), np.array(err), np.array(err_s),
                            np.array([lib[h.obj_id].diameter for h in hyps]),
                            hyp_obj=[h.obj_id for h in hyps], segments=segs, kind=np.array(kind),
                            chosen=np.array([False, False, True, True]))
    ok, ok_s = V.labels([rec])
    assert ok_s.tolist() == [True, False, False, True]
    ev = V.evaluate([rec], lib, V.VerifyTolerances(), 0.75)
    by = ev["adds_wrong_by_kind"]
    assert (by["pose"]["wrong"], by["class"]["wrong"], by["unmatched"]["wrong"]) == (1, 1, 0)
    assert by["pose"]["accepted"] == 0  # 4 cm behind the surface: no depth inliers
    cc = ev["chosen_counts"]
    assert cc["chosen"] == 2 and cc["chosen_adds_correct"] == 1  # the recorded choice, not the best score
    V.save_records([rec], tmp_path / "r.pkl.gz")
    back = V.load_records([tmp_path / "r.pkl.gz"])[0]
    assert back.kinds().tolist() == kind and back.models() == ["box", "box", "cube", "box"]
    assert np.array_equal(back.masks()[3], segs[1].mask)


def test_looks_and_masks_are_checked():
    assert V.look_config("heldout", "mixed").sensor == "mixed"
    assert V.look_config("randomised", "tof").look.enabled
    with pytest.raises(InputError):
        V.look_config("both", "mixed")  # "both" alternates two looks; it is not one config
    with pytest.raises(InputError):
        V.hypothesis_pipeline(ObjectLibrary([]), None, masks="segments")


def test_threshold_at_the_bound_keeps_the_clopper_pearson_bound_under_the_rate():
    from cellpose6d.verify import calibrate as C

    rng = np.random.default_rng(1)
    neg = np.sort(rng.uniform(0.0, 0.9, 1000))[::-1]
    s, c = np.concatenate([neg, rng.uniform(0.5, 1.0, 300)]), np.r_[np.zeros(1000, bool), np.ones(300, bool)]
    t_rate = C.threshold_at_fpr(s, c, 0.01)  # 10 of 1000 wrong may pass: bound 1.7 %
    t, held = C.threshold_at_fpr_bound(s, c, 0.01)
    k = int((neg >= t).sum())
    assert held and t > t_rate and C.fpr_upper_bound(k, 1000) <= 0.01 < C.fpr_upper_bound(k + 1, 1000)
    t_few, held_few = C.threshold_at_fpr_bound(s[:200], c[:200], 0.01)  # 200 wrong: no k bounds 1 %
    assert not held_few and t_few > neg[0]
