"""The grasp cell: camera, hand-eye calibration, table, bin and gripper geometry.

Loaded from a YAML cell file (``calibration/example_cell.yaml``) with ``yaml.safe_load``.
Frames: ``base`` = robot base (z up, table top at z = table.height); ``cam`` = camera
(x right, y down, z forward); ``bin`` = bin frame, origin at the centre of the bin's outer
bottom face, z up. All lengths in metres.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CellPoseError, ConfigError, InputError, UnitsError
from .types import CameraIntrinsics, _as_pose
from .yamlio import read_yaml

# Cell lengths are metres: a cell, bin or table larger than this (or a pose translation
# farther) is a length in millimetres.
MAX_CELL_LENGTH_M = 10.0
# Gripper parts, jaw strokes and bin walls beyond this are millimetres too.
MAX_GRIPPER_LENGTH_M = 1.0

# The keys a cell file may have, per section (anything else is a typo, e.g. T_base_camera).
CELL_KEYS = ("name", "camera", "T_base_cam", "T_tcp_cam", "bin", "table", "gripper",
             "calibration", "depth_camera")  # the last two: calibration records, not read here
CAMERA_KEYS = ("K", "width", "height", "dist")
BIN_KEYS = ("inner_size", "wall", "floor", "T_base_bin")
TABLE_KEYS = ("size", "centre_xy", "height")
GRIPPER_KEYS = ("palm_size", "finger_size", "finger_tip_past_tcp", "max_opening", "min_opening",
                "approach_dir_base", "max_approach_angle_deg")


@dataclass(frozen=True)
class BinGeometry:
    """Open box: inner length (x) x width (y) x height (z), wall and floor thickness (m)."""

    inner_size: tuple[float, float, float] = (0.40, 0.30, 0.15)
    wall: float = 0.01
    floor: float = 0.01
    T_base_bin: np.ndarray = field(default_factory=lambda: _pose_xyz(0.6, 0.0, 0.0))

    def __post_init__(self) -> None:
        _lengths(self.inner_size, 3, "bin.inner_size", MAX_CELL_LENGTH_M)
        _length(self.wall, "bin.wall", MAX_GRIPPER_LENGTH_M, allow_zero=True)
        _length(self.floor, "bin.floor", MAX_GRIPPER_LENGTH_M, allow_zero=True)
        object.__setattr__(self, "T_base_bin", _metre_pose(self.T_base_bin, "bin.T_base_bin"))

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The bin as 5 boxes: list of (size (3,), T_base_box 4x4) with box centred at its pose."""
        L, W, H = self.inner_size
        t, f = self.wall, self.floor
        out = [(np.array([L + 2 * t, W + 2 * t, f]), np.array([0, 0, f / 2]))]
        zc = f + H / 2
        out.append((np.array([t, W + 2 * t, H]), np.array([L / 2 + t / 2, 0, zc])))
        out.append((np.array([t, W + 2 * t, H]), np.array([-L / 2 - t / 2, 0, zc])))
        out.append((np.array([L, t, H]), np.array([0, W / 2 + t / 2, zc])))
        out.append((np.array([L, t, H]), np.array([0, -W / 2 - t / 2, zc])))
        return [(s, self.T_base_bin @ _pose_xyz(*c)) for s, c in out]

    @property
    def floor_height_base(self) -> float:
        """z of the inner floor surface in the base frame (m), for an upright bin."""
        return float(self.T_base_bin[2, 3] + self.floor)


@dataclass(frozen=True)
class TableGeometry:
    """Table top as a box of ``size`` (m) whose top face is at z = ``height`` in base."""

    size: tuple[float, float, float] = (1.2, 0.9, 0.05)
    centre_xy: tuple[float, float] = (0.6, 0.0)
    height: float = 0.0

    def __post_init__(self) -> None:
        _lengths(self.size, 3, "table.size", MAX_CELL_LENGTH_M)
        _coords(self.centre_xy, 2, "table.centre_xy", MAX_CELL_LENGTH_M)
        _coords([self.height], 1, "table.height", MAX_CELL_LENGTH_M)

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        s = np.array(self.size, dtype=float)
        return s, _pose_xyz(self.centre_xy[0], self.centre_xy[1], self.height - s[2] / 2)


@dataclass(frozen=True)
class GripperGeometry:
    """Parallel-jaw gripper in its TCP frame (z = approach, x = closing direction, origin
    midway between the finger tips' pad centres).

    palm: box (x, y, z) behind the fingers; fingers: box (thickness x, depth y, length z)
    each; the finger pads' centre line is at z = 0 and fingers extend ``finger_length`` back
    towards the palm, which sits at z < -finger_length. max_opening: jaw stroke (m).
    """

    palm_size: tuple[float, float, float] = (0.10, 0.03, 0.05)
    finger_size: tuple[float, float, float] = (0.012, 0.022, 0.055)
    finger_tip_past_tcp: float = 0.01
    max_opening: float = 0.085
    min_opening: float = 0.0
    # Approach cone: TCP z must lie within max_approach_angle of this base-frame direction.
    approach_dir_base: tuple[float, float, float] = (0.0, 0.0, -1.0)
    max_approach_angle: float = float(np.deg2rad(60.0))

    def __post_init__(self) -> None:
        M = MAX_GRIPPER_LENGTH_M
        _lengths(self.palm_size, 3, "gripper.palm_size", M)
        _lengths(self.finger_size, 3, "gripper.finger_size", M)
        _length(self.finger_tip_past_tcp, "gripper.finger_tip_past_tcp", M, allow_zero=True)
        _length(self.max_opening, "gripper.max_opening", M)
        _length(self.min_opening, "gripper.min_opening", M, allow_zero=True)
        if self.min_opening >= self.max_opening:
            raise ConfigError(f"gripper.min_opening {self.min_opening} m must be below max_opening "
                              f"{self.max_opening} m")
        a = np.asarray(self.approach_dir_base, dtype=np.float64).reshape(-1)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
            raise ConfigError(f"gripper.approach_dir_base must be a non-zero 3-vector, got {self.approach_dir_base}")
        if not 0.0 < float(self.max_approach_angle) <= np.pi:
            raise ConfigError(f"gripper max approach angle must be in (0, 180] deg, got "
                              f"{np.rad2deg(float(self.max_approach_angle)):.1f} deg")


@dataclass
class Cell:
    """All of the cell's static knowledge, from one YAML cell file."""

    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray | None
    bin: BinGeometry | None = field(default_factory=BinGeometry)
    table: TableGeometry | None = field(default_factory=TableGeometry)
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    name: str = "cell"
    # Eye-in-hand cells: camera pose on the tool; T_base_cam of a frame = T_base_tcp @ T_tcp_cam.
    T_tcp_cam: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise ConfigError(f"cell intrinsics must be a CameraIntrinsics, got {type(self.intrinsics).__name__}")
        if self.T_base_cam is not None:
            self.T_base_cam = _metre_pose(self.T_base_cam, "T_base_cam")
        if self.T_tcp_cam is not None:
            self.T_tcp_cam = _metre_pose(self.T_tcp_cam, "T_tcp_cam")

    def plausible_depth_range(self, factor: float = 2.0) -> tuple[float, float] | None:
        """(lo, hi) m the median depth of a frame from this cell's camera must fall in: the
        camera-frame depths of the bin's inner floor and the table top corners, divided and
        multiplied by ``factor``. Depth 10x off (millimetres or centimetres read as metres)
        falls outside. None without a hand-eye pose or without bin and table."""
        if self.T_base_cam is None:
            return None
        pts = []
        if self.bin is not None:
            L, W, _ = self.bin.inner_size
            for x in (-L / 2, 0.0, L / 2):
                for y in (-W / 2, 0.0, W / 2):
                    pts.append(self.bin.T_base_bin @ np.array([x, y, self.bin.floor, 1.0]))
        if self.table is not None:
            (sx, sy, _), (cx, cy) = self.table.size, self.table.centre_xy
            for x in (-sx / 2, 0.0, sx / 2):
                for y in (-sy / 2, 0.0, sy / 2):
                    pts.append(np.array([cx + x, cy + y, self.table.height, 1.0]))
        if not pts:
            return None
        z = (np.linalg.inv(self.T_base_cam) @ np.array(pts).T)[2]
        z = z[z > 1e-3]
        if z.size == 0:
            return None
        return float(z.min() / factor), float(z.max() * factor)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "Cell":
        return cls.from_dict(read_yaml(path, "cell file"), where=str(path))

    @classmethod
    def from_dict(cls, d: Any, where: str = "cell") -> "Cell":
        """A Cell from a parsed cell file. Unknown keys, missing keys and values of the wrong
        type raise ConfigError; lengths that look like millimetres raise UnitsError."""
        try:
            return cls._from_dict(d, where)
        except UnitsError:
            raise
        except InputError as e:  # a malformed pose or intrinsics in the file
            raise ConfigError(f"{where}: {e}") from e
        except CellPoseError:
            raise
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: {e}; expected numbers in metres (see calibration/example_cell.yaml)") from e

    @classmethod
    def _from_dict(cls, d: Any, where: str) -> "Cell":
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected a mapping at top level, got {type(d).__name__}")
        _known(d, CELL_KEYS, where)
        cam = _req(d, "camera", where)
        _known(cam, CAMERA_KEYS, f"{where}: camera")
        for k in ("K", "width", "height"):
            _req(cam, k, f"{where}: camera")
        try:
            K = CameraIntrinsics.from_K(cam["K"], int(cam["width"]), int(cam["height"]), cam.get("dist"))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: camera: {e}") from e
        T = d.get("T_base_cam")
        T_base_cam = None if T is None else _as_pose(_mat(T, f"{where}: T_base_cam"), f"{where}: T_base_cam")
        T = d.get("T_tcp_cam")
        T_tcp_cam = None if T is None else _as_pose(_mat(T, f"{where}: T_tcp_cam"), f"{where}: T_tcp_cam")
        b = d.get("bin")
        bin_g = None
        if b is not None:
            _known(b, BIN_KEYS, f"{where}: bin")
            bin_g = BinGeometry(
                inner_size=tuple(_floats(_req(b, "inner_size", f"{where}: bin"), 3, f"{where}: bin.inner_size")),
                wall=float(b.get("wall", 0.01)), floor=float(b.get("floor", 0.01)),
                T_base_bin=_as_pose(_mat(_req(b, "T_base_bin", f"{where}: bin"), f"{where}: bin.T_base_bin"),
                                    f"{where}: bin.T_base_bin"),
            )
        t = d.get("table")
        table = None
        if t is not None:
            _known(t, TABLE_KEYS, f"{where}: table")
            table = TableGeometry(
                size=tuple(_floats(_req(t, "size", f"{where}: table"), 3, f"{where}: table.size")),
                centre_xy=tuple(_floats(t.get("centre_xy", [0.0, 0.0]), 2, f"{where}: table.centre_xy")),
                height=float(t.get("height", 0.0)),
            )
        g = _req(d, "gripper", where)
        gw = f"{where}: gripper"
        _known(g, GRIPPER_KEYS, gw)
        gripper = GripperGeometry(
            palm_size=tuple(_floats(_req(g, "palm_size", gw), 3, gw + ".palm_size")),
            finger_size=tuple(_floats(_req(g, "finger_size", gw), 3, gw + ".finger_size")),
            finger_tip_past_tcp=float(g.get("finger_tip_past_tcp", 0.01)),
            max_opening=float(_req(g, "max_opening", gw)),
            min_opening=float(g.get("min_opening", 0.0)),
            approach_dir_base=tuple(_floats(g.get("approach_dir_base", [0, 0, -1]), 3, gw + ".approach_dir_base")),
            max_approach_angle=float(np.deg2rad(float(g.get("max_approach_angle_deg", 60.0)))),
        )
        return cls(intrinsics=K, T_base_cam=T_base_cam, bin=bin_g, table=table, gripper=gripper,
                   name=str(d.get("name", "cell")), T_tcp_cam=T_tcp_cam)

    def to_dict(self) -> dict:
        K = self.intrinsics
        d: dict[str, Any] = {
            "name": self.name,
            "camera": {"K": K.K.tolist(), "width": K.width, "height": K.height,
                       **({} if K.dist is None else {"dist": list(K.dist)})},
            "T_base_cam": None if self.T_base_cam is None else np.asarray(self.T_base_cam).tolist(),
            **({} if self.T_tcp_cam is None else {"T_tcp_cam": np.asarray(self.T_tcp_cam).tolist()}),
            "gripper": {
                "palm_size": list(self.gripper.palm_size), "finger_size": list(self.gripper.finger_size),
                "finger_tip_past_tcp": self.gripper.finger_tip_past_tcp,
                "max_opening": self.gripper.max_opening, "min_opening": self.gripper.min_opening,
                "approach_dir_base": list(self.gripper.approach_dir_base),
                "max_approach_angle_deg": round(float(np.rad2deg(self.gripper.max_approach_angle)), 6),
            },
        }
        if self.bin is not None:
            d["bin"] = {"inner_size": list(self.bin.inner_size), "wall": self.bin.wall, "floor": self.bin.floor,
                        "T_base_bin": np.asarray(self.bin.T_base_bin).tolist()}
        if self.table is not None:
            d["table"] = {"size": list(self.table.size), "centre_xy": list(self.table.centre_xy),
                          "height": self.table.height}
        return d

    def with_camera(self, intrinsics: CameraIntrinsics, T_base_cam: np.ndarray | None) -> "Cell":
        return Cell(intrinsics, T_base_cam, self.bin, self.table, self.gripper, self.name, self.T_tcp_cam)

    def T_base_cam_at(self, T_base_tcp: np.ndarray) -> np.ndarray:
        """Camera pose in the base frame for an eye-in-hand cell with the tool at ``T_base_tcp``
        (4x4, m): pass it as ``Frame.T_base_cam`` of a frame taken at that robot pose."""
        if self.T_tcp_cam is None:
            raise ConfigError(f"cell {self.name!r} has no T_tcp_cam (not an eye-in-hand cell)")
        return _as_pose(T_base_tcp, "T_base_tcp") @ self.T_tcp_cam


def default_cell() -> Cell:
    """The cell of ``calibration/example_cell.yaml`` and of the synthetic generator's default:
    640x480 camera (fx = fy = 600 px) 0.8 m above the bin centre looking straight down."""
    K = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)
    return Cell(K, default_T_base_cam())


def default_T_base_cam(height: float = 0.8, x: float = 0.6, y: float = 0.0) -> np.ndarray:
    """Camera looking straight down (cam z = -base z), image x along base -y... kept simple:
    cam x = base x, cam y = -base y, cam z = -base z."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, height]
    return T


def _pose_xyz(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def _known(d: Any, keys: tuple[str, ...], where: str) -> None:
    """ConfigError for a non-mapping or for keys not in ``keys`` (with the closest known key)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(d).__name__}")
    unknown = [k for k in d if k not in keys]
    if unknown:
        named = []
        for k in unknown:
            close = difflib.get_close_matches(str(k), keys, n=1)
            named.append(f"{k!r} (did you mean {close[0]!r}?)" if close else repr(k))
        raise ConfigError(f"{where}: unknown keys {', '.join(named)}; expected some of {list(keys)}")


def _length(v: Any, where: str, max_m: float, allow_zero: bool = False) -> float:
    """A finite length in metres: > 0 (>= 0 with ``allow_zero``), else ConfigError; above
    ``max_m`` a UnitsError (a length in millimetres)."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected a length in metres, got {v!r}") from None
    if not np.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ConfigError(f"{where}: expected a {'non-negative' if allow_zero else 'positive'} length in metres, "
                          f"got {v!r}")
    if x > max_m:
        raise UnitsError(f"{where}: {x:g} m is implausible (> {max_m:g} m); is it in millimetres? expected metres")
    return x


def _lengths(v: Any, n: int, where: str, max_m: float) -> None:
    vals = list(v) if isinstance(v, (list, tuple, np.ndarray)) else None
    if vals is None or len(vals) != n:
        raise ConfigError(f"{where}: expected {n} lengths in metres, got {v!r}")
    for i, x in enumerate(vals):
        _length(x, f"{where}[{i}]", max_m)


def _coords(v: Any, n: int, where: str, max_m: float) -> None:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected {n} coordinates in metres, got {v!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: expected {n} finite coordinates in metres, got {v!r}")
    if np.abs(a).max() > max_m:
        raise UnitsError(f"{where}: {a.tolist()} is implausible (> {max_m:g} m from the base); is it in "
                         "millimetres? expected metres")


def _metre_pose(T: Any, where: str) -> np.ndarray:
    """A 4x4 pose whose translation is plausible in metres (UnitsError for millimetres)."""
    T = _as_pose(T, where)
    t = float(np.linalg.norm(T[:3, 3]))
    if t > MAX_CELL_LENGTH_M:
        raise UnitsError(f"{where}: translation {T[:3, 3].tolist()} is {t:g} m from the origin, implausible for a "
                         f"cell (> {MAX_CELL_LENGTH_M:g} m); is it in millimetres? expected metres")
    return T


def _req(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ConfigError(f"{where}: missing required key {key!r}")
    return d[key]


def _mat(v: Any, where: str) -> np.ndarray:
    try:
        return np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: expected a 4x4 list of numbers: {e}") from e


def _floats(v: Any, n: int, where: str) -> list[float]:
    try:
        out = [float(x) for x in v]
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: expected {n} numbers, got {v!r}") from e
    if len(out) != n:
        raise ConfigError(f"{where}: expected {n} numbers, got {len(out)}")
    return out
