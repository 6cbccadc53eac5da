"""Simulated calibration data: a board rendered at known poses through a known distorted
camera (blur + noise), and robot poses with a known hand-eye transform.

Rendering is exact geometry, not a re-projection of detected corners: every (super-sampled)
pixel of the *distorted* image is undistorted to its ray (``cv2.undistortPoints`` iterated to
convergence), the ray is intersected with the board plane and the printed board texture
is sampled there; the super-sampled image is blurred (Gaussian lens blur, ``blur_px``) and
box-averaged to pixels (their light integration), then grey-level noise (``noise``) is added. Deterministic for
a seed.

Hand-eye setups (poses ``T_a_b``, metres):

* eye-to-hand: camera fixed in the base frame (``T_base_cam``), board held by the tool
  (``T_tcp_board``): ``T_cam_board_i = inv(T_base_cam) @ T_base_tcp_i @ T_tcp_board``.
* eye-in-hand: camera on the tool (``T_tcp_cam``), board fixed (``T_base_board``):
  ``T_cam_board_i = inv(T_tcp_cam) @ inv(T_base_tcp_i) @ T_base_board``.

The robot reports ``T_base_tcp`` with a repeatability error (``robot_trans_sigma_m``,
``robot_rot_sigma_rad``; defaults 0.1 mm / 0.02 deg): the images show the actual pose, the
pose file holds the reported one.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.rotations import axis_angle_to_matrix
from ..types import CameraIntrinsics
from .boards import BoardSpec, board_texture, parse_board
from .robot_poses import write_csv


def distorted_rays(K: CameraIntrinsics, supersample: int = 1) -> np.ndarray:
    """(H*s, W*s, 2) float64 normalised undistorted coordinates (x/z, y/z) of the ray seen by
    each (sub)pixel centre of the distorted image (pixel (u, v) centre at integer u, v)."""
    s = int(supersample)
    off = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(K.width)[:, None] + off[None, :]).ravel()
    vs = (np.arange(K.height)[:, None] + off[None, :]).ravel()
    uu, vv = np.meshgrid(us, vs)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    dist = np.zeros(5) if K.dist is None else np.asarray(K.dist, dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    n = cv2.undistortPoints(pts, K.K, dist, None, np.eye(3), np.eye(3), crit)
    return n.reshape(len(vs), len(us), 2)


class BoardRenderer:
    """Renders one board through one camera. ``px_per_square``: texture resolution;
    ``supersample``: sub-pixels per pixel side; ``paper_margin``: white margin around the
    squares in squares; ``background``: grey level beyond the paper."""

    def __init__(self, spec: BoardSpec | str, K: CameraIntrinsics, supersample: int = 3,
                 px_per_square: int = 160, paper_margin: float = 0.7, background: int = 70) -> None:
        self.spec = parse_board(spec) if isinstance(spec, str) else spec
        self.K = K
        self.s = int(supersample)
        self.pps = int(px_per_square)
        m = int(round(paper_margin * self.pps))
        self.margin = m
        self.texture = cv2.copyMakeBorder(board_texture(self.spec, self.pps), m, m, m, m,
                                          cv2.BORDER_CONSTANT, value=255).astype(np.float32)
        self.background = float(background)
        n = distorted_rays(K, self.s)
        self._nx, self._ny = n[..., 0].astype(np.float64), n[..., 1].astype(np.float64)

    def render(self, T_cam_board: np.ndarray, blur_px: float = 0.7, noise: float = 2.0,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """(H, W) uint8 image of the board at ``T_cam_board`` (4x4, metres)."""
        T = np.asarray(T_cam_board, dtype=np.float64)
        H = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])  # board plane (X, Y, 1) -> ray
        Hi = np.linalg.inv(H)
        q0 = Hi[0, 0] * self._nx + Hi[0, 1] * self._ny + Hi[0, 2]
        q1 = Hi[1, 0] * self._nx + Hi[1, 1] * self._ny + Hi[1, 2]
        q2 = Hi[2, 0] * self._nx + Hi[2, 1] * self._ny + Hi[2, 2]
        front = q2 > 0  # plane point in front of the camera
        scale = self.pps / self.spec.square
        with np.errstate(divide="ignore", invalid="ignore"):
            mapx = np.where(front, q0 / q2 * scale - 0.5 + self.margin, -1e6).astype(np.float32)
            mapy = np.where(front, q1 / q2 * scale - 0.5 + self.margin, -1e6).astype(np.float32)
        hi = cv2.remap(self.texture, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=self.background)
        if blur_px > 0:  # lens blur acts before the pixels integrate the light
            hi = cv2.GaussianBlur(hi, (0, 0), blur_px * self.s)
        img = cv2.resize(hi, (self.K.width, self.K.height), interpolation=cv2.INTER_AREA) if self.s > 1 else hi
        if noise > 0:
            rng = np.random.default_rng(0) if rng is None else rng
            img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def project_corners(self, T_cam_board: np.ndarray) -> np.ndarray:
        """(n_corners, 2) true distorted pixel positions of the board's inner corners."""
        T = np.asarray(T_cam_board, dtype=np.float64)
        dist = np.zeros(5) if self.K.dist is None else np.asarray(self.K.dist)
        uv, _ = cv2.projectPoints(self.spec.corner_points(), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], self.K.K, dist)
        return uv.reshape(-1, 2)


def plane_depth(K: CameraIntrinsics, T_cam_board: np.ndarray) -> np.ndarray:
    """(H, W) float32 camera-frame z (m) of the board plane seen by each pixel of the
    (distorted) camera ``K``; 0 where the plane is behind the camera."""
    n = distorted_rays(K, 1)
    T = np.asarray(T_cam_board, dtype=np.float64)
    r3, t = T[:3, 2], T[:3, 3]
    den = r3[0] * n[..., 0] + r3[1] * n[..., 1] + r3[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = float(r3 @ t) / den
    return np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)


def sample_board_views(n: int, K: CameraIntrinsics, spec: BoardSpec, rng: np.random.Generator,
                       distance: tuple[float, float] | None = None, max_tilt_deg: float = 40.0) -> list[np.ndarray]:
    """``n`` board poses ``T_cam_board`` spread over the image (board centres on a jittered
    grid), at distances where the board fills 35-60 % of the image width, tilted up to
    ``max_tilt_deg`` about a random in-plane axis and turned up to 25 deg in plane."""
    bw, bh = spec.size_m
    if distance is None:
        z_fill = K.fx * bw / K.width  # distance at which the board spans the full image width
        distance = (z_fill / 0.6, z_fill / 0.35)
    g = int(np.ceil(np.sqrt(n)))
    cells = [(i, j) for j in range(g) for i in range(g)]
    order = rng.permutation(len(cells))[:n]
    out = []
    for k in order:
        i, j = cells[k]
        fu = (i + 0.5 + rng.uniform(-0.3, 0.3)) / g
        fv = (j + 0.5 + rng.uniform(-0.3, 0.3)) / g
        z = rng.uniform(*distance)
        u, v = 0.12 * K.width + 0.76 * K.width * fu, 0.12 * K.height + 0.76 * K.height * fv
        centre = np.array([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
        a = rng.uniform(0, 2 * np.pi)
        tilt = np.deg2rad(rng.uniform(0.35, 1.0) * max_tilt_deg)
        R = axis_angle_to_matrix(np.array([np.cos(a), np.sin(a), 0.0]) * tilt) @ \
            axis_angle_to_matrix(np.array([0, 0, 1.0]) * np.deg2rad(rng.uniform(-25, 25)))
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ np.array([bw / 2, bh / 2, 0.0])
        out.append(T)
    return out


def _random_pose_noise(rng: np.random.Generator, rot_sigma: float, trans_sigma: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(rng.normal(0.0, rot_sigma, 3))
    T[:3, 3] = rng.normal(0.0, trans_sigma, 3)
    return T


@dataclass
class SimulatedCalibration:
    """Truth and data of one simulated calibration session. Poses 4x4 metres."""

    K: CameraIntrinsics
    spec: BoardSpec
    images: list[np.ndarray]
    names: list[str]
    T_cam_board: list[np.ndarray]
    T_base_tcp_reported: list[np.ndarray]
    T_base_tcp_actual: list[np.ndarray]
    eye_in_hand: bool
    T_handeye: np.ndarray  # T_tcp_cam (eye-in-hand) or T_base_cam (eye-to-hand)
    T_fixed_board: np.ndarray  # T_base_board (eye-in-hand) or T_tcp_board (eye-to-hand)
    extras: dict = field(default_factory=dict)

    def write(self, out_dir: str | Path) -> Path:
        """Images (PNG), the reported T_base_tcp as ``robot_poses.json`` (metres, 4x4) and
        ``robot_poses.csv`` (mm, quaternions), and ``truth.json``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for name, img in zip(self.names, self.images):
            cv2.imwrite(str(out / name), img)
        poses = {"units": "m", "poses": [{"image": n, "T_base_tcp": T.tolist()}
                                         for n, T in zip(self.names, self.T_base_tcp_reported)]}
        (out / "robot_poses.json").write_text(json.dumps(poses, indent=1))
        write_csv(out / "robot_poses.csv", dict(zip(self.names, self.T_base_tcp_reported)), units="mm")
        truth = {"board": str(self.spec), "K": self.K.K.tolist(), "dist": list(self.K.dist or []),
                 "width": self.K.width, "height": self.K.height,
                 "setup": "eye-in-hand" if self.eye_in_hand else "eye-to-hand",
                 ("T_tcp_cam" if self.eye_in_hand else "T_base_cam"): self.T_handeye.tolist(),
                 ("T_base_board" if self.eye_in_hand else "T_tcp_board"): self.T_fixed_board.tolist(),
                 "T_cam_board": {n: T.tolist() for n, T in zip(self.names, self.T_cam_board)}}
        (out / "truth.json").write_text(json.dumps(truth, indent=1))
        return out


def default_camera(width: int = 1280, height: int = 960) -> CameraIntrinsics:
    """A distorted lens of about 60 deg horizontal field of view (barrel distortion)."""
    sx, sy = width / 1280.0, height / 960.0
    return CameraIntrinsics(1108.5 * sx, 1109.3 * sy, 641.2 * sx, 478.6 * sy, width, height,
                            dist=(-0.118, 0.082, 0.0006, -0.0004, -0.021))


def default_handeye(eye_in_hand: bool) -> tuple[np.ndarray, np.ndarray]:
    """The simulated cell's truth (4x4, m): (T_tcp_cam, T_base_board) for eye-in-hand, else
    (T_base_cam, T_tcp_board)."""
    X, Y = np.eye(4), np.eye(4)
    if eye_in_hand:
        X[:3, :3] = axis_angle_to_matrix(np.deg2rad([3.0, -2.0, 90.0]))
        X[:3, 3] = [0.08, 0.01, 0.05]
        Y[:3, 3] = [0.6, 0.0, 0.0]
    else:
        X[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ axis_angle_to_matrix(np.deg2rad([10.0, 2.0, 1.0]))
        X[:3, 3] = [0.6, 0.02, 0.8]
        Y[:3, :3] = axis_angle_to_matrix(np.deg2rad([180.0, 0.0, 0.0]))
        Y[:3, 3] = [-0.12, 0.09, 0.05]
    return X, Y


def simulate_calibration(spec: BoardSpec | str = "charuco:8x6:30:22:DICT_5X5_100",
                         K: CameraIntrinsics | None = None, n_views: int = 15, eye_in_hand: bool = False,
                         seed: int = 0, blur_px: float = 0.7, noise: float = 2.0,
                         robot_trans_sigma_m: float = 1e-4, robot_rot_sigma_rad: float = float(np.deg2rad(0.02)),
                         supersample: int = 3, T_handeye: np.ndarray | None = None,
                         T_fixed_board: np.ndarray | None = None, progress: bool = False,
                         renderer: BoardRenderer | None = None) -> SimulatedCalibration:
    """Render ``n_views`` board images and the robot poses that put the board there.

    Default hand-eye truth: eye-to-hand, camera 0.8 m above the base x = 0.6 m looking down
    (tilted 10 deg); board 5 cm in front of the TCP flange. Eye-in-hand: camera 8 cm off the
    tool axis looking along it; board on the table at x = 0.6 m. ``renderer``: a BoardRenderer
    of this board and camera to reuse across data sets.
    """
    spec = parse_board(spec) if isinstance(spec, str) else spec
    K = default_camera() if K is None else K
    if n_views < 1:
        raise InputError(f"n_views must be >= 1, got {n_views}")
    rng = np.random.default_rng(seed)
    views = sample_board_views(n_views, K, spec, rng)
    if T_handeye is None or T_fixed_board is None:
        X, Y = default_handeye(eye_in_hand)
        T_handeye = X if T_handeye is None else T_handeye
        T_fixed_board = Y if T_fixed_board is None else T_fixed_board
    inv = np.linalg.inv
    if eye_in_hand:  # T_base_board = T_base_tcp T_tcp_cam T_cam_board
        actual = [T_fixed_board @ inv(Tcb) @ inv(T_handeye) for Tcb in views]
    else:  # T_base_cam T_cam_board = T_base_tcp T_tcp_board
        actual = [T_handeye @ Tcb @ inv(T_fixed_board) for Tcb in views]
    reported = [T @ _random_pose_noise(rng, robot_rot_sigma_rad, robot_trans_sigma_m) for T in actual]
    if renderer is None or renderer.K != K or renderer.spec != spec:  # reuse: its ray table costs seconds
        renderer = BoardRenderer(spec, K, supersample=supersample)
    it = range(n_views)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="render board views", unit="img")
    images = [renderer.render(views[i], blur_px, noise, rng) for i in it]
    names = [f"img_{i:02d}.png" for i in range(n_views)]
    return SimulatedCalibration(K, spec, images, names, views, reported, actual, eye_in_hand,
                                T_handeye, T_fixed_board)


def simulate_rgbd(spec: BoardSpec | str, K_color: CameraIntrinsics, seed: int = 0, depth_scale_error: float = 1.0,
                  depth_noise_m: float = 0.001) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics, np.ndarray]:
    """An RGB-D pair of one board view: the colour image, a uint16 depth image (mm) of a
    separate 640x480 depth camera 25 mm beside the colour camera, that camera's intrinsics and
    ``T_color_depth`` (4x4, m). ``depth_scale_error`` multiplies the depth (1.0 = correct)."""
    spec = parse_board(spec) if isinstance(spec, str) else spec
    rng = np.random.default_rng(seed)
    Kd = CameraIntrinsics(575.0, 575.0, 319.5, 239.5, 640, 480)
    T_cd = np.eye(4)
    T_cd[:3, :3] = axis_angle_to_matrix(np.deg2rad([0.4, -0.3, 0.2]))
    T_cd[:3, 3] = [0.025, 0.001, -0.002]
    T_cb = sample_board_views(1, K_color, spec, rng, max_tilt_deg=20.0)[0]
    color = BoardRenderer(spec, K_color, supersample=2).render(T_cb, rng=rng)
    z = plane_depth(Kd, np.linalg.inv(T_cd) @ T_cb)
    z = np.where(z < 3.0, z * depth_scale_error + rng.normal(0.0, depth_noise_m, z.shape), 0.0)
    depth_mm = np.clip(np.rint(z * 1000.0), 0, 65535).astype(np.uint16)
    return color, depth_mm, Kd, T_cd


def render_depth_distorted(meshes: list, T_cam_obj: list[np.ndarray], K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) float32 camera z in metres (0 = no hit) and ids (H, W) int32 (index into
    ``meshes``, -1 = background) of trimesh meshes at poses ``T_cam_obj`` seen through the
    distorted camera ``K``: one ray per pixel along its undistorted direction (z = 1, so the
    hit distance is the depth)."""
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    gids = []
    for m, T in zip(meshes, T_cam_obj):
        v = np.asarray(m.vertices) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        gids.append(int(scene.add_triangles(o3c.Tensor(v.astype(np.float32)),
                                            o3c.Tensor(np.asarray(m.faces, dtype=np.uint32)))))
    n = distorted_rays(K, 1)
    rays = np.zeros((K.height, K.width, 6), np.float32)
    rays[..., 3:5] = n
    rays[..., 5] = 1.0
    ans = scene.cast_rays(o3c.Tensor(rays), nthreads=1)  # one thread: bitwise-deterministic
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    lut = np.full(max(gids) + 1, -1, dtype=np.int32)
    lut[gids] = np.arange(len(gids))
    ids = np.where(hit, lut[np.where(hit, ans["geometry_ids"].numpy(), gids[0])], -1)
    return np.where(hit, t, 0.0).astype(np.float32), ids.astype(np.int32)
