"""Calibration on simulated views with known truth: intrinsics, hand-eye (both setups), bad
input, the CLI writing the cell file, and a Pipeline built from the calibrated cell."""
from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

import cellpose6d as cp
from cellpose6d.calibrate.boards import BoardDetector
from cellpose6d.calibrate.handeye import board_poses, solve_handeye
from cellpose6d.calibrate.intrinsics import calibrate_intrinsics, detect_views
from cellpose6d.calibrate.simulate import default_camera, render_depth_distorted, simulate_calibration
from cellpose6d.cell import Cell
from cellpose6d.cli import main
from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
from cellpose6d.errors import InputError, UnitsError
from cellpose6d.geometry.rotations import axis_angle_to_matrix
from cellpose6d.objects.library import load_builtin

SPEC = "charuco:8x6:30:22:DICT_5X5_100"
W, H = 640, 480


def _err(T_true: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) between two poses."""
    D = np.linalg.inv(T_true) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return 1000 * float(np.linalg.norm(T_true[:3, 3] - T[:3, 3])), float(ang)


@pytest.fixture(scope="module")
def sim():
    return simulate_calibration(SPEC, default_camera(W, H), n_views=12, seed=3, supersample=2)


@pytest.fixture(scope="module")
def calib(sim):
    views = list(zip(sim.names, sim.images)) + [("blank.png", np.full((H, W), 90, np.uint8))]
    dets, missing = detect_views(views, BoardDetector(SPEC))
    return dets, missing, calibrate_intrinsics(dets, (W, H), not_found=missing)


def test_intrinsics_recovered(sim, calib):
    dets, missing, res = calib
    assert missing == ["blank.png"] and res.not_found == ["blank.png"]
    K, Kt = res.intrinsics, sim.K
    assert abs(K.fx / Kt.fx - 1) < 0.005 and abs(K.fy / Kt.fy - 1) < 0.005
    assert abs(K.cx - Kt.cx) < 3.0 and abs(K.cy - Kt.cy) < 3.0
    assert res.rms_px < 0.3 and not res.rejected
    # the lens: distorted positions of far-off-axis rays agree with the true lens within 0.5 px
    rays = np.array([[0.45, 0.3, 1.0], [-0.4, -0.3, 1.0], [0.0, 0.33, 1.0]])
    uv_t = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), Kt.K, np.array(Kt.dist))[0].reshape(-1, 2)
    uv = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K.K, np.array(K.dist))[0].reshape(-1, 2)
    assert np.abs(uv - uv_t).max() < 0.5 * (1 + np.abs(K.fx - Kt.fx))


def test_outlier_view_rejected_and_few_views_recommended(sim, calib):
    dets, _, _ = calib
    bad = dict(dets)
    d = bad["img_04.png"]
    noisy = d.image_points + np.random.default_rng(0).normal(0, 2.0, d.image_points.shape)
    bad["img_04.png"] = type(d)(d.ids, noisy, d.object_points)
    res = calibrate_intrinsics(bad, (W, H))
    assert res.rejected == ["img_04.png"]
    assert next(v for v in res.views if v.name == "img_04.png").rms_px > 1.0
    assert abs(res.intrinsics.fx / sim.K.fx - 1) < 0.005
    assert any("outlier" in r for r in res.recommendations)
    few = calibrate_intrinsics({n: dets[n] for n in list(dets)[:5]}, (W, H))
    assert any("usable views" in r for r in few.recommendations)
    with pytest.raises(InputError, match="at least 4"):
        calibrate_intrinsics({n: dets[n] for n in list(dets)[:3]}, (W, H), not_found=["x.png"])


def test_handeye_both_setups(sim, calib):
    dets, _, res = calib
    K = res.intrinsics
    B = board_poses(dets, K)
    reported = dict(zip(sim.names, sim.T_base_tcp_reported))
    r = solve_handeye(reported, B, dets, K, eye_in_hand=False)
    assert {c.method for c in r.candidates} == {"tsai", "park", "horaud", "andreff", "daniilidis",
                                                "robot-world-shah", "robot-world-li", "ml-refined"}
    assert r.best.reproj_px == min(c.reproj_px for c in r.candidates)
    mm, deg = _err(sim.T_handeye, r.T)
    assert mm < 2.0 and deg < 0.2, (mm, deg)
    assert not r.rejected
    j = solve_handeye(reported, B, dets, K, eye_in_hand=False, refine_intrinsics=True)
    assert j.method == "ml-refined+intrinsics" and j.intrinsics is not None and j.intrinsics.dist is not None
    assert abs(j.intrinsics.fx / sim.K.fx - 1) < 0.005 and abs(j.intrinsics.cx - sim.K.cx) < 3.0
    assert _err(sim.T_handeye, j.T)[0] < 2.0 and _err(sim.T_handeye, j.T)[1] < 0.2
    # one robot pose 2 deg off (a pose recorded for the wrong image): that view is rejected
    slipped = dict(reported)
    slipped["img_07.png"] = reported["img_07.png"] @ np.block(
        [[axis_angle_to_matrix(np.deg2rad([2.0, 0.0, 0.0])), np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    r = solve_handeye(slipped, B, dets, K, eye_in_hand=False)
    assert r.rejected == ["img_07.png"] and "img_07.png" not in r.per_view
    assert _err(sim.T_handeye, r.T)[0] < 2.0 and _err(sim.T_handeye, r.T)[1] < 0.2
    # eye-in-hand on the same views: a camera on the tool, the board fixed on the table
    X = np.eye(4)
    X[:3, :3] = axis_angle_to_matrix(np.deg2rad([2.0, -3.0, 90.0]))
    X[:3, 3] = [0.07, 0.0, 0.04]
    Y = np.eye(4)
    Y[:3, 3] = [0.6, 0.05, 0.0]
    rng = np.random.default_rng(5)
    eih = {}
    for n, Tcb in zip(sim.names, sim.T_cam_board):
        noise = np.eye(4)
        noise[:3, :3] = axis_angle_to_matrix(rng.normal(0, np.deg2rad(0.02), 3))
        noise[:3, 3] = rng.normal(0, 1e-4, 3)
        eih[n] = Y @ np.linalg.inv(Tcb) @ np.linalg.inv(X) @ noise
    r = solve_handeye(eih, B, dets, K, eye_in_hand=True)
    mm, deg = _err(X, r.T)
    assert mm < 2.0 and deg < 0.2, (mm, deg)
    assert _err(Y, r.T_board)[0] < 3.0
    # wrong units (cm declared as mm -> 10x too small) and a transposed rotation convention
    tenth = {n: np.block([[T[:3, :3], T[:3, 3:] / 10], [T[3:]]]) for n, T in reported.items()}
    with pytest.raises(UnitsError, match="--units"):
        solve_handeye(tenth, B, dets, K, eye_in_hand=False)
    transposed = {n: np.block([[T[:3, :3].T, T[:3, 3:]], [T[3:]]]) for n, T in reported.items()}
    with pytest.raises(UnitsError):
        solve_handeye(transposed, B, dets, K, eye_in_hand=False)
    with pytest.raises(InputError, match="at least 5"):
        solve_handeye({n: reported[n] for n in list(reported)[:4]}, B, dets, K, eye_in_hand=False)


def test_cli_cell_file_and_pipeline_base_frame_poses(sim, tmp_path):
    """Calibrate with the CLI into a cell file, then find a part placed at a known base-frame
    pose, imaged through the true distorted camera, with a Pipeline built from that file."""
    data = sim.write(tmp_path / "sim")
    cv2.imwrite(str(data / "blank.png"), np.full((H, W), 90, np.uint8))
    images = sorted(str(p) for p in data.glob("*.png"))
    cell = tmp_path / "cell.yaml"
    assert main(["calibrate", "intrinsics", *images, "--board", SPEC, "--cell", str(cell)]) == 0
    report = json.loads((tmp_path / "cell_calibration" / "intrinsics.json").read_text())
    assert report["board_not_found"] == ["blank.png"]
    png = cv2.imread(str(tmp_path / "cell_calibration" / "coverage.png"))
    assert png.shape == (H, W, 3)
    # intrinsics again: the camera is already in the file -> refused without --force
    assert main(["calibrate", "intrinsics", *images[:8], "--board", SPEC, "--cell", str(cell)]) == 2
    # robot poses without an image pose for blank.png: a count mismatch
    assert main(["calibrate", "handeye", "--eye-to-hand", "--robot-poses", str(data / "robot_poses.json"),
                 *images, "--board", SPEC, "--cell", str(cell)]) == 2
    assert main(["calibrate", "handeye", "--eye-to-hand", "--robot-poses", str(data / "robot_poses.csv"),
                 "--units", "mm", "--rotation", "quat", *images[1:], "--board", SPEC, "--cell", str(cell)]) == 0
    c = Cell.from_yaml(cell)
    assert c.intrinsics.dist is not None and c.T_base_cam is not None
    assert _err(sim.T_handeye, c.T_base_cam)[0] < 2.0
    # the joint refinement replaces the camera too: only with --force
    joint = ["calibrate", "handeye", "--eye-to-hand", "--robot-poses", str(data / "robot_poses.json"), *images[1:],
             "--board", SPEC, "--refine-intrinsics"]
    assert main(joint + ["--cell", str(tmp_path / "joint.yaml"), "--intrinsics", str(cell)]) == 0  # a new file
    cj = Cell.from_yaml(tmp_path / "joint.yaml")
    assert cj.intrinsics != c.intrinsics and abs(cj.intrinsics.fx / sim.K.fx - 1) < 0.005
    assert main(joint + ["--cell", str(cell)]) == 2  # would replace the camera without --force

    lib = load_builtin().subset(["l_bracket"])
    T_base_obj = np.eye(4)
    T_base_obj[:3, :3] = axis_angle_to_matrix(np.deg2rad([20.0, -15.0, 35.0]))
    T_base_obj[:3, 3] = [0.84, 0.17, 0.06]  # off-axis, where the lens shifts the image by several mm
    T_cam_obj = np.linalg.inv(sim.T_handeye) @ T_base_obj  # the true camera sees the part
    depth, ids = render_depth_distorted([lib["l_bracket"].mesh], [T_cam_obj], sim.K)
    assert (ids == 0).sum() > 500
    frame = cp.Frame(depth=depth, intrinsics=c.intrinsics)  # calibrated, distorted camera model
    cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh"), refiner=StageConfig("icp-p2l"),
                         fallback_estimator=None, fallback_max_violation=None,
                         collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False))
    res = cp.Pipeline(lib, c, cfg)(frame, instances=[cp.Instance(ids == 0, ["l_bracket"])])
    assert len(res) == 1
    mm, deg = _err(T_base_obj, res[0].T_base_obj)
    assert mm < 4.0 and deg < 1.0, (mm, deg)
    # control: the same frame and cell with the distortion dropped miss the part by more
    pin = replace(c.intrinsics, dist=None)
    res = cp.Pipeline(lib, c.with_camera(pin, c.T_base_cam), cfg)(
        cp.Frame(depth=depth, intrinsics=pin), instances=[cp.Instance(ids == 0, ["l_bracket"])])
    assert _err(T_base_obj, res[0].T_base_obj)[0] > max(1.0, 3 * mm)


def test_cli_simulate_and_register(tmp_path):
    out = tmp_path / "rgbd"
    assert main(["calibrate", "simulate", str(out), "--views", "5", "--size", "640x480", "--rgbd", "--seed", "2",
                 "--supersample", "2"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert len(list(out.glob("img_*.png"))) == 5 and (out / "robot_poses.csv").is_file()
    from cellpose6d.calibrate.cellfile import camera_dict, merge_cell
    from cellpose6d.types import CameraIntrinsics

    K = CameraIntrinsics.from_K(truth["K"], 640, 480, truth["dist"])
    cell = tmp_path / "cell.yaml"
    merge_cell(cell, {"camera": camera_dict(K)}, "intrinsics", {}, "test")
    args = ["calibrate", "register", "--cell", str(cell), "--depth", str(out / "depth.png"), "--depth-scale", "0.001",
            "--depth-camera", str(out / "depth_camera.yaml"), "--color", str(out / "color.png"), "--board", SPEC,
            "--out", str(tmp_path / "registered.png"), "--write-cell"]
    assert main(args) == 0
    reg = cv2.imread(str(tmp_path / "registered.png"), cv2.IMREAD_UNCHANGED)
    assert reg.shape == (480, 640) and reg.dtype == np.uint16 and (reg > 0).mean() > 0.5
    c = Cell.from_yaml(cell)  # the merged file (with depth_camera) still loads
    assert c.intrinsics == K
    # a depth scale 10x off (decimetres declared as millimetres) is a units error, exit code 2
    assert main(args[:7] + ["0.01"] + args[8:-1]) == 2
