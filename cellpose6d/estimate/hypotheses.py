"""Alternative pose hypotheses of one part: 180-degree flips about its principal axes, the
other look-alike turns that map those axes onto each other, and the distinct modes of several
registrations, for verification to choose between.

A partial depth view of a box, a can or any elongated part fits almost equally well the
right way round and turned half a turn about one of its principal axes: the visible surface
maps nearly onto itself. Feature matching then picks one of these at random. Offering every
such flip as its own hypothesis (refined, then judged against the depth by the verifier)
turns a coin toss into a decision wherever the shape is not exactly symmetric (a mug's
handle, a bottle's cap, a housing's pocket).

Which flips are plausible is decided by geometry alone: a flip is kept when the flipped
surface lies on average within ``max_mismatch`` x diameter of the unflipped one (the part
then looks alike both ways round, so registration can land in either) and is dropped when
it is one of the model's declared symmetries (the same pose for every purpose).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..objects.cache import dense_model_points, model_cache
from ..objects.model import ObjectModel

AXIS_NAMES = ("major", "middle", "minor")


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid (3,), axes (3, 3) with unit columns by decreasing spread, variances (3,)) of
    (N, 3) surface points (m). Each axis is signed so its largest component is positive, so
    the result does not depend on the eigen-solver's sign choice."""
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(axis=0)
    w, V = np.linalg.eigh(np.cov((p - c).T))
    order = np.argsort(w)[::-1]
    w, V = w[order], V[:, order]
    for k in range(3):
        if V[np.argmax(np.abs(V[:, k])), k] < 0:
            V[:, k] = -V[:, k]
    return c, V, w


def flip_about(axis: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """4x4 rotation by 180 degrees about the line through ``centre`` (3,) along ``axis`` (3,):
    R = 2 a a^T - I, t = centre - R centre."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    R = 2.0 * np.outer(a, a) - np.eye(3)
    return _about(R, centre)


def turn_about(axis: np.ndarray, centre: np.ndarray, angle: float) -> np.ndarray:
    """4x4 rotation by ``angle`` (rad) about the line through ``centre`` (3,) along ``axis``
    (3,) (Rodrigues: R = I + sin(angle) [a]x + (1 - cos(angle)) [a]x^2)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + np.sin(angle) * A + (1.0 - np.cos(angle)) * A @ A
    return _about(R, centre)


def _about(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(centre, dtype=np.float64) - R @ centre
    return T


def is_declared_symmetry(model: ObjectModel, F: np.ndarray, tol_deg: float = 10.0) -> bool:
    """Whether object-frame transform ``F`` (4x4) is one of the model's symmetries: a listed
    discrete one (rotation within ``tol_deg``), or, for a continuous symmetry about axis a,
    any rotation about a (R a = a)."""
    R = F[:3, :3]
    cos_tol = np.cos(np.radians(tol_deg))
    for S in model.symmetries_discrete:
        if (np.trace(S[:3, :3].T @ R) - 1.0) / 2.0 >= cos_tol:
            return True
    for cs in model.symmetries_continuous:
        a = np.asarray(cs.axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        if float(a @ R @ a) >= cos_tol:
            return True
    return False


def flip_mismatch(points: np.ndarray, F: np.ndarray) -> float:
    """Mean distance (m) from each flipped point F(p) to the nearest unflipped point of the
    (N, 3) surface samples: 0 when the flip maps the surface onto itself."""
    q = points @ F[:3, :3].T + F[:3, 3]
    return float(cKDTree(points).query(q)[0].mean())


def plausible_flips(model: ObjectModel, max_mismatch: float = 0.1, n_points: int = 4000, steps: int = 2
                    ) -> list[tuple[str, np.ndarray]]:
    """[(name, F 4x4 object-frame turn)] of the turns about the model's principal axes
    (through its surface centroid) by multiples of 360 / ``steps`` degrees (2: the
    half-turns "flip-AXIS"; more: also "turn-AXIS-DEG" for parts of near revolution) that
    look alike (mean mismatch < ``max_mismatch`` x diameter) and are not declared
    symmetries; cached per model."""
    if steps < 2:
        return []
    c = model_cache(model)
    key = ("flips", float(max_mismatch), int(n_points), int(steps))
    if key not in c:
        pts, _ = dense_model_points(model, n_points)
        centre, axes, _ = principal_axes(pts)
        out = []
        for k, name in enumerate(AXIS_NAMES):
            for j in range(1, steps):
                if 2 * j == steps:
                    F, label = flip_about(axes[:, k], centre), f"flip-{name}"
                else:
                    deg = round(360 * j / steps)
                    F, label = turn_about(axes[:, k], centre, np.radians(360 * j / steps)), f"turn-{name}-{deg}"
                if not is_declared_symmetry(model, F) and flip_mismatch(pts, F) < max_mismatch * model.diameter:
                    out.append((label, F))
        c[key] = out
    return c[key]


def lookalike_turns(model: ObjectModel, max_mismatch: float = 0.1, n_points: int = 4000
                    ) -> list[tuple[str, np.ndarray]]:
    """[(name, F 4x4 object-frame turn)] of the rotations that map the model's principal axes
    onto each other (the 24 of a cube, about its surface centroid) other than the identity and
    the half-turns about single axes (:func:`plausible_flips`), that look alike (mean mismatch
    < ``max_mismatch`` x diameter) and are not declared symmetries, most alike first; of turns
    that differ by a declared symmetry only the first is kept. A part whose two extents are
    alike (a housing's length and width, an L bracket's legs) fits a partial view turned a
    quarter about its third axis, or half a turn about a diagonal, almost as well as the right
    way round. Names: "turn-DEG-AXIS", the axis in principal components (e.g.
    "turn-180-major+minor"); cached per model."""
    c = model_cache(model)
    key = ("lookalike_turns", float(max_mismatch), int(n_points))
    if key not in c:
        pts, _ = dense_model_points(model, n_points)
        centre, axes, _ = principal_axes(pts)
        found = []
        for perm in _PERMUTATIONS:
            for signs in _SIGNS:
                M = np.zeros((3, 3))
                M[np.arange(3), perm] = signs
                if np.linalg.det(M) < 0 or np.trace(M) >= 3 or (perm == (0, 1, 2) and np.trace(M) == -1):
                    continue  # a reflection, the identity, or a half-turn about one axis
                F = _about(axes @ M @ axes.T, centre)
                if is_declared_symmetry(model, F):
                    continue
                mm = flip_mismatch(pts, F)
                if mm < max_mismatch * model.diameter:
                    found.append((mm, _turn_name(M), F))
        found.sort(key=lambda x: x[0])
        out: list[tuple[str, np.ndarray]] = []
        for _, name, F in found:
            if not any(is_declared_symmetry(model, np.linalg.inv(G) @ F) for _, G in out):
                out.append((name, F))
        c[key] = out
    return c[key]


_PERMUTATIONS = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
_SIGNS = [(a, b, d) for a in (1, -1) for b in (1, -1) for d in (1, -1)]


def _turn_name(M: np.ndarray) -> str:
    """"turn-DEG-AXIS" of a rotation M (3x3, a signed permutation) in principal coordinates."""
    deg = int(round(np.degrees(np.arccos(np.clip((np.trace(M) - 1.0) / 2.0, -1.0, 1.0)))))
    if deg == 180:
        _, V = np.linalg.eigh(M + M.T)
        a = V[:, -1]
    else:
        a = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    a = a / np.abs(a).max()
    if a[np.argmax(np.abs(a) > 0.5)] < 0:  # the axis's first component positive; the angle's sign follows
        a, deg = -a, (360 - deg) % 360 or 180
    parts = [("+" if v > 0 else "-") + n for v, n in zip(a, AXIS_NAMES) if abs(v) > 0.5]
    return f"turn-{deg}-" + "".join(parts).lstrip("+")


def mask_variants(mask: np.ndarray, min_pixels: int = 50) -> list[tuple[str, np.ndarray]]:
    """[(name, (H, W) bool mask)] of an instance mask seen other ways, for a crop network to
    give other poses of the same part: eroded by 1 and 2 px (a rim of neighbours' or
    background pixels left out), dilated by 1 px, and its halves left / right / above / below
    its centroid (a view with one end of the part only). Variants of fewer than ``min_pixels``
    pixels are left out."""
    import cv2

    m8 = np.asarray(mask, dtype=np.uint8)
    if m8.ndim != 2 or not m8.any():
        return []
    k = np.ones((3, 3), np.uint8)
    out = [("eroded-1", cv2.erode(m8, k, iterations=1)), ("eroded-2", cv2.erode(m8, k, iterations=2)),
           ("dilated-1", cv2.dilate(m8, k, iterations=1))]
    ys, xs = np.nonzero(m8)
    cy, cx = int(ys.mean()), int(xs.mean())
    for name, sl in (("left", np.s_[:, :cx]), ("right", np.s_[:, cx:]), ("upper", np.s_[:cy, :]),
                     ("lower", np.s_[cy:, :])):
        h = np.zeros_like(m8)
        h[sl] = m8[sl]
        out.append((f"{name} half", h))
    return [(n, v.astype(bool)) for n, v in out if int(v.sum()) >= min_pixels]


def pose_distance(model: ObjectModel, Ta: np.ndarray, Tb: np.ndarray) -> float:
    """Mean distance (m) between the model's samples placed at poses Ta and Tb (4x4): the
    ADD between two hypotheses, which is how far apart they are for every later stage."""
    p = model.points
    pa = p @ Ta[:3, :3].T + Ta[:3, 3]
    pb = p @ Tb[:3, :3].T + Tb[:3, 3]
    return float(np.linalg.norm(pa - pb, axis=1).mean())


def distinct(model: ObjectModel, poses: list[tuple[np.ndarray, float, str]], min_sep: float,
             limit: int) -> list[tuple[np.ndarray, float, str]]:
    """Greedy non-maximum suppression of (T_cam_obj, score, label) candidates, in the given
    order: a candidate within ``min_sep`` x diameter (pose_distance) of one already kept is
    dropped; at most ``limit`` are kept."""
    kept: list[tuple[np.ndarray, float, str]] = []
    for cand in poses:
        if len(kept) >= limit:
            break
        if all(pose_distance(model, cand[0], k[0]) >= min_sep * model.diameter for k in kept):
            kept.append(cand)
    return kept
