"""Robot TCP poses ``T_base_tcp`` per calibration image, from JSON or CSV. Conventions are
declared, never guessed.

JSON::

    {"units": "m", "poses": [{"image": "img_00.png", "T_base_tcp": [[...4x4...]]}, ...]}

``units`` ("m" or "mm") applies to the translation column of the 4x4 matrices; a ``units``
argument, when also given, must agree.

CSV: a header row, then one row per image. Columns by name (any order): ``image``, ``x``,
``y``, ``z`` and, by ``rotation``:

* ``rotvec``: ``rx, ry, rz`` -- rotation vector (axis * angle; UR-style), angle unit ``angles``;
* ``quat``: ``qw, qx, qy, qz`` -- unit quaternion (scalar by name, so no order ambiguity);
* ``euler-xyz``: ``roll, pitch, yaw`` -- rotations about the fixed base axes x, then y, then
  z: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, angle unit ``angles``.

``units`` (mm | m) is required for CSV, ``angles`` (deg | rad) for rotvec and euler-xyz.
Returned poses are 4x4 float64 in metres.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..errors import InputError, UnitsError
from ..geometry.rotations import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix

ROTATIONS = ("rotvec", "quat", "euler-xyz")
ROT_COLUMNS = {"rotvec": ("rx", "ry", "rz"), "quat": ("qw", "qx", "qy", "qz"), "euler-xyz": ("roll", "pitch", "yaw")}
UNIT_SCALE = {"m": 1.0, "mm": 1e-3}
# An industrial arm's TCP stays within a few metres of its base and is rarely within 1 cm
# of the base origin for a whole calibration; beyond these the declared units are wrong.
MAX_REACH_M = 3.5
MIN_REACH_M = 0.01
ORTHO_TOL = 1e-3


def _check_units(units: str | None, where: str) -> float:
    if units not in UNIT_SCALE:
        raise InputError(f"{where}: translation units must be declared as 'mm' or 'm' (--units), got {units!r}")
    return UNIT_SCALE[units]


def _check_rotation(R: np.ndarray, where: str) -> np.ndarray:
    if not np.all(np.isfinite(R)):
        raise InputError(f"{where}: rotation contains NaN/inf")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > ORTHO_TOL or np.linalg.det(R) < 0:
        raise InputError(f"{where}: rotation is not orthonormal (max |R R^T - I| = {err:.2e}, det = "
                         f"{np.linalg.det(R):.4f}); expected a proper rotation matrix")
    return R


def _euler_xyz(a: np.ndarray) -> np.ndarray:
    cr, sr = np.cos(a[0]), np.sin(a[0])
    cp, sp = np.cos(a[1]), np.sin(a[1])
    cy, sy = np.cos(a[2]), np.sin(a[2])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _quat(q: np.ndarray, where: str) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > ORTHO_TOL:
        raise InputError(f"{where}: quaternion (qw, qx, qy, qz) = {q.tolist()} has norm {n:.5f}; expected a unit "
                         "quaternion (it would not be a rotation)")
    return quat_to_matrix(q)


def load_robot_poses(path: str | Path, units: str | None = None, rotation: str | None = None,
                     angles: str | None = None) -> dict[str, np.ndarray]:
    """{image basename: T_base_tcp (4x4, metres)} from a JSON or CSV pose file (module doc)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"robot pose file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".json":
        poses = _load_json(path, units)
    elif suffix == ".csv":
        poses = _load_csv(path, units, rotation, angles)
    else:
        raise InputError(f"robot pose file {path}: expected .json or .csv, got {suffix!r}")
    check_reach(poses, str(path))
    return poses


def _load_json(path: Path, units: str | None) -> dict[str, np.ndarray]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON: {e}") from e
    if not isinstance(data, dict) or "poses" not in data:
        raise InputError(f"{path}: expected {{\"units\": \"m\", \"poses\": [{{\"image\": ..., \"T_base_tcp\": 4x4}}]}}")
    file_units = data.get("units")
    if units is not None and file_units is not None and units != file_units:
        raise UnitsError(f"{path}: file says units {file_units!r} but --units {units!r} was given")
    scale = _check_units(file_units if file_units is not None else units, str(path))
    out = {}
    for i, p in enumerate(data["poses"]):
        where = f"{path}: poses[{i}]"
        if not isinstance(p, dict) or "image" not in p or "T_base_tcp" not in p:
            raise InputError(f"{where}: expected {{\"image\": name, \"T_base_tcp\": 4x4}}")
        try:
            T = np.asarray(p["T_base_tcp"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InputError(f"{where}: T_base_tcp is not a 4x4 list of numbers: {e}") from e
        if T.shape != (4, 4):
            raise InputError(f"{where}: T_base_tcp must be 4x4, got shape {T.shape}")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise InputError(f"{where}: last row of T_base_tcp must be [0, 0, 0, 1], got {T[3].tolist()}")
        _check_rotation(T[:3, :3], f"{where} ({p['image']})")
        T = T.copy()
        T[:3, 3] *= scale
        _add(out, str(p["image"]), T, where)
    return out


def _load_csv(path: Path, units: str | None, rotation: str | None, angles: str | None) -> dict[str, np.ndarray]:
    scale = _check_units(units, str(path))
    if rotation not in ROTATIONS:
        raise InputError(f"{path}: rotation convention must be declared (--rotation {'|'.join(ROTATIONS)}), "
                         f"got {rotation!r}")
    if rotation != "quat" and angles not in ("deg", "rad"):
        raise InputError(f"{path}: --rotation {rotation} needs the angle unit declared (--angles deg|rad), got {angles!r}")
    ang = np.pi / 180.0 if angles == "deg" else 1.0
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise InputError(f"{path}: no rows; expected a header and one row per image")
    header = {k.strip().lower() for k in rows[0] if k is not None}
    need = ("image", "x", "y", "z") + ROT_COLUMNS[rotation]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {missing} for --rotation {rotation}; expected columns {list(need)}")
    out = {}
    for i, row in enumerate(rows):
        row = {k.strip().lower(): v for k, v in row.items() if k is not None}
        where = f"{path}: row {i + 2} ({row.get('image')})"
        try:
            t = np.array([float(row[c]) for c in ("x", "y", "z")]) * scale
            r = np.array([float(row[c]) for c in ROT_COLUMNS[rotation]])
        except (TypeError, ValueError) as e:
            raise InputError(f"{where}: non-numeric value: {e}") from e
        if rotation == "rotvec":
            R = axis_angle_to_matrix(r * ang)
        elif rotation == "quat":
            R = _quat(r, where)
        else:
            R = _euler_xyz(r * ang)
        T = np.eye(4)
        T[:3, :3] = _check_rotation(R, where)
        T[:3, 3] = t
        _add(out, str(row["image"]).strip(), T, where)
    return out


def _add(out: dict, image: str, T: np.ndarray, where: str) -> None:
    name = Path(image).name
    if name in out:
        raise InputError(f"{where}: image {name!r} appears twice; expected one pose per image")
    out[name] = T


def check_reach(poses: dict[str, np.ndarray], where: str) -> None:
    """UnitsError when the TCP positions are implausible for a robot arm in the declared units."""
    if not poses:
        raise InputError(f"{where}: no poses")
    r = np.array([np.linalg.norm(T[:3, 3]) for T in poses.values()])
    if r.max() > MAX_REACH_M:
        raise UnitsError(f"{where}: TCP up to {r.max():.1f} m from the base (> {MAX_REACH_M} m reach): the "
                         "translations look like millimetres declared as metres; check --units")
    if r.max() < MIN_REACH_M:
        raise UnitsError(f"{where}: every TCP position is within {r.max() * 1000:.2f} mm of the base origin: the "
                         "translations look like metres declared as millimetres; check --units")


def match_poses(poses: dict[str, np.ndarray], image_names: list[str]) -> dict[str, np.ndarray]:
    """Poses for exactly the given images. InputError naming the images without a pose and
    the poses without an image (a count mismatch means the two lists are not of one run)."""
    names = [Path(n).name for n in image_names]
    no_pose = [n for n in names if n not in poses]
    no_image = [n for n in poses if n not in set(names)]
    if no_pose or no_image:
        raise InputError(f"{len(poses)} robot poses for {len(names)} images: images without a pose: "
                         f"{no_pose or 'none'}; poses without an image: {no_image or 'none'}; expected one pose per image")
    return {n: poses[n] for n in names}


def write_csv(path: str | Path, poses: dict[str, np.ndarray], units: str = "mm") -> Path:
    """Write poses as CSV with quaternion rotation (``--rotation quat``) in ``units``."""
    s = 1.0 / _check_units(units, str(path))
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "x", "y", "z", "qw", "qx", "qy", "qz"])
        for n, T in poses.items():
            q = matrix_to_quat(T[:3, :3])
            w.writerow([n, *[f"{v:.6f}" for v in T[:3, 3] * s], *[f"{v:.9f}" for v in q]])
    return path
