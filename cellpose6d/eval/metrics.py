"""Pose-error functions and recall / AUC aggregation (LineMOD, YCB-Video and BOP conventions).

Units: poses as ``R`` (3, 3) and ``t`` (3,) metres mapping model (object-frame) points to the
camera frame; model points ``pts`` (N, 3) metres; errors in metres, degrees or pixels as
named. Every error function is pure and works on one pose pair (bop_toolkit ``pose_error``
style); aggregation functions take arrays of errors where a missing estimate is ``inf``
(or NaN) and counts as a failure.

Conventions:
  * ADD: mean distance of corresponding model points (Hinterstoisser et al. 2012).
  * ADD-S: for each GT-posed point the nearest estimate-posed point, mean distance
    (as bop_toolkit ``adi``); ADD-S <= ADD always.
  * Recall at k * diameter: strict ``error < k * d`` (bop_toolkit ``match_poses``).
  * AUC (YCB-Video / PoseCNN): area under accuracy(threshold) for thresholds 0..max_m
    (0.1 m), normalised by max_m to [0, 1]. ``auc(..., convention="vocap")`` (default)
    reproduces PoseCNN's ``VOCap`` (YCB_Video_toolbox) exactly: the curve is sampled at
    the sorted errors and integrated as a right-continuous step, which overestimates the
    exact integral by ``max counted error / (n * max_m)`` < 1 / n (errors >= max_m are not
    counted; PoseCNN keeps errors exactly equal to max_m, a measure-zero difference). ``convention="exact"``
    integrates the empirical curve exactly: ``mean(max(0, 1 - e / max_m))``.
  * BOP 2019+ (bop_toolkit ``eval_bop19_pose``): MSSD thresholds 0.05..0.5 x diameter, MSPD
    5..50 x (w / 640) px, VSD delta 15 mm (5 mm for ITODD, ``vsd_delta_m``), tau 0.05..0.5 x
    diameter, correctness thresholds 0.05..0.5; errors over the model's vertices with
    continuous symmetries in ``BOP_N_CONTINUOUS`` steps; targets: GT instances with
    visib_fract >= ``BOP_VISIB_MIN``; AR = mean recall over the threshold grid; AR_BOP =
    mean(AR_VSD, AR_MSSD, AR_MSPD).
  * Repeated evaluation (many estimates of one object, e.g. the profiler): ``PreparedModel`` /
    ``PreparedGT`` cache the KD-tree and the GT-posed symmetric copies of the points and take
    symmetry minima by an exact branch and bound; same values as the one-shot functions (all
    points, all symmetries) up to floating-point rounding.

>>> import numpy as np
>>> pts = np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.05, 0]])
>>> I, z = np.eye(3), np.zeros(3)
>>> round(add(I, [0.0, 0.0, 0.01], I, z, pts), 6)
0.01
>>> auc([0.0, 0.05, 0.2], convention="exact")  # (1 + 0.5 + 0) / 3
0.5
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..geometry.rotations import geodesic_angle
from ..types import CameraIntrinsics

# ------------------------------------------------------------------ BOP 2019+ constants
VSD_DELTA_M = 0.015
VSD_DELTA_M_BY_DATASET = {"itodd": 0.005}                       # all other BOP datasets: 15 mm
BOP_VISIB_MIN = 0.1                                            # test_targets_bop19: visib_fract >= 0.1
VSD_TAUS = np.round(np.arange(0.05, 0.51, 0.05), 2)            # x diameter
VSD_THRESHOLDS = np.round(np.arange(0.05, 0.51, 0.05), 2)      # on the VSD error (unitless)
MSSD_THRESHOLDS = np.round(np.arange(0.05, 0.51, 0.05), 2)     # x diameter
MSPD_THRESHOLDS_PX = np.arange(5.0, 51.0, 5.0)                # x (image width / 640)
AUC_MAX_M = 0.1
# bop_toolkit discretises continuous symmetries with max_sym_disc_step = 0.01: ceil(pi / 0.01) steps.
# Pass symmetry_transforms(model, n_continuous=BOP_N_CONTINUOUS) to mssd/mspd for BOP's numbers
# (36 steps leave up to ~4 % of the diameter of discretisation error).
BOP_N_CONTINUOUS = 315
_SYM_CHUNK = 64




def vsd_delta_m(dataset: str) -> float:
    """BOP's VSD visibility tolerance (m) for a dataset name ("ycbv", "itodd", ...)."""
    return VSD_DELTA_M_BY_DATASET.get(str(dataset).lower(), VSD_DELTA_M)


# ------------------------------------------------------------------ input checks
def _Rt(R, t, what: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise InputError(f"{what}: expected R (3, 3) and t (3,) metres, got {R.shape} and {t.shape}")
    return R, t


def _pts(pts) -> np.ndarray:
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise InputError(f"pts: expected (N >= 1, 3) model points in metres, got {p.shape}")
    return p


def _K(K) -> np.ndarray:
    if isinstance(K, CameraIntrinsics):
        return K.K
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"K: expected CameraIntrinsics or a 3x3 matrix, got shape {K.shape}")
    return K


def _syms(syms) -> np.ndarray:
    if syms is None:
        return np.eye(4)[None]
    S = np.asarray(syms, dtype=np.float64)
    if S.ndim != 3 or S.shape[1:] != (4, 4) or len(S) == 0:
        raise InputError(f"syms: expected (S >= 1, 4, 4) object-frame symmetry transforms incl. identity, got {S.shape}")
    return S


def _xf(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return pts @ R.T + t


def _project(P: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) px (elementwise: no BLAS call on big stacks)."""
    z = P[..., 2]
    z = np.where(np.abs(z) < 1e-12, 1e-12, z)
    x, y = P[..., 0] / z, P[..., 1] / z
    out = np.empty(P.shape[:-1] + (2,))
    out[..., 0] = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    out[..., 1] = K[1, 0] * x + K[1, 1] * y + K[1, 2]
    return out


# ------------------------------------------------------------------ pose errors
def add(R_e, t_e, R_g, t_g, pts) -> float:
    """ADD (m): mean ``|(R_e p + t_e) - (R_g p + t_g)|`` over model points (N, 3)."""
    R_e, t_e = _Rt(R_e, t_e, "estimate")
    R_g, t_g = _Rt(R_g, t_g, "ground truth")
    p = _pts(pts)
    return float(np.linalg.norm(_xf(p, R_e, t_e) - _xf(p, R_g, t_g), axis=1).mean())


def adds(R_e, t_e, R_g, t_g, pts) -> float:
    """ADD-S (m): mean over GT-posed points of the distance to the nearest estimate-posed point."""
    R_e, t_e = _Rt(R_e, t_e, "estimate")
    R_g, t_g = _Rt(R_g, t_g, "ground truth")
    p = _pts(pts)
    d, _ = cKDTree(_xf(p, R_e, t_e)).query(_xf(p, R_g, t_g), k=1)
    return float(np.mean(d))


def add_or_adds(R_e, t_e, R_g, t_g, pts, symmetric: bool) -> float:
    """ADD(-S) (m): ADD-S for symmetric objects, ADD otherwise (LineMOD / YCB-V ADD(S))."""
    return adds(R_e, t_e, R_g, t_g, pts) if symmetric else add(R_e, t_e, R_g, t_g, pts)


def re(R_e, R_g) -> float:
    """Rotation error (degrees, [0, 180]): angle of ``R_e^T R_g``."""
    return float(np.degrees(geodesic_angle(np.asarray(R_e, float), np.asarray(R_g, float))))


def te(t_e, t_g) -> float:
    """Translation error (m): ``|t_e - t_g|``."""
    return float(np.linalg.norm(np.asarray(t_e, float).reshape(3) - np.asarray(t_g, float).reshape(3)))


def re_te(R_e, t_e, R_g, t_g) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres)."""
    R_e, t_e = _Rt(R_e, t_e, "estimate")
    R_g, t_g = _Rt(R_g, t_g, "ground truth")
    return re(R_e, R_g), te(t_e, t_g)


def within_deg_cm(rot_deg, trans_m, deg: float = 5.0, cm: float = 5.0) -> np.ndarray | bool:
    """n-degree-n-cm correctness (Shotton et al.): ``rot_deg < deg and trans_m < cm / 100``."""
    ok = (np.asarray(rot_deg, float) < deg) & (np.asarray(trans_m, float) < cm / 100.0)
    return bool(ok) if ok.ndim == 0 else ok


def proj_2d(R_e, t_e, R_g, t_g, pts, K, syms=None) -> float:
    """2D projection error (px): mean image distance of the projected model points
    (Brachmann et al. 2016; correct when < 5 px). With ``syms`` ((S, 4, 4) incl. identity)
    the minimum over symmetric GT poses is taken."""
    R_e, t_e = _Rt(R_e, t_e, "estimate")
    R_g, t_g = _Rt(R_g, t_g, "ground truth")
    pm = PreparedModel(pts, syms)
    return pm.gt(R_g, t_g, K).proj_2d(R_e, t_e)


def mssd(R_e, t_e, R_g, t_g, pts, syms=None) -> float:
    """BOP Maximum Symmetry-Aware Surface Distance (m):
    ``min_S max_p |(R_e p + t_e) - (R_g S p + t_g)|`` over symmetries (S, 4, 4) incl. identity."""
    R_e, t_e = _Rt(R_e, t_e, "estimate")
    R_g, t_g = _Rt(R_g, t_g, "ground truth")
    return PreparedModel(pts, syms).gt(R_g, t_g).mssd(R_e, t_e)


def mspd(R_e, t_e, R_g, t_g, pts, K, syms=None) -> float:
    """BOP Maximum Symmetry-Aware Projection Distance (px):
    ``min_S max_p |proj(R_e p + t_e) - proj(R_g S p + t_g)|``."""
    R_e, t_e = _Rt(R_e, t_e, "estimate")
    R_g, t_g = _Rt(R_g, t_g, "ground truth")
    return PreparedModel(pts, syms).gt(R_g, t_g, K).mspd(R_e, t_e)


# ------------------------------------------------------------------ repeated evaluation
# The functions above are one-shot. An evaluation loop (the profiler) scores many estimates of
# one object against one GT pose; PreparedModel / PreparedGT keep what does not depend on the
# estimate (KD-tree, symmetric copies of the points, their GT-posed 3D points and projections)
# and compute the symmetry minima with an exact branch and bound (see _min_sym_max_sq).
_BOUND_POINTS = 64
_BLOCKS = 32


def _sq(d: np.ndarray) -> np.ndarray:
    """Squared norms over the last axis (2 or 3), one fixed summation order: bounds computed
    on a subset of points are then exactly <= the full values in floating point."""
    out = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    if d.shape[-1] == 3:
        out += d[..., 2] * d[..., 2]
    return out


def _min_sym_max_sq(E: np.ndarray, G: np.ndarray, sub: np.ndarray | None) -> tuple[float, int]:
    """(``min_s max_n |G[s, n] - E[n]|^2``, the minimising s) for E (N, k), G (S, N, k), exactly.

    Branch and bound over s: ``max`` over the point subset ``sub`` is a lower bound of the max
    over all points, so symmetries are evaluated in full in increasing bound order until the
    next bound is no smaller than the best full value; the skipped ones cannot be smaller.
    The value equals the exhaustive minimum (same per-point arithmetic)."""
    S = len(G)
    best, arg = np.inf, 0
    if S == 1 or sub is None:
        for s0 in range(0, S, _SYM_CHUNK):  # chunks bound the (S, N, k) temporary
            v = _sq(G[s0:s0 + _SYM_CHUNK] - E[None]).max(axis=1)
            j = int(np.argmin(v))
            if v[j] < best:
                best, arg = float(v[j]), s0 + j
        return best, arg
    lb = _sq(G[:, sub] - E[sub][None]).max(axis=1)
    order = np.argsort(lb, kind="stable")
    for c0 in range(0, S, 4):
        idx = order[c0:c0 + 4]
        idx = idx[lb[idx] < best]
        if len(idx) == 0:
            break
        v = _sq(G[idx] - E[None]).max(axis=1)
        j = int(np.argmin(v))
        if v[j] < best:
            best, arg = float(v[j]), int(idx[j])
    return best, arg


class PreparedModel:
    """Estimate-independent data of one object model for repeated pose errors.

    pts: (N, 3) model points (m, object frame); syms: (S, 4, 4) symmetry transforms incl.
    identity (None = identity only). Holds the points' KD-tree (object frame, for ADD-S),
    the symmetric copies ``S p`` (S, N, 3) and a fixed subset of the points used only for
    exact lower bounds (never changes a value, only skips work).
    """

    def __init__(self, pts, syms=None) -> None:
        self.pts = _pts(pts)
        self.syms = _syms(syms)
        # stacked matmul: numpy loops over the small (3, 3) products without BLAS threading
        self.sym_pts = np.matmul(self.pts[None], np.swapaxes(self.syms[:, :3, :3], 1, 2)) + self.syms[:, None, :3, 3]
        self._tree: cKDTree | None = None
        self._sub: np.ndarray | None = None
        self._blocks: tuple[np.ndarray, np.ndarray] | None = None


    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.pts)
        return self._tree

    @property
    def sub(self) -> np.ndarray | None:
        """Indices of the bound subset (None with a single symmetry: nothing to prune)."""
        if self._sub is None and len(self.syms) > 1:
            # evenly strided indices: any subset gives a valid bound; spread points give a tight one
            self._sub = np.unique(np.linspace(0, len(self.pts) - 1, min(_BOUND_POINTS, len(self.pts))).astype(int))
        return self._sub

    @property
    def blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """(point order (N,), block start offsets (B,)): a partition of the points into about
        _BLOCKS spatially compact blocks (nearest bound-subset point), for proj_2d's bound."""
        if self._blocks is None:
            seeds = self.pts[np.unique(np.linspace(0, len(self.pts) - 1, min(_BLOCKS, len(self.pts))).astype(int))]
            lab = cKDTree(seeds).query(self.pts, k=1)[1]
            order = np.argsort(lab, kind="stable")
            starts = np.searchsorted(lab[order], np.unique(lab))
            self._blocks = (order, starts)
        return self._blocks

    def gt(self, R_g, t_g, K=None) -> "PreparedGT":
        """GT-side data for ground-truth pose (R_g (3, 3), t_g (3,) m) and optional intrinsics."""
        R_g, t_g = _Rt(R_g, t_g, "ground truth")
        return PreparedGT(self, R_g, t_g, None if K is None else _K(K))

    def add(self, R_e, t_e, R_g, t_g) -> float:
        """ADD (m), as :func:`add`."""
        return float(np.linalg.norm(_xf(self.pts, R_e, t_e) - _xf(self.pts, R_g, t_g), axis=1).mean())

    def adds(self, R_e, t_e, R_g, t_g) -> float:
        """ADD-S (m), as :func:`adds`: the GT-posed points are moved into the estimate's object
        frame (a rigid motion keeps distances), q_n = R_e^T (R_g p_n + t_g - t_e), and looked
        up in the model's cached KD-tree (built once instead of once per pose)."""
        d, _ = self.tree.query((_xf(self.pts, R_g, t_g) - t_e) @ R_e, k=1)
        return float(np.mean(d))


class PreparedGT:
    """One GT pose of a PreparedModel: GT-posed symmetric copies (S, N, 3) and, with K, their
    projections (S, N, 2) px, computed once and shared by every estimate scored against it."""

    def __init__(self, model: PreparedModel, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray | None) -> None:
        self.model, self.R_g, self.t_g, self.K = model, R_g, t_g, K
        self._P: np.ndarray | None = None
        self._uv: np.ndarray | None = None
        self._uv_blocks: np.ndarray | None = None
        self._P0: np.ndarray | None = None
        self._uv0: np.ndarray | None = None

    @property
    def P(self) -> np.ndarray:
        if self._P is None:
            self._P = np.matmul(self.model.sym_pts, self.R_g.T[None]) + self.t_g
        return self._P

    @property
    def uv(self) -> np.ndarray:
        if self.K is None:
            raise InputError("projection errors need intrinsics K")
        if self._uv is None:
            self._uv = _project(self.P, self.K)
        return self._uv

    @property
    def P0(self) -> np.ndarray:
        """(N, 3) GT-posed model points (no symmetry), for ADD / ADD-S."""
        if self._P0 is None:
            self._P0 = _xf(self.model.pts, self.R_g, self.t_g)
        return self._P0

    def mssd(self, R_e, t_e, E: np.ndarray | None = None) -> float:
        """MSSD (m) of the estimate (R_e, t_e) against this GT, as :func:`mssd`.
        ``E``: the estimate-posed points (N, 3) when the caller has them."""
        E = _xf(self.model.pts, R_e, t_e) if E is None else E
        return float(np.sqrt(_min_sym_max_sq(E, self.P, self.model.sub)[0]))

    def mspd(self, R_e, t_e, uv_e: np.ndarray | None = None) -> float:
        """MSPD (px), as :func:`mspd` (needs K). ``uv_e``: the estimate's projections (N, 2)."""
        uv_e = _project(_xf(self.model.pts, R_e, t_e), self.K) if uv_e is None else uv_e
        return float(np.sqrt(_min_sym_max_sq(uv_e, self.uv, self.model.sub)[0]))

    def proj_2d(self, R_e, t_e, symmetric: bool = True, uv_e: np.ndarray | None = None) -> float:
        """2D projection error (px), as :func:`proj_2d`; ``symmetric=False`` uses the identity only.

        With several symmetries, an exact branch and bound: for blocks b of points (a fixed
        partition), ``sum_n |d_n| >= sum_b |sum_{n in b} d_n|`` (triangle inequality), and the
        block sums of the GT projections are per GT pose, so the bound costs O(S B) per estimate;
        symmetries are evaluated in full in increasing bound order until the bound exceeds the
        best mean found."""
        uv_e = _project(_xf(self.model.pts, R_e, t_e), self.K) if uv_e is None else uv_e
        if not symmetric:
            if self._uv0 is None:
                self._uv0 = _project(self.P0, self.K)
            return float(np.sqrt(_sq(self._uv0 - uv_e)).mean())
        G = self.uv
        if len(G) == 1:
            return float(np.sqrt(_sq(G[0] - uv_e)).mean())
        order, starts = self.model.blocks
        if self._uv_blocks is None:
            self._uv_blocks = np.add.reduceat(G[:, order], starts, axis=1)  # (S, B, 2)
        be = np.add.reduceat(uv_e[order], starts, axis=0)  # (B, 2)
        lb = np.sqrt(_sq(self._uv_blocks - be[None])).sum(axis=1) / len(uv_e) * (1.0 - 1e-9)
        best = np.inf
        for s in np.argsort(lb, kind="stable"):
            if lb[s] >= best:
                break
            best = min(best, float(np.sqrt(_sq(G[s] - uv_e)).mean()))
        return best

    def point_errors(self, R_e, t_e, symmetric_proj: bool, adds: bool = True, bop: bool = True) -> dict[str, float]:
        """All point-based errors of one estimate, sharing its posed points and projections:
        ``add_m, adds_m`` (if ``adds``), with K ``proj_px`` (over the symmetries when
        ``symmetric_proj``), and if ``bop`` ``mssd_m`` and with K ``mspd_px``."""
        pts = self.model.pts
        E = _xf(pts, R_e, t_e)
        out = {"add_m": float(np.sqrt(_sq(E - self.P0)).mean())}
        if adds:
            d, _ = self.model.tree.query((self.P0 - t_e) @ R_e, k=1)
            out["adds_m"] = float(np.mean(d))
        if bop:
            out["mssd_m"] = self.mssd(R_e, t_e, E)
        if self.K is not None:
            uv_e = _project(E, self.K)
            out["proj_px"] = self.proj_2d(R_e, t_e, symmetric_proj, uv_e)
            if bop:
                out["mspd_px"] = self.mspd(R_e, t_e, uv_e)
        return out


def _ray_scale(shape: tuple[int, int], K) -> np.ndarray:
    """(H, W) ratio of the distance along each pixel's ray to its z-depth."""
    Km = _K(K)
    H, W = shape
    x = (np.arange(W) - Km[0, 2]) / Km[0, 0]
    y = (np.arange(H) - Km[1, 2]) / Km[1, 1]
    return np.sqrt(x[None, :] * x[None, :] + y[:, None] * y[:, None] + 1.0)


def _check_img(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise InputError(f"{name}: expected an (H, W) depth map in metres, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN/inf; expected metres with 0 = missing")
    return a


def vsd(depth_est_render, depth_gt_render, depth_test, diameter: float, taus=VSD_TAUS,
        delta: float = VSD_DELTA_M, K=None, normalized_by_diameter: bool = True) -> np.ndarray:
    """BOP Visible Surface Discrepancy, one value per tau: (T,) in [0, 1].

    Args:
        depth_est_render, depth_gt_render: (H, W) metres, the object rendered alone in the
            estimated / GT pose (0 = no surface).
        depth_test: (H, W) metres, the observed depth (0 = missing).
        diameter: object diameter (m).
        taus: misalignment tolerances; fractions of the diameter when
            ``normalized_by_diameter`` (BOP 2019+), else metres.
        delta: visibility tolerance (m), BOP 15 mm.
        K: intrinsics (CameraIntrinsics or 3x3). When given, depths are converted to
            distances along the rays exactly as bop_toolkit does; without it z-depths are
            compared (differences of a fraction of a percent off-axis).

    Visibility (bop19 mode): a model pixel is visible where it has a surface and either the
    test depth is missing or ``d_model - d_test <= delta``; pixels visible in the GT render
    count as visible in the estimate wherever the estimate has a surface. Error per tau:
    ``(#(visible in both, |d_e - d_g| >= tau) + #(visible in exactly one)) / #(union)``;
    an empty union gives 1.
    """
    de = _check_img(depth_est_render, "depth_est_render")
    dg = _check_img(depth_gt_render, "depth_gt_render")
    dt = _check_img(depth_test, "depth_test")
    if not (de.shape == dg.shape == dt.shape):
        raise InputError(f"vsd: depth maps must share a shape, got {de.shape}, {dg.shape}, {dt.shape}")
    if not np.isfinite(diameter) or diameter <= 0:
        raise InputError(f"vsd: diameter must be > 0 m, got {diameter}")
    if K is not None:
        f = _ray_scale(de.shape, K)  # one scale map for the three depth maps
        de, dg, dt = de * f, dg * f, dt * f
    return vsd_from_distances(de, dg, dt, diameter, taus, delta, normalized_by_diameter)


def vsd_from_distances(de: np.ndarray, dg: np.ndarray, dt: np.ndarray, diameter: float, taus=VSD_TAUS,
                       delta: float = VSD_DELTA_M, normalized_by_diameter: bool = True) -> np.ndarray:
    """:func:`vsd` on float64 arrays of one shape: distances along the rays (or z-depths), m, of
    the two renders and the test image. Pixels with no surface in either render count nowhere,
    so callers may pass only the pixels where a render has one."""
    visib_gt = (dg > 0) & ((dg - dt <= delta) | (dt == 0))
    visib_est = (de > 0) & ((de - dt <= delta) | (dt == 0))
    visib_est |= visib_gt & (de > 0)
    inter = visib_gt & visib_est
    union_n = int((visib_gt | visib_est).sum())
    taus = np.atleast_1d(np.asarray(taus, dtype=np.float64))
    if union_n == 0:
        return np.ones(len(taus))
    comp_n = union_n - int(inter.sum())
    dists = np.abs(dg[inter] - de[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    return np.array([(np.sum(dists >= tau) + comp_n) / union_n for tau in taus])


def vsd_from_poses(R_e, t_e, R_g, t_g, mesh, depth_test, K: CameraIntrinsics, diameter: float,
                   taus=VSD_TAUS, delta: float = VSD_DELTA_M, renderer: Any = None) -> np.ndarray:
    """VSD (T,) rendering the object alone in both poses with
    :func:`cellpose6d.render.raycast.render_depth` (or ``renderer.render`` of a
    :class:`cellpose6d.render.raycast.Renderer` built on ``[mesh]``, reused across calls)."""
    from ..geometry.transforms import make_pose

    R_e, t_e = _Rt(R_e, t_e, "estimate")
    R_g, t_g = _Rt(R_g, t_g, "ground truth")
    if not isinstance(K, CameraIntrinsics):
        raise InputError(f"vsd_from_poses: K must be CameraIntrinsics (image size needed), got {type(K).__name__}")
    T_e, T_g = make_pose(R_e, t_e), make_pose(R_g, t_g)
    if renderer is None:
        from ..render.raycast import render_depth

        d_e, _ = render_depth([mesh], [T_e], K)
        d_g, _ = render_depth([mesh], [T_g], K)
    else:
        d_e = renderer.render([T_e], K).depth
        d_g = renderer.render([T_g], K).depth
    return vsd(d_e, d_g, depth_test, diameter, taus=taus, delta=delta, K=K)


# ------------------------------------------------------------------ aggregation
def _errs(errors) -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64)
    return np.where(np.isnan(e), np.inf, e)


def recall_at(errors, diameters, frac: float = 0.1) -> float:
    """Fraction of errors (m) with ``error < frac * diameter`` (LineMOD ADD(-S)@0.1d).

    errors: (N,); diameters: scalar or (N,) metres. Empty input -> nan.
    """
    e = _errs(errors).reshape(-1)
    if e.size == 0:
        return float("nan")
    d = np.broadcast_to(np.asarray(diameters, dtype=np.float64), e.shape)
    return float(np.mean(e < frac * d))


def auc(errors_m, max_m: float = AUC_MAX_M, convention: str = "vocap") -> float:
    """Area under the accuracy-threshold curve for thresholds in [0, max_m], normalised to [0, 1].

    ``convention="vocap"`` reproduces PoseCNN / YCB_Video_toolbox ``VOCap`` (published YCB-V
    AUC numbers); ``"exact"`` is the exact area ``mean(max(0, 1 - e / max_m))``. All-zero
    errors give 1, all errors >= max_m give 0. Empty input -> nan.
    """
    e = _errs(errors_m).reshape(-1)
    if e.size == 0:
        return float("nan")
    if convention == "exact":
        return float(np.mean(np.clip(1.0 - e / max_m, 0.0, 1.0)))
    if convention != "vocap":
        raise InputError(f"auc: convention must be 'vocap' or 'exact', got {convention!r}")
    n = e.size
    # PoseCNN drops e > max_m; dropping e == max_m too makes 'all errors >= max_m' score exactly 0
    d = np.sort(np.where(e >= max_m, np.inf, e))
    acc = np.arange(1, n + 1) / n
    fin = np.isfinite(d)
    d, acc = d[fin], acc[fin]
    if d.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], d, [max_m]])
    mpre = np.concatenate([[0.0], acc, [acc[-1]]])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_m)


def accuracy_curve(errors, max_value: float = AUC_MAX_M, n: int = 101) -> tuple[np.ndarray, np.ndarray]:
    """(thresholds (n,), accuracy (n,)): fraction of errors <= each threshold in [0, max_value],
    for plotting accuracy-threshold curves."""
    e = _errs(errors).reshape(-1)
    th = np.linspace(0.0, max_value, n)
    if e.size == 0:
        return th, np.full(n, np.nan)
    return th, np.mean(e[None, :] <= th[:, None], axis=1)


def average_recall(errors, thresholds) -> float:
    """Mean over ``thresholds`` of the fraction of ``errors < threshold``.

    errors: (N,) for a scalar error, or (N, T) for VSD (one column per tau; the mean then
    runs over taus and thresholds, as BOP). thresholds: (M,) or broadcastable to (N, M)
    (e.g. per-instance ``MSSD_THRESHOLDS * diameter``). Empty input -> nan.
    """
    e = _errs(errors)
    if e.size == 0:
        return float("nan")
    th = np.asarray(thresholds, dtype=np.float64)
    if e.ndim == 1:
        th = np.broadcast_to(th, (e.shape[0],) + th.shape[-1:])
        return float(np.mean(e[:, None] < th))
    return float(np.mean(e[:, :, None] < th.reshape(1, 1, -1)))


def ar_vsd(vsd_errors, thresholds=VSD_THRESHOLDS) -> float:
    """BOP AR_VSD from (N, T) VSD errors (one row per GT instance, inf = missed)."""
    e = _errs(vsd_errors)
    if e.ndim != 2:
        raise InputError(f"ar_vsd: expected (N, T) errors (one column per tau), got shape {e.shape}")
    return average_recall(e, thresholds)


def ar_mssd(mssd_errors, diameters, thresholds=MSSD_THRESHOLDS) -> float:
    """BOP AR_MSSD: errors (N,) metres, diameters scalar or (N,) metres."""
    e = _errs(mssd_errors).reshape(-1)
    d = np.broadcast_to(np.asarray(diameters, dtype=np.float64), e.shape)
    return average_recall(e, d[:, None] * np.asarray(thresholds, dtype=np.float64)[None, :])


def ar_mspd(mspd_errors, image_width: int = 640, thresholds_px=MSPD_THRESHOLDS_PX) -> float:
    """BOP AR_MSPD: errors (N,) px; thresholds scale with ``image_width / 640``."""
    return average_recall(_errs(mspd_errors).reshape(-1),
                          np.asarray(thresholds_px, dtype=np.float64) * (image_width / 640.0))


def ar_bop(ar_vsd_value: float, ar_mssd_value: float, ar_mspd_value: float) -> float:
    """BOP AR: mean of AR_VSD, AR_MSSD, AR_MSPD."""
    return float(np.mean([ar_vsd_value, ar_mssd_value, ar_mspd_value]))


# ------------------------------------------------------------------ convenience
def pose_errors(T_est, T_gt, pts, diameter: float, K=None, symmetric: bool = False, syms=None,
                depth_test=None, mesh=None, renderer: Any = None) -> dict[str, Any]:
    """All per-instance errors for one (estimate, GT) pair of 4x4 ``T_cam_obj`` poses.

    Returns a dict with ``add, adds, add_s`` (m), ``re_deg, te_m``, ``mssd`` (m), and when
    ``K`` is given ``proj_2d, mspd`` (px); when also ``depth_test`` and ``mesh`` (or a
    ``renderer``) are given, ``vsd`` ((T,) over ``VSD_TAUS``). ``syms``: (S, 4, 4) from
    :func:`cellpose6d.geometry.symmetry.symmetry_transforms` (identity only when None).
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    if T_est.shape != (4, 4) or T_gt.shape != (4, 4):
        raise InputError(f"pose_errors: expected 4x4 poses, got {T_est.shape} and {T_gt.shape}")
    Re_, te_ = T_est[:3, :3], T_est[:3, 3]
    Rg_, tg_ = T_gt[:3, :3], T_gt[:3, 3]
    a, s = add(Re_, te_, Rg_, tg_, pts), adds(Re_, te_, Rg_, tg_, pts)
    r_deg, t_m = re_te(Re_, te_, Rg_, tg_)
    out: dict[str, Any] = {"add": a, "adds": s, "add_s": s if symmetric else a, "re_deg": r_deg, "te_m": t_m,
                           "mssd": mssd(Re_, te_, Rg_, tg_, pts, syms), "diameter": float(diameter)}
    if K is not None:
        out["proj_2d"] = proj_2d(Re_, te_, Rg_, tg_, pts, K, syms if symmetric else None)
        out["mspd"] = mspd(Re_, te_, Rg_, tg_, pts, K, syms)
        if depth_test is not None and (mesh is not None or renderer is not None):
            out["vsd"] = vsd_from_poses(Re_, te_, Rg_, tg_, mesh, depth_test, K, diameter, renderer=renderer)
    return out
