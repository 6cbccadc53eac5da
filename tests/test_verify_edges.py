"""Colour-edge verification: hand-built edge maps, and a shaded rendering of the built-in
housing where the true pose must beat a shifted and a turned-round one (real Open3D ray
casting, no mocks)."""
import numpy as np
import pytest

from cellpose6d.errors import InputError
from cellpose6d.geometry.transforms import make_pose
from cellpose6d.objects.library import load_library
from cellpose6d.render.raycast import Renderer
from cellpose6d.types import CameraIntrinsics, Frame, Hypothesis, Instance, VerifyScores
from cellpose6d.verify.depth import DepthVerifier, best_per_instance, close_contenders
from cellpose6d.verify.edges import (chamfer_agreement, edge_orientation, image_edges, model_edges,
                                     pose_edge_score)

K = CameraIntrinsics(600.0, 600.0, 159.5, 119.5, 320, 240)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _square(h=60, w=60, lo=15, hi=45) -> np.ndarray:
    e = np.zeros((h, w), bool)
    e[lo, lo:hi + 1] = e[hi, lo:hi + 1] = True
    e[lo:hi + 1, lo] = e[lo:hi + 1, hi] = True
    return e


def test_model_edges_silhouette_depth_jump_and_crease():
    depth = np.zeros((20, 30), np.float32)
    depth[5:15, 5:25] = 0.5
    normals = np.zeros((20, 30, 3), np.float32)
    normals[5:15, 5:15] = [0.0, 0.0, -1.0]
    normals[5:15, 15:25] = [np.sin(0.8), 0.0, -np.cos(0.8)]  # a fold of 46 deg at column 15
    e = model_edges(depth, normals, crease_deg=30.0)
    assert e[5, 10] and e[14, 10] and e[10, 5] and e[10, 24]  # silhouette ring
    assert e[10, 14] and e[10, 15] and not e[10, 12]  # the fold, and nothing on the flat face
    assert not model_edges(depth, normals, crease_deg=60.0)[10, 14]  # a 46 deg fold is no 60 deg crease
    depth[5:15, 15:25] = 0.52  # a 2 cm step
    normals[5:15, 15:25] = [0.0, 0.0, -1.0]
    e2 = model_edges(depth, normals, jump_m=0.01)
    assert e2[10, 14] and e2[10, 15] and not model_edges(depth, normals, jump_m=0.03)[10, 14]
    assert not e2[0:5].any() and not e2[:, 0:5].any()  # background is never an edge


def test_edge_orientation_across_the_edge():
    e = np.zeros((40, 40), bool)
    e[:, 20] = True  # vertical line: across it is x (0 rad)
    assert abs(edge_orientation(e)[20, 20]) < 0.05
    assert abs(abs(edge_orientation(e.T)[20, 20]) - np.pi / 2) < 0.05  # horizontal line
    d = np.eye(40, dtype=bool)  # the main diagonal: across it is the other diagonal (-45 deg in image axes)
    assert abs(edge_orientation(d)[20, 20] + np.pi / 4) < 0.05


def test_chamfer_agreement_identity_shift_and_missing_edges():
    sq = _square()
    assert chamfer_agreement(sq, sq) == pytest.approx(1.0)
    near = np.roll(sq, 2, axis=1)
    far = np.roll(sq, 8, axis=1)
    s_near, s_far = chamfer_agreement(sq, near, tau_px=4.0), chamfer_agreement(sq, far, tau_px=4.0)
    assert 0.0 < s_far < s_near < 1.0
    assert chamfer_agreement(sq, far, tau_px=4.0, search_px=8) == pytest.approx(1.0)  # an 8 px shift is searched
    # an image with an inner rim the model lacks: the model's edges all match (precision 1),
    # but recall drops, so a pose showing fewer edges cannot win by showing less
    img = sq | _square(lo=22, hi=38)
    assert chamfer_agreement(sq, img) < chamfer_agreement(img, img) - 0.2
    assert chamfer_agreement(sq, np.zeros_like(sq)) == 0.0
    region = np.zeros_like(sq)
    region[:, :10] = True  # no edge pixel inside
    assert chamfer_agreement(sq, sq, region) == 0.0


def test_bad_input_is_refused():
    with pytest.raises(InputError, match="uint8"):
        image_edges(np.zeros((10, 10), np.uint8))
    with pytest.raises(InputError, match="tau_px"):
        chamfer_agreement(_square(), _square(), tau_px=0.0)
    with pytest.raises(InputError, match="search_px"):
        chamfer_agreement(_square(), _square(), search_px=-1)
    with pytest.raises(InputError, match="shape"):
        chamfer_agreement(_square(), _square(h=50))
    with pytest.raises(InputError, match="edge_weight"):
        DepthVerifier(edge_weight=1.5)


@pytest.fixture(scope="module")
def housing_view():
    """The housing 0.45 m away, pocket towards the camera, tilted 25 deg so two side faces
    show, Lambert-shaded in flat colour over a grey background; its depth and mask."""
    lib = load_library("builtin", with_grasps=False).subset(["housing"])
    m = lib["housing"]
    R = _rx(np.pi + np.radians(25.0))  # object +z (the pocket's opening) towards the camera, tilted
    T = make_pose(R, [0.01, 0.0, 0.45])
    out = Renderer([m.mesh]).render([T], K)
    light = np.array([0.4, -0.5, -1.0])  # towards the light
    light /= np.linalg.norm(light)
    lam = np.clip(out.normals @ light, 0.0, 1.0)
    rgb = np.full((K.height, K.width, 3), 60, np.uint8)
    hit = out.ids == 0
    rgb[hit] = (np.array([180.0, 60.0, 60.0]) * (0.3 + 0.7 * lam[hit, None])).astype(np.uint8)
    depth = np.where(hit, out.depth, np.float32(0.6)).astype(np.float32)
    return lib, T, Frame(depth, K, rgb=rgb), Instance(hit, ["housing"], instance_id=0)


def _flip_x(m):
    """Half a turn about the housing's x axis through its centre: pocket away from the camera."""
    c = m.mesh.bounds.mean(axis=0)
    return make_pose(_rx(np.pi), c - _rx(np.pi) @ c)


def test_true_pose_beats_shifted_and_turned_round(housing_view):
    lib, T, frame, inst = housing_view
    m = lib["housing"]
    def score(T_, search_px=0):
        return pose_edge_score(frame.rgb, K, m.mesh, T_, inst.mask, search_px=search_px)

    good = score(T)
    shift = make_pose(np.eye(3), [0.012, 0.0, 0.0])  # 12 mm is ~16 px here
    assert good > 0.6
    assert score(shift @ T) < good - 0.25  # the silhouette no longer matches
    assert score(T @ _flip_x(m)) < good - 0.08  # same outline, but the pocket's rim is missing
    # the shift search forgives a few pixels (3 mm ~ 4 px), not 16
    small = make_pose(np.eye(3), [0.003, 0.0, 0.0]) @ T
    assert score(small) < good - 0.15 and score(small, 6) == pytest.approx(score(T, 6), abs=0.02)
    assert score(shift @ T, 6) < good - 0.2 and score(T @ _flip_x(m), 6) < good - 0.08
    assert pose_edge_score(frame.rgb, K, m.mesh, make_pose(np.eye(3), [0.0, 0.0, -1.0]) @ T, None) == 0.0


def test_close_depth_scores_are_decided_by_colour_edges(housing_view):
    lib, T, frame, inst = housing_view
    m = lib["housing"]
    hyps = [Hypothesis("housing", T, 0.5, 0), Hypothesis("housing", T @ _flip_x(m), 0.9, 0)]
    # the turned-round pose a hair ahead on depth: depth alone takes it
    scores = [VerifyScores(0.9, 0.0, 0.9, 0.80), VerifyScores(0.9, 0.0, 0.9, 0.82)]
    assert best_per_instance(hyps, scores)[0][0] is hyps[1]
    v = DepthVerifier(edge_weight=0.5, edge_margin=0.05)
    (h, s), = v.choose_best(frame, [inst], hyps, lib, scores)
    assert h is hyps[0] and s.score == 0.80 and s.edge is not None and s.edge > 0.6
    # outside the margin depth decides; weight 0 and RGB-less frames are depth only
    narrow = DepthVerifier(edge_weight=0.5, edge_margin=0.01)
    assert narrow.choose_best(frame, [inst], hyps, lib, scores)[0][0] is hyps[1]
    assert DepthVerifier(edge_weight=0.0).choose_best(frame, [inst], hyps, lib, scores)[0][0] is hyps[1]
    no_rgb = Frame(frame.depth, K)
    (h, s), = v.choose_best(no_rgb, [inst], hyps, lib, scores)
    assert h is hyps[1] and s.edge is None


def test_close_contenders_per_instance():
    hyps = [Hypothesis("a", np.eye(4), 1.0, i) for i in (0, 0, 0, 1, 1)]
    scores = [VerifyScores(score=s) for s in (0.80, 0.77, 0.60, 0.9, 0.5)]
    assert close_contenders(hyps, scores, 0.05) == [0, 1]  # instance 1 has a clear winner
    assert close_contenders(hyps, scores, 0.5) == [0, 1, 2, 3, 4]


def test_pipeline_uses_the_edge_term_only_with_rgb():
    import cellpose6d as cp
    from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig, VerifyConfig
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames

    lib = load_library("builtin", with_grasps=False)
    s = next(iter(iter_synth_frames(lib, 1, seed=11, config=SynthConfig(min_parts=3, max_parts=3))))
    given, _ = gt_instances(s, lib, min_visib=0.3)

    def run(weight, frame):
        cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh"), refiner=StageConfig("icp-p2l"),
                             collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False),
                             verify=VerifyConfig(params={"edge_weight": weight}))
        pipe = cp.Pipeline(lib, None, cfg)
        assert pipe.verifier.edge_weight == weight
        return {r.instance_id: r for r in pipe(frame, instances=given)}

    on = run(0.5, s.frame)
    measured = [r.verification.edge for r in on.values() if r.verification.edge is not None]
    assert measured and all(0.0 <= e <= 1.0 for e in measured)  # FPFH offers close flips: some were decided
    depth_only = run(0.0, s.frame)
    assert all(r.verification.edge is None for r in depth_only.values())
    no_rgb = run(0.5, Frame(s.frame.depth, s.frame.intrinsics, T_base_cam=s.frame.T_base_cam))
    for k, r in no_rgb.items():  # without RGB: the depth-only choice
        assert r.verification.edge is None and np.allclose(r.T_cam_obj, depth_only[k].T_cam_obj)
