"""Verifier calibration: ROC, threshold at a false-positive rate, z^2 noise fit, the config's
per-sensor tolerances and the calibration driver on a hand-built scene."""
import numpy as np
import pytest
import trimesh
import yaml

from cellpose6d.config import VERIFY_SENSORS, PipelineConfig, VerifyConfig
from cellpose6d.errors import ConfigError, InputError
from cellpose6d.eval import verify_calibration as V
from cellpose6d.geometry.transforms import make_pose
from cellpose6d.objects.library import build_model
from cellpose6d.objects.model import ObjectLibrary
from cellpose6d.render.raycast import Renderer
from cellpose6d.types import CameraIntrinsics, Frame, Instance
from cellpose6d.verify import calibrate as C

K = CameraIntrinsics(500.0, 500.0, 160.0, 120.0, 320, 240)


def test_threshold_at_fpr_is_the_smallest_grid_value_meeting_the_rate():
    rng = np.random.default_rng(0)
    neg = rng.uniform(0.0, 0.6, 200)
    neg[:3] = [0.95, 0.9, 0.7]   # the three highest wrong scores
    pos = rng.uniform(0.6, 1.0, 50)
    s, c = np.concatenate([pos, neg]), np.r_[np.ones(50, bool), np.zeros(200, bool)]
    t = C.threshold_at_fpr(s, c, 0.01)  # 2 of 200 wrong may pass: just above the third highest
    assert t == pytest.approx(0.701)
    assert C.rates_at(s, c, t)[1] <= 0.01 < C.rates_at(s, c, t - 0.001)[1]
    assert C.threshold_at_fpr(s, c, 0.0) == pytest.approx(0.951)
    with pytest.raises(InputError):
        C.threshold_at_fpr(pos, np.ones(50, bool), 0.01)  # no wrong hypotheses
    with pytest.raises(InputError):
        C.threshold_at_fpr([1.0, 0.5], [False, True], 0.0)  # a wrong one scores 1: no threshold <= 1


def test_roc_curve_and_auc_on_a_hand_example():
    s = [0.9, 0.8, 0.7, 0.6, 0.5]
    c = [True, False, True, False, False]
    ts, tpr, fpr = C.roc_curve(s, c)
    assert np.isinf(ts[0]) and tpr[0] == fpr[0] == 0.0 and tpr[-1] == fpr[-1] == 1.0
    assert np.all(np.diff(tpr) >= 0) and np.all(np.diff(fpr) >= 0)
    assert C.roc_auc(s, c) == pytest.approx(5 / 6)  # of the 6 (correct, wrong) pairs only (0.7, 0.8) is misordered
    assert C.rates_at(s, c, 0.7) == (1.0, pytest.approx(1 / 3))


def test_fit_sigma_1m_recovers_a_z2_noise_model():
    rng = np.random.default_rng(1)
    z = rng.uniform(0.4, 1.5, 20000)
    r = 0.002 * z ** 2 * rng.normal(size=z.size)
    # 3 sigma_fit covers 90 % of |N(0, 1)| sigma: sigma_fit = 1.645 / 3 x 2 mm
    assert C.fit_sigma_1m(z, r, 3.0, 0.9) == pytest.approx(1.645 / 3 * 0.002, rel=0.05)
    with pytest.raises(InputError):
        C.fit_sigma_1m(z, r[:10])


@pytest.fixture(scope="module")
def box_scene():
    """A 6 x 4 x 3 cm box 0.6 m in front of the camera, depth with 3 mm x z^2 noise."""
    m = build_model("box", 1, trimesh.creation.box((0.06, 0.04, 0.03)), n_points=400)
    lib = ObjectLibrary([m])
    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    out = Renderer([m.mesh]).render([T], K)
    rng = np.random.default_rng(2)
    depth = (out.depth + 0.003 * out.depth ** 2 * rng.normal(size=out.depth.shape)).astype(np.float32)
    depth[out.depth == 0] = 0
    return lib, Frame(depth=depth, intrinsics=K), Instance(out.ids == 0, ["box"], instance_id=0), T


def test_gt_residuals_measure_the_sensor_noise(box_scene):
    lib, frame, inst, T = box_scene
    z, d = C.gt_residuals(frame.depth, K, lib["box"], T, inst.mask)
    assert len(z) > 500 and np.allclose(z, 0.6 - 0.015, atol=0.002)  # the box's front face
    assert np.std(d) == pytest.approx(0.003 * 0.585 ** 2, rel=0.1)


def test_calibration_of_a_hand_built_frame_gives_a_loadable_snippet(box_scene, tmp_path):
    lib, frame, inst, T = box_scene
    m = lib["box"]
    shifts = [0.0, 0.001, 0.002, 0.02, 0.04, 0.06]  # m along z: three within 0.1 d, three beyond
    poses = np.stack([make_pose(np.eye(3), [0.0, 0.0, 0.6 + dz]) for dz in shifts])
    rec = V.FrameHypotheses(frame, [inst], [T], [1], 0, np.zeros(6, int), poses,
                            np.abs(shifts), np.abs(shifts), np.full(6, m.diameter))
    ok, ok_s = V.labels([rec])
    assert ok_s.tolist() == [True] * 3 + [False] * 3
    res = V.calibrate([rec], lib, max_fpr=0.01)
    assert res["tolerances"]["sigma_1m"] > 0.0015  # 3 mm noise at 1 m: wider than the default 1.5 mm
    assert res["after"]["adds"]["tpr"] == 1.0 and res["after"]["adds"]["fpr"] == 0.0
    assert res["after"]["adds"]["fpr_upper_95"] == pytest.approx(1 - 0.05 ** (1 / 3), abs=1e-4)  # 3 wrong ones
    V.write_outputs(res, tmp_path, "a hand-built frame")
    cfg = PipelineConfig.from_dict(yaml.safe_load((tmp_path / "verify.yaml").read_text()))
    assert cfg.verify.min_score == res["min_score"]
    assert cfg.verify.verifier_params()["sigma_1m"] == res["tolerances"]["sigma_1m"]
    assert "too few wrong hypotheses to hold FPR <= 0.01: about 299" in (tmp_path / "verify.yaml").read_text()
    assert (tmp_path / "roc.png").stat().st_size > 1000


def test_verify_config_tolerances_and_sensor_profiles_are_validated():
    v = PipelineConfig.from_dict({"verify": {"tolerances": {"sigma_1m": 0.003}}}).verify
    assert v.verifier_params()["sigma_1m"] == 0.003 and v.verifier_params()["tau_min_m"] == 0.005
    for bad in ({"tolerances": {"sigma": 0.003}}, {"tolerances": {"tau_min_m": 0.0}},
                {"tolerances": {"noise_k": "3"}}, {"params": {"noise_k": 2.0}}, {"sensor": "lidar"}):
        with pytest.raises(ConfigError):
            PipelineConfig.from_dict({"verify": bad})
    for name, (tol, min_score) in VERIFY_SENSORS.items():
        v = VerifyConfig(sensor=name)
        assert v.min_score == min_score and v.tolerances.model_dump() == tol
        assert VerifyConfig(sensor=name, min_score=0.5).min_score == 0.5  # stated values win
        assert PipelineConfig.from_dict(PipelineConfig(verify=v).to_dict()).verify == v


def test_fpr_upper_bound_says_how_many_wrong_hypotheses_a_rate_needs():
    assert C.fpr_upper_bound(0, 300) == pytest.approx(1 - 0.05 ** (1 / 300))
    assert C.fpr_upper_bound(0, 300) < 0.01 < C.fpr_upper_bound(0, 250)
    assert C.fpr_upper_bound(5, 100) > 0.05 and C.fpr_upper_bound(10, 10) == 1.0
    with pytest.raises(InputError):
        C.fpr_upper_bound(3, 2)


def test_the_pipelines_verifier_gets_the_sensors_tolerances(box_scene):
    from cellpose6d.pipeline import Pipeline

    lib = box_scene[0]
    cfg = PipelineConfig.classical().replace(verify={"sensor": "kinect"}, collision={"enabled": False},
                                             grasps={"enabled": False})
    pipe = Pipeline(lib, None, cfg)
    tol, min_score = VERIFY_SENSORS["kinect"]
    assert pipe.verifier.sigma_1m == tol["sigma_1m"] != VerifyConfig().tolerances.sigma_1m
    assert cfg.verify.min_score == min_score


def test_wrong_needed_matches_the_bound():
    n = C.wrong_needed(0.01)
    assert n == 299 and C.fpr_upper_bound(0, n) <= 0.01 < C.fpr_upper_bound(0, n - 1)
