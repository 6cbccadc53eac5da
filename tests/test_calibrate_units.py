"""Calibration building blocks with hand-worked references: board specs, robot pose files,
distortion in CameraIntrinsics, undistortion, depth registration, the cell-file merge."""
from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import yaml

from cellpose6d.calibrate.boards import BoardDetector, Detection, parse_board
from cellpose6d.calibrate.cellfile import camera_dict, merge_cell
from cellpose6d.calibrate.intrinsics import coverage_grid
from cellpose6d.calibrate.registration import depth_scale_check, register_depth_to_color
from cellpose6d.calibrate.robot_poses import load_robot_poses, match_poses
from cellpose6d.calibrate.simulate import BoardRenderer, default_camera, plane_depth, simulate_rgbd
from cellpose6d.calibrate.undistort import undistort_image
from cellpose6d.cell import Cell
from cellpose6d.errors import ConfigError, InputError, IntrinsicsError, UnitsError
from cellpose6d.types import CameraIntrinsics

SPEC = "charuco:8x6:30:22:DICT_5X5_100"


# -- board specs ----------------------------------------------------------------------------
def test_board_spec_parsing_and_corners():
    b = parse_board("charuco:8x6:30:22:5X5_100")
    assert (b.kind, b.cols, b.rows, b.dictionary) == ("charuco", 8, 6, "DICT_5X5_100")
    assert b.square == pytest.approx(0.030) and b.marker == pytest.approx(0.022)
    assert b.n_corners == 35
    c = parse_board("chessboard:3x3:10").corner_points()  # 2x2 inner corners, row-major
    assert np.allclose(c, [[0.01, 0.01, 0], [0.02, 0.01, 0], [0.01, 0.02, 0], [0.02, 0.02, 0]])
    for bad in ("charuco:8x6:30:22", "circles:8x6:30", "charuco:8x6:30:35:DICT_5X5_100",
                "charuco:8x6:30:22:DICT_9X9_1", "chessboard:8by6:30", "chessboard:8x6:3000",
                "charuco:12x12:30:22:DICT_4X4_50"):
        with pytest.raises(InputError):
            parse_board(bad)


def test_charuco_detection_matches_projected_truth():
    K = default_camera(640, 480)
    r = BoardRenderer(SPEC, K, supersample=2)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    T[:3, 3] = [-0.12, -0.08, 0.45]
    det = BoardDetector(SPEC)
    d = det.detect(r.render(T, rng=np.random.default_rng(0)))
    assert d is not None and len(d.ids) >= 30
    # truth: cv2.projectPoints of the board corners through the distorted lens
    err = np.linalg.norm(d.image_points - r.project_corners(T)[d.ids], axis=1)
    assert err.max() < 0.5 and np.sqrt(np.mean(err ** 2)) < 0.2
    assert det.detect(np.full((480, 640), 128, np.uint8)) is None  # no board
    with pytest.raises(InputError):
        det.detect(np.zeros((480, 640), np.float32))


def test_chessboard_detection():
    K = replace(default_camera(640, 480), dist=None)
    r = BoardRenderer("chessboard:7x5:30", K, supersample=2)
    T = np.eye(4)
    T[:3, 3] = [-0.105, -0.075, 0.5]
    d = BoardDetector("chessboard:7x5:30").detect(r.render(T, rng=np.random.default_rng(0)))
    assert d is not None and len(d.ids) == 24
    assert np.abs(d.image_points - r.project_corners(T)).max() < 0.3


def test_coverage_grid_counts():
    pts = np.array([[10.0, 10.0], [630.0, 470.0], [15.0, 12.0]])
    d = Detection(np.arange(3), pts, np.zeros((3, 3)))
    g = coverage_grid([d], (640, 480), grid=(8, 6))
    assert g.shape == (6, 8) and g[0, 0] == 2 and g[5, 7] == 1 and g.sum() == 3


# -- robot pose files -----------------------------------------------------------------------
RZ90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])


def _csv(tmp_path, header, row):
    p = tmp_path / "poses.csv"
    p.write_text(header + "\n" + row + "\n")
    return p


def test_csv_rotvec_quat_euler(tmp_path):
    p = _csv(tmp_path, "image,x,y,z,rx,ry,rz", "img_00.png,100,200,300,0,0,90")
    T = load_robot_poses(p, units="mm", rotation="rotvec", angles="deg")["img_00.png"]
    assert np.allclose(T[:3, :3], RZ90, atol=1e-12) and np.allclose(T[:3, 3], [0.1, 0.2, 0.3])
    s = np.sqrt(0.5)
    p = _csv(tmp_path, "qx,qy,qz,qw,image,x,y,z", f"0,0,{s},{s},a/img_00.png,0.1,0.2,0.3")  # columns by name
    T = load_robot_poses(p, units="m", rotation="quat")["img_00.png"]
    assert np.allclose(T[:3, :3], RZ90, atol=1e-12)
    # roll then yaw about fixed axes: Rz(90) @ Rx(90), worked by hand
    p = _csv(tmp_path, "image,x,y,z,roll,pitch,yaw", f"img_00.png,0.1,0.2,0.3,{np.pi / 2},0,{np.pi / 2}")
    T = load_robot_poses(p, units="m", rotation="euler-xyz", angles="rad")["img_00.png"]
    assert np.allclose(T[:3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)


def test_pose_conventions_are_never_guessed(tmp_path):
    p = _csv(tmp_path, "image,x,y,z,rx,ry,rz", "img_00.png,100,200,300,0,0,1")
    with pytest.raises(InputError, match="units"):
        load_robot_poses(p, units=None, rotation="rotvec", angles="rad")
    with pytest.raises(InputError, match="--rotation"):
        load_robot_poses(p, units="mm", rotation=None, angles="rad")
    with pytest.raises(InputError, match="--angles"):
        load_robot_poses(p, units="mm", rotation="rotvec")
    with pytest.raises(InputError, match="qw"):
        load_robot_poses(p, units="mm", rotation="quat")
    with pytest.raises(UnitsError, match="millimetres declared as metres"):
        load_robot_poses(p, units="m", rotation="rotvec", angles="rad")
    p = _csv(tmp_path, "image,x,y,z,qw,qx,qy,qz", "img_00.png,100,200,300,0.9,0,0,0.1")
    with pytest.raises(InputError, match="unit quaternion"):
        load_robot_poses(p, units="mm", rotation="quat")


def test_json_poses_units_and_orthonormality(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [500.0, 0.0, 400.0]
    p = tmp_path / "poses.json"
    p.write_text(json.dumps({"units": "mm", "poses": [{"image": "a.png", "T_base_tcp": T.tolist()}]}))
    assert np.allclose(load_robot_poses(p)["a.png"][:3, 3], [0.5, 0.0, 0.4])
    with pytest.raises(UnitsError, match="file says units"):
        load_robot_poses(p, units="m")
    T[0, 0] = 1.2  # scaled axis: not a rotation
    p.write_text(json.dumps({"units": "mm", "poses": [{"image": "a.png", "T_base_tcp": T.tolist()}]}))
    with pytest.raises(InputError, match=r"a\.png.*not orthonormal"):
        load_robot_poses(p)
    p.write_text(json.dumps({"poses": [{"image": "a.png", "T_base_tcp": np.eye(4).tolist()}]}))
    with pytest.raises(InputError, match="units must be declared"):
        load_robot_poses(p)


def test_pose_count_must_match_images():
    poses = {"a.png": np.eye(4), "b.png": np.eye(4)}
    assert list(match_poses(poses, ["dir/b.png", "a.png"])) == ["b.png", "a.png"]
    with pytest.raises(InputError, match=r"images without a pose: \['c.png'\]"):
        match_poses(poses, ["a.png", "b.png", "c.png"])
    with pytest.raises(InputError, match=r"poses without an image: \['b.png'\]"):
        match_poses(poses, ["a.png"])


# -- distortion model and undistortion ------------------------------------------------------
def test_intrinsics_dist_validation():
    K = CameraIntrinsics(500, 500, 320, 240, 640, 480, dist=(0.1, -0.05, 0, 0, 0.01))
    assert K.dist == (0.1, -0.05, 0.0, 0.0, 0.01) and K.scaled(0.5).dist == K.dist
    assert CameraIntrinsics(500, 500, 320, 240, 640, 480, dist=[0] * 5).dist is None
    assert len(CameraIntrinsics.from_K(K.K, 640, 480, list(range(1, 9))).dist) == 8
    for bad in ([0.1, 0.2, 0.0, 0.0], [np.nan] * 5):
        with pytest.raises(IntrinsicsError):
            CameraIntrinsics(500, 500, 320, 240, 640, 480, dist=bad)


def test_undistorted_depth_is_the_pinhole_depth_and_never_interpolated():
    K = default_camera(320, 240)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.4, 0.2, 0.0]))[0]
    T[:3, 3] = [0.0, 0.0, 0.6]
    # distorted depth from per-pixel undistorted rays (cv2.undistortPoints); the pinhole truth
    # from the plane equation with pinhole rays; undistortion goes through initUndistortRectifyMap
    dist_depth = plane_depth(K, T)
    und = undistort_image(dist_depth, K, nearest=True)
    truth = plane_depth(replace(K, dist=None), T)
    inner = np.zeros_like(und, bool)
    inner[30:-30, 40:-40] = True
    grad = np.hypot(*np.gradient(truth))  # m per pixel: nearest neighbour is off by < ~0.7 px of it
    assert (np.abs(und - truth)[inner] <= 0.75 * grad[inner] + 1e-6).all()
    assert set(np.unique(und)) <= set(np.unique(dist_depth)) | {0.0}
    step = np.where(np.arange(320)[None, :] < 150, np.float32(0.5), np.float32(0.9)).repeat(240, 0)
    assert set(np.unique(undistort_image(step, K, nearest=True))) <= {0.0, np.float32(0.5), np.float32(0.9)}


# -- depth-to-colour registration -----------------------------------------------------------
def test_registered_plane_depth_and_step_edges():
    Kc = default_camera(320, 240)
    Kd = CameraIntrinsics(280.0, 280.0, 159.5, 119.5, 320, 240)
    T_cd = np.eye(4)
    T_cd[:3, :3] = cv2.Rodrigues(np.deg2rad([0.5, -0.4, 0.3]))[0]
    T_cd[:3, 3] = [0.025, 0.0, 0.0]
    T_cb = np.eye(4)
    T_cb[:3, :3] = cv2.Rodrigues(np.array([0.3, 0.0, 0.0]))[0]
    T_cb[:3, 3] = [-0.1, -0.1, 0.7]
    reg = register_depth_to_color(plane_depth(Kd, np.linalg.inv(T_cd) @ T_cb), Kd, Kc, T_cd)
    truth = plane_depth(Kc, T_cb)
    ok = reg > 0
    assert ok[20:-20, 20:-20].mean() > 0.97
    # nearest-pixel splatting: within the plane's depth change over one pixel (< 2 mm here)
    assert np.abs(reg - truth)[ok].max() < 0.002
    # a depth step moved by a pure translation keeps exactly two depths: no blended edge values
    T_t = np.eye(4)
    T_t[:3, 3] = [0.03, 0.0, 0.01]
    step = np.where(np.arange(320)[None, :] < 160, np.float32(0.5), np.float32(0.8)).repeat(240, 0)
    vals = np.unique(register_depth_to_color(step, Kd, Kc, T_t))
    assert np.allclose(vals, [0.0, 0.51, 0.81], atol=1e-6)


def test_depth_scale_check_finds_scale_errors():
    Kc = default_camera(640, 480)
    for factor, ok in ((1.0, True), (1.04, False)):
        color, depth_mm, Kd, T_cd = simulate_rgbd(SPEC, Kc, seed=1, depth_scale_error=factor)
        reg = register_depth_to_color(depth_mm.astype(np.float32) * np.float32(0.001), Kd, Kc, T_cd)
        rep = depth_scale_check(reg, color, Kc, BoardDetector(SPEC), depth_scale_used=0.001)
        assert rep.ok == ok and rep.scale == pytest.approx(factor, abs=0.004) and rep.residual_mm < 2.0
    assert rep.suggested_depth_scale == pytest.approx(0.001 / 1.04, rel=0.004)
    reg_cm = reg * 10  # centimetre values read as decimetres: 10x off
    with pytest.raises(UnitsError):
        depth_scale_check(reg_cm, color, Kc, BoardDetector(SPEC))


# -- cell file merge ------------------------------------------------------------------------
def test_cell_merge_force_rule(tmp_path):
    path = tmp_path / "cell.yaml"
    K = CameraIntrinsics(600.0, 601.0, 320.0, 240.0, 640, 480, dist=(-0.1, 0.05, 0.0, 0.0, 0.0))
    merge_cell(path, {"camera": camera_dict(K)}, "intrinsics", {"rms_px": 0.1}, "cellpose6d calibrate intrinsics x",
               rms_px=0.1)
    cell = Cell.from_yaml(path)
    assert cell.intrinsics == K and cell.T_base_cam is None
    T = np.eye(4)
    T[:3, 3] = [0.6, 0.0, 0.8]
    merge_cell(path, {"T_base_cam": T}, "handeye", {"translation_mm": 0.2}, "cellpose6d calibrate handeye y")
    data = yaml.safe_load(path.read_text())
    assert set(data["calibration"]) == {"date", "rms_px", "residuals", "command"}
    assert data["calibration"]["command"] == {"intrinsics": "cellpose6d calibrate intrinsics x",
                                              "handeye": "cellpose6d calibrate handeye y"}
    assert np.allclose(Cell.from_yaml(path).T_base_cam, T)
    before = path.read_text()
    K2 = replace(K, fx=610.0)
    with pytest.raises(ConfigError, match="--force"):
        merge_cell(path, {"camera": camera_dict(K2)}, "intrinsics", {}, "c")
    assert path.read_text() == before  # nothing written
    merge_cell(path, {"camera": camera_dict(K)}, "intrinsics", {}, "c")  # same value: no force needed
    merge_cell(path, {"camera": camera_dict(K2)}, "intrinsics", {}, "c", force=True)
    cell = Cell.from_yaml(path)
    assert cell.intrinsics.fx == 610.0 and np.allclose(cell.T_base_cam, T)  # other keys kept


def test_cell_eye_in_hand_pose(tmp_path):
    T_tcp_cam = np.eye(4)
    T_tcp_cam[:3, 3] = [0.0, 0.05, 0.1]
    K = CameraIntrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    path = tmp_path / "eih.yaml"
    merge_cell(path, {"camera": camera_dict(K), "T_tcp_cam": T_tcp_cam}, "handeye", {}, "c")
    cell = Cell.from_yaml(path)
    T_base_tcp = np.eye(4)
    T_base_tcp[:3, :3] = RZ90
    T_base_tcp[:3, 3] = [0.5, 0.0, 0.6]
    # camera origin: tool origin + R_base_tcp @ (0, 0.05, 0.1) = (0.5 - 0.05, 0, 0.7)
    assert np.allclose(cell.T_base_cam_at(T_base_tcp)[:3, 3], [0.45, 0.0, 0.7])
    assert "T_tcp_cam" in cell.to_dict()


def test_example_calibrated_cell_file():
    from pathlib import Path

    from cellpose6d.calibrate.simulate import default_camera, default_handeye

    cell = Cell.from_yaml(Path(__file__).resolve().parents[1] / "calibration" / "simulated_cell.yaml")
    K, Kt = cell.intrinsics, default_camera()
    assert len(K.dist) == 5 and abs(K.fx / Kt.fx - 1) < 0.002 and abs(K.cx / Kt.cx - 1) < 0.002
    T = np.linalg.inv(default_handeye(False)[0]) @ cell.T_base_cam
    assert np.linalg.norm(T[:3, 3]) < 5e-4 and np.degrees(np.arccos((np.trace(T[:3, :3]) - 1) / 2)) < 0.05
