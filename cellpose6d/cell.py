"""The grasp cell: camera, hand-eye calibration, table, bin and gripper geometry.

Loaded from a YAML cell file (``calibration/example_cell.yaml``) with ``yaml.safe_load``.
Frames: ``base`` = robot base (z up, table top at z = table.height); ``cam`` = camera
(x right, y down, z forward); ``bin`` = bin frame, origin at the centre of the bin's outer
bottom face, z up. All lengths in metres.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import ConfigError
from .types import CameraIntrinsics, _as_pose


@dataclass(frozen=True)
class BinGeometry:
    """Open box: inner length (x) x width (y) x height (z), wall and floor thickness (m)."""

    inner_size: tuple[float, float, float] = (0.40, 0.30, 0.15)
    wall: float = 0.01
    floor: float = 0.01
    T_base_bin: np.ndarray = field(default_factory=lambda: _pose_xyz(0.6, 0.0, 0.0))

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


@dataclass
class Cell:
    """All of the cell's static knowledge, from one YAML cell file."""

    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray | None
    bin: BinGeometry | None = field(default_factory=BinGeometry)
    table: TableGeometry | None = field(default_factory=TableGeometry)
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    name: str = "cell"

    @classmethod
    def from_yaml(cls, path: str | Path) -> "Cell":
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"cell file {path} does not exist")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"cell file {path} is not valid YAML: {e}") from e
        return cls.from_dict(data, where=str(path))

    @classmethod
    def from_dict(cls, d: Any, where: str = "cell") -> "Cell":
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected a mapping at top level, got {type(d).__name__}")
        cam = _req(d, "camera", where)
        for k in ("K", "width", "height"):
            _req(cam, k, f"{where}: camera")
        try:
            K = CameraIntrinsics.from_K(cam["K"], int(cam["width"]), int(cam["height"]))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: camera: {e}") from e
        T = d.get("T_base_cam")
        T_base_cam = None if T is None else _as_pose(_mat(T, f"{where}: T_base_cam"), f"{where}: T_base_cam")
        b = d.get("bin")
        bin_g = None
        if b is not None:
            bin_g = BinGeometry(
                inner_size=tuple(_floats(_req(b, "inner_size", f"{where}: bin"), 3, f"{where}: bin.inner_size")),
                wall=float(b.get("wall", 0.01)), floor=float(b.get("floor", 0.01)),
                T_base_bin=_as_pose(_mat(_req(b, "T_base_bin", f"{where}: bin"), f"{where}: bin.T_base_bin"),
                                    f"{where}: bin.T_base_bin"),
            )
        t = d.get("table")
        table = None
        if t is not None:
            table = TableGeometry(
                size=tuple(_floats(_req(t, "size", f"{where}: table"), 3, f"{where}: table.size")),
                centre_xy=tuple(_floats(t.get("centre_xy", [0.0, 0.0]), 2, f"{where}: table.centre_xy")),
                height=float(t.get("height", 0.0)),
            )
        g = _req(d, "gripper", where)
        gw = f"{where}: gripper"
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
                   name=str(d.get("name", "cell")))

    def to_dict(self) -> dict:
        K = self.intrinsics
        d: dict[str, Any] = {
            "name": self.name,
            "camera": {"K": K.K.tolist(), "width": K.width, "height": K.height},
            "T_base_cam": None if self.T_base_cam is None else np.asarray(self.T_base_cam).tolist(),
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
        return Cell(intrinsics, T_base_cam, self.bin, self.table, self.gripper, self.name)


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
