"""Hand-eye calibration: every OpenCV method, compared by their residuals, the best chosen.

Inputs per view ``i`` (4x4, metres): the robot's ``T_base_tcp_i`` and the board pose
``T_cam_board_i`` (PnP with the calibrated intrinsics).

* eye-in-hand (camera on the tool): unknown ``X = T_tcp_cam``, board fixed in the base
  (``Y = T_base_board``): ``T_base_tcp_i @ X @ T_cam_board_i = Y`` for all i.
* eye-to-hand (camera fixed): unknown ``X = T_base_cam``, board on the tool
  (``Y = T_tcp_board``): ``inv(T_base_tcp_i) @ X @ T_cam_board_i = Y``.

Both are ``A_i X B_i = Y`` with ``A_i`` = ``T_base_tcp_i`` or its inverse, so one code path
serves both. Candidates: ``cv2.calibrateHandEye`` (Tsai, Park, Horaud, Andreff, Daniilidis;
``Y`` then the rotation-averaged ``A_i X B_i``) and ``cv2.calibrateRobotWorldHandEye``
(Shah, Li; ``X`` and ``Y`` jointly). Each candidate is scored by the RMS reprojection error
(px) of the board corners at the pose it predicts, ``inv(A_i X) Y``, against the detected
corners. The best is then refined to the maximum-likelihood solution (``ml-refined``):
corner reprojection error plus the robot's repeatability as a prior on each view's actual
tool pose (the poses the robot reports are off by that much). The candidate with the lowest
reprojection RMS is chosen. Views whose residual stands out are rejected and the solve
repeated. Optionally (``refine_intrinsics``) the maximum-likelihood step frees the camera
too: the robot poses then tie all views together, which fixes focal length and principal
point better than the board views alone, and the hand-eye error caused by the intrinsics'
error shrinks with it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError, UnitsError
from ..types import CameraIntrinsics
from .boards import Detection

HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS = {"robot-world-shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
                       "robot-world-li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
MIN_POSES = 5
# A calibrated arm and camera agree to well under these; larger residuals of the best
# solution mean the robot poses are in other units or another rotation convention.
PLAUSIBLE_TRANS_MM = 25.0
PLAUSIBLE_ROT_DEG = 2.0


@dataclass
class HandEyeCandidate:
    """One method's solution and residuals: ``rot_deg`` / ``trans_mm`` RMS over views of the
    difference between predicted and PnP board poses, ``reproj_px`` RMS corner error."""

    method: str
    X: np.ndarray
    Y: np.ndarray
    rot_deg: float
    trans_mm: float
    reproj_px: float


@dataclass
class HandEyeResult:
    """The chosen solution. ``T`` is ``T_tcp_cam`` (eye-in-hand) or ``T_base_cam`` (eye-to-hand);
    ``T_board`` is ``T_base_board`` or ``T_tcp_board``; per-view residuals of the chosen
    solution; ``rejected`` views left out as outliers."""

    eye_in_hand: bool
    T: np.ndarray
    T_board: np.ndarray
    method: str
    candidates: list[HandEyeCandidate]
    per_view: dict[str, dict[str, float]]
    rejected: list[str] = field(default_factory=list)
    intrinsics: CameraIntrinsics | None = None  # the jointly refined camera (refine_intrinsics)

    @property
    def best(self) -> HandEyeCandidate:
        return next(c for c in self.candidates if c.method == self.method)

    @property
    def key(self) -> str:
        return "T_tcp_cam" if self.eye_in_hand else "T_base_cam"

    def summary(self) -> dict:
        b = self.best
        return {"setup": "eye-in-hand" if self.eye_in_hand else "eye-to-hand", "method": self.method,
                "rotation_deg": round(b.rot_deg, 5), "translation_mm": round(b.trans_mm, 4),
                "reprojection_px": round(b.reproj_px, 4), "views_used": len(self.per_view),
                "views_rejected": self.rejected,
                "methods": {c.method: {"rotation_deg": round(c.rot_deg, 5), "translation_mm": round(c.trans_mm, 4),
                                       "reprojection_px": round(c.reproj_px, 4)} for c in self.candidates}}


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def rotation_mean(Rs: list[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotation matrices (SVD projection of their sum)."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def _fixed_from_X(A: list[np.ndarray], B: list[np.ndarray], X: np.ndarray) -> np.ndarray:
    Ys = [a @ X @ b for a, b in zip(A, B)]
    return _pose(rotation_mean([y[:3, :3] for y in Ys]), np.mean([y[:3, 3] for y in Ys], axis=0))


def pose_residuals(A: list[np.ndarray], B: list[np.ndarray], X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-view rotation (deg) and translation (mm) difference between the predicted board
    pose ``inv(A_i X) Y`` and the measured ``B_i``."""
    rot, tr = [], []
    for a, b in zip(A, B):
        P = _inv(a @ X) @ Y
        D = _inv(P) @ b
        rot.append(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
        tr.append(1000 * np.linalg.norm(P[:3, 3] - b[:3, 3]))
    return np.array(rot), np.array(tr)


def reprojection_residuals(A: list[np.ndarray], dets: list[Detection], X: np.ndarray, Y: np.ndarray,
                           K: CameraIntrinsics) -> np.ndarray:
    """Per-view RMS (px) of the corners projected at the predicted board pose vs detected."""
    dist = np.zeros(5) if K.dist is None else np.asarray(K.dist)
    out = []
    for a, d in zip(A, dets):
        P = _inv(a @ X) @ Y
        uv, _ = cv2.projectPoints(d.object_points, cv2.Rodrigues(P[:3, :3])[0], P[:3, 3], K.K, dist)
        out.append(np.sqrt(np.mean(np.sum((uv.reshape(-1, 2) - d.image_points) ** 2, axis=1))))
    return np.array(out)


def _closed_form(A: list[np.ndarray], B: list[np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{method: (X, Y)} of OpenCV's solvers for A_i X B_i = Y."""
    out = {}
    # calibrateHandEye solves  G_i X C_i = const  with G = gripper2base, C = target2cam.
    RA = [a[:3, :3] for a in A]
    tA = [a[:3, 3] for a in A]
    RB = [b[:3, :3] for b in B]
    tB = [b[:3, 3] for b in B]
    for name, flag in HAND_EYE_METHODS.items():
        try:
            R, t = cv2.calibrateHandEye(RA, tA, RB, tB, method=flag)
        except cv2.error:
            continue
        X = _pose(R, t)
        if np.all(np.isfinite(X)):
            out[name] = (X, _fixed_from_X(A, B, X))
    # calibrateRobotWorldHandEye solves  W_i = Z G_i V  (W = world2cam, G = base2gripper).
    # inv(B_i) = inv(Y) A_i X fits with W_i = inv(B_i), G_i = A_i; its two outputs are then
    # inv(X) ("base2world") and inv(Y) ("gripper2cam").
    Bi = [_inv(b) for b in B]
    for name, flag in ROBOT_WORLD_METHODS.items():
        try:
            R_1, t_1, R_2, t_2 = cv2.calibrateRobotWorldHandEye(
                [b[:3, :3] for b in Bi], [b[:3, 3].reshape(3, 1) for b in Bi], RA,
                [t.reshape(3, 1) for t in tA], method=flag)
        except cv2.error:
            continue
        X, Y = _inv(_pose(R_1, t_1)), _inv(_pose(R_2, t_2))
        if np.all(np.isfinite(X)) and np.all(np.isfinite(Y)):
            out[name] = (X, Y)
    return out


def _refine_ml(T_base_tcp: list[np.ndarray], dets: list[Detection], K: CameraIntrinsics, eye_in_hand: bool,
               X: np.ndarray, Y: np.ndarray, sigma_px: float, sigma_rot: float, sigma_trans: float,
               with_intrinsics: bool = False) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
    """Maximum-likelihood X, Y: the corners' reprojection error (noise ``sigma_px``) with each
    view's actual tool pose ``T_base_tcp_i @ exp(d_i)`` free within the robot's repeatability
    (``sigma_rot`` rad, ``sigma_trans`` m, Gaussian priors on ``d_i``); ``with_intrinsics``
    also frees fx, fy, cx, cy and the distortion (the robot poses then tie the views together,
    which pins the camera better than the views alone). Sparse Jacobian: each view's residuals
    depend on the shared parameters and its own d_i. Returns (X, Y, camera)."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    dist0 = np.zeros(5) if K.dist is None else np.asarray(K.dist, dtype=np.float64)
    nk = 4 + len(dist0) if with_intrinsics else 0
    n = len(dets)

    def pose6(p):
        return _pose(cv2.Rodrigues(np.asarray(p[:3], dtype=np.float64))[0], p[3:6])

    def camera(p):
        if not with_intrinsics:
            return K.K, dist0
        return np.array([[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]]), p[4:nk]

    def fun(p):
        Km, dist = camera(p)
        Xp, Yp = pose6(p[nk:nk + 6]), pose6(p[nk + 6:nk + 12])
        res = []
        for i, (T, d) in enumerate(zip(T_base_tcp, dets)):
            dl = p[nk + 12 + 6 * i:nk + 18 + 6 * i]
            Ta = T @ pose6(dl)
            P = _inv((Ta if eye_in_hand else _inv(Ta)) @ Xp) @ Yp
            uv, _ = cv2.projectPoints(d.object_points, cv2.Rodrigues(P[:3, :3])[0], P[:3, 3], Km, dist)
            res += [(uv.reshape(-1, 2) - d.image_points).ravel() / sigma_px, dl[:3] / sigma_rot, dl[3:] / sigma_trans]
        return np.concatenate(res)

    shared = nk + 12
    sizes = np.cumsum([0] + [2 * len(d.ids) + 6 for d in dets])
    S = lil_matrix((int(sizes[-1]), shared + 6 * n), dtype=np.int8)
    S[:, :shared] = 1
    for i in range(n):
        S[int(sizes[i]):int(sizes[i + 1]), shared + 6 * i:shared + 6 * i + 6] = 1
    r6 = lambda T: np.concatenate([cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]])  # noqa: E731
    k0 = [K.fx, K.fy, K.cx, K.cy, *dist0] if with_intrinsics else []
    p0 = np.concatenate([k0, r6(X), r6(Y), np.zeros(6 * n)])
    sol = least_squares(fun, p0, jac_sparsity=S, method="trf", x_scale="jac", xtol=1e-8, ftol=1e-8, max_nfev=100)
    p = sol.x
    K_out = K if not with_intrinsics else CameraIntrinsics.from_K(camera(p)[0], K.width, K.height, p[4:nk])
    return pose6(p[nk:nk + 6]), pose6(p[nk + 6:nk + 12]), K_out


def pnp_rms_px(T_cam_board: dict[str, np.ndarray], detections: dict[str, Detection], K: CameraIntrinsics) -> float:
    """RMS (px) of the corners against their own view's PnP pose: the corner noise level."""
    dist = np.zeros(5) if K.dist is None else np.asarray(K.dist)
    sq = []
    for n, T in T_cam_board.items():
        d = detections[n]
        uv, _ = cv2.projectPoints(d.object_points, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K.K, dist)
        sq.append(np.sum((uv.reshape(-1, 2) - d.image_points) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(sq))))


def solve_handeye(T_base_tcp: dict[str, np.ndarray], T_cam_board: dict[str, np.ndarray],
                  detections: dict[str, Detection], K: CameraIntrinsics, eye_in_hand: bool,
                  outlier_factor: float = 3.0, outlier_min_px: float = 1.0, refine: bool = True,
                  robot_trans_sigma_m: float = 1e-4, robot_rot_sigma_deg: float = 0.02,
                  refine_intrinsics: bool = False) -> HandEyeResult:
    """Solve the hand-eye transform from views present in all three dicts (keyed by image name).

    ``robot_*_sigma``: the robot's pose repeatability, used by the maximum-likelihood
    refinement (``ml-refined``) together with the corners' PnP residual as their noise.
    ``refine_intrinsics``: refine the camera jointly (``ml-refined+intrinsics``, chosen; the
    refined camera is ``result.intrinsics``).

    Raises InputError with fewer than ``MIN_POSES`` views or too little rotation between
    poses, UnitsError when even the best solution's residual is implausible (robot poses in
    other units or another rotation convention than declared).
    """
    names = [n for n in T_cam_board if n in T_base_tcp and n in detections]
    if len(names) < MIN_POSES:
        raise InputError(f"{len(names)} views have both a robot pose and a board pose; expected at least {MIN_POSES}")
    rots = [T_base_tcp[n][:3, :3] for n in names]
    spread = max(np.degrees(np.arccos(np.clip((np.trace(r.T @ rots[0]) - 1) / 2, -1, 1))) for r in rots)
    if spread < 5.0:
        raise InputError(f"robot orientations differ by at most {spread:.1f} deg; hand-eye needs rotations about "
                         "at least two axes (expected 15-40 deg between poses)")
    rejected: list[str] = []
    for it in range(3):
        kept = [n for n in names if n not in rejected]
        A = [T_base_tcp[n] if eye_in_hand else _inv(T_base_tcp[n]) for n in kept]
        B = [T_cam_board[n] for n in kept]
        dets = [detections[n] for n in kept]
        cands = []
        for m, (X, Y) in _closed_form(A, B).items():
            r, t = pose_residuals(A, B, X, Y)
            e = reprojection_residuals(A, dets, X, Y, K)
            cands.append(HandEyeCandidate(m, X, Y, _rms(r), _rms(t), _rms(e)))
        if not cands:
            raise InputError("no hand-eye method converged; check that the robot poses belong to the images")
        best = min(cands, key=lambda c: c.reproj_px)
        per = reprojection_residuals(A, dets, best.X, best.Y, K)
        med = float(np.median(per))
        bad = [n for n, e in zip(kept, per) if e > outlier_factor * med and e > outlier_min_px]
        if not bad or len(kept) - len(bad) < MIN_POSES or it == 2:
            break
        rejected += bad
    if best.trans_mm > PLAUSIBLE_TRANS_MM or best.rot_deg > PLAUSIBLE_ROT_DEG:
        raise UnitsError(
            f"best hand-eye solution ({best.method}) leaves residuals of {best.trans_mm:.1f} mm / {best.rot_deg:.2f} deg "
            f"(a calibrated robot and camera agree within {PLAUSIBLE_TRANS_MM:g} mm / {PLAUSIBLE_ROT_DEG:g} deg): "
            "the robot poses' --units (mm vs m) or --rotation/--angles convention does not match the file, "
            "or the --eye-in-hand/--eye-to-hand setup is wrong")
    if refine:
        sigma_px = max(0.02, pnp_rms_px({n: T_cam_board[n] for n in kept}, detections, K))
        X, Y, K_ml = _refine_ml([T_base_tcp[n] for n in kept], dets, K, eye_in_hand, best.X, best.Y, sigma_px,
                                float(np.deg2rad(robot_rot_sigma_deg)), robot_trans_sigma_m, refine_intrinsics)
        if refine_intrinsics:  # residuals against board poses and corners under the refined camera
            Bd = board_poses({n: detections[n] for n in kept}, K_ml)
            B = [Bd[n] for n in kept]
            K = K_ml
        r, t = pose_residuals(A, B, X, Y)
        e = reprojection_residuals(A, dets, X, Y, K)
        cands.append(HandEyeCandidate("ml-refined+intrinsics" if refine_intrinsics else "ml-refined",
                                      X, Y, _rms(r), _rms(t), _rms(e)))
        # the joint estimate is the one consistent with the camera it writes
        best = cands[-1] if refine_intrinsics else min(cands, key=lambda c: c.reproj_px)
    r, t = pose_residuals(A, B, best.X, best.Y)
    per = reprojection_residuals(A, dets, best.X, best.Y, K)
    per_view = {n: {"rotation_deg": float(a), "translation_mm": float(b), "reprojection_px": float(c)}
                for n, a, b, c in zip(kept, r, t, per)}
    return HandEyeResult(eye_in_hand, best.X, best.Y, best.method, cands, per_view, rejected,
                         K if refine_intrinsics else None)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def board_poses(detections: dict[str, Detection], K: CameraIntrinsics) -> dict[str, np.ndarray]:
    """``T_cam_board`` (4x4, m) per view by PnP (iterative LM) with the calibrated intrinsics."""
    dist = np.zeros(5) if K.dist is None else np.asarray(K.dist)
    out = {}
    for n, d in detections.items():
        ok, rv, tv = cv2.solvePnP(d.object_points, d.image_points, K.K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if ok:
            out[n] = _pose(cv2.Rodrigues(rv)[0], tv)
    return out
