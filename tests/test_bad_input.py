"""Bad input corpus: every case must raise the typed error named beside it (cellpose6d.errors),
never an untyped exception and never a silent result. Cases cover arrays, units, intrinsics,
instances, the pipeline's up-front checks, cell files, configs, libraries and meshes, BOP
datasets, weights and the command line. Each case builds its own small input; nothing here
runs a full pipeline call."""
from __future__ import annotations

import copy
import io
import json
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
import yaml

import cellpose6d as cp
from cellpose6d.cell import Cell, default_cell
from cellpose6d.cli import main
from cellpose6d.config import PipelineConfig, StageConfig
from cellpose6d.data.bop import BopDataset
from cellpose6d.errors import (CheckpointError, ConfigError, DatasetError, InputError, IntrinsicsError,
                               ModelError, OutputError, StageError, UnitsError, UnknownObjectError)
from cellpose6d.objects.library import build_model, builtin_dir, load_builtin, load_library

W, H = 640, 480
K = cp.CameraIntrinsics(600.0, 600.0, 319.5, 239.5, W, H)
CELL_YAML = Path(__file__).resolve().parents[1] / "calibration" / "example_cell.yaml"
BASE_CELL = yaml.safe_load(CELL_YAML.read_text())
# default_cell(): the camera 0.8 m above the table, the bin floor at 0.79 m.
PLANE = np.full((H, W), 0.79, np.float32)

CASES: list[tuple[str, object, type]] = []


def case(name: str, expected: type):
    def deco(fn):
        CASES.append((name, fn, expected))
        return fn
    return deco


def cases(prefix: str, expected: type, items: dict):
    """Several cases from ``{label: zero-argument-or-ctx callable}``."""
    for label, fn in items.items():
        CASES.append((f"{prefix}:{label}", fn, expected))


# ------------------------------------------------------------------------- intrinsics
def _K(**kw):
    a = dict(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=W, height=H)
    a.update(kw)
    return lambda ctx: cp.CameraIntrinsics(**a)


cases("intrinsics", IntrinsicsError, {
    "width-str": _K(width="640"), "height-str": _K(height="480"), "fx-str": _K(fx="600"),
    "cy-str": _K(cy="239.5"), "width-none": _K(width=None), "fx-none": _K(fx=None),
    "width-bool": _K(width=True), "fx-list": _K(fx=[600.0]), "width-fraction": _K(width=640.5),
    "fx-nan": _K(fx=float("nan")), "fy-inf": _K(fy=float("inf")), "cx-nan": _K(cx=float("nan")),
    "fx-zero": _K(fx=0.0), "fy-negative": _K(fy=-600.0), "fx-1px": _K(fx=1.0), "fy-1px": _K(fy=1.0),
    "fx-focal-in-mm": _K(fx=4.0, fy=4.0), "fx-normalised": _K(fx=0.94, fy=1.25),
    "width-zero": _K(width=0), "height-negative": _K(height=-480), "cx-outside": _K(cx=700.0),
    "cy-negative": _K(cy=-1.0), "pp-in-other-image": _K(cx=959.5, cy=539.5),
    "fromK-8-entries": lambda ctx: cp.CameraIntrinsics.from_K(np.arange(8.0), W, H),
    "fromK-skew": lambda ctx: cp.CameraIntrinsics.from_K([[600, 5, 320], [0, 600, 240], [0, 0, 1]], W, H),
    "fromK-last-row": lambda ctx: cp.CameraIntrinsics.from_K([[600, 0, 320], [0, 600, 240], [0, 1, 1]], W, H),
    "fromK-transposed": lambda ctx: cp.CameraIntrinsics.from_K([[600, 0, 0], [0, 600, 0], [320, 240, 1]], W, H),
    "fromK-fx-1": lambda ctx: cp.CameraIntrinsics.from_K([[1, 0, 320], [0, 1, 240], [0, 0, 1]], W, H),
    "scaled-to-zero": lambda ctx: K.scaled(0.0),
    "frame-K-matrix": lambda ctx: cp.Frame(PLANE, np.array(K.K)),
    "frame-K-none": lambda ctx: cp.Frame(PLANE, None),
    "frame-wider-depth": lambda ctx: cp.Frame(np.full((H, W + 1), 0.8, np.float32), K),
    "frame-transposed-depth": lambda ctx: cp.Frame(np.full((W, H), 0.8, np.float32), K),
    "frame-rgb-other-size": lambda ctx: cp.Frame(PLANE, K, rgb=np.zeros((240, 320, 3), np.uint8)),
    "frame-rgb-only-other-size": lambda ctx: cp.Frame(None, K, rgb=np.zeros((H, W + 2, 3), np.uint8)),
})


# ------------------------------------------------------------------------- arrays
def _depth(arr):
    return lambda ctx: cp.Frame(arr, K)


def _rgb(arr):
    return lambda ctx: cp.Frame(PLANE, K, rgb=arr)


def _pose(T):
    return lambda ctx: cp.Frame(PLANE, K, T_base_cam=T)


_refl = np.diag([1.0, 1.0, -1.0, 1.0])
_shear = np.eye(4)
_shear[0, 1] = 0.3
_lastrow = np.eye(4)
_lastrow[3, 0] = 1.0
cases("array", InputError, {
    "depth-float64": _depth(PLANE.astype(np.float64)), "depth-uint16": _depth((PLANE * 1000).astype(np.uint16)),
    "depth-int32": _depth(np.full((H, W), 800, np.int32)), "depth-bool": _depth(np.ones((H, W), bool)),
    "depth-HW1": _depth(PLANE[..., None]), "depth-HW3": _depth(np.repeat(PLANE[..., None], 3, 2)),
    "depth-1d": _depth(PLANE.reshape(-1)), "depth-list": _depth(PLANE.tolist()),
    "depth-nan": _depth(np.where(np.eye(H, W, dtype=bool), np.float32("nan"), PLANE)),
    "depth-inf": _depth(np.where(np.eye(H, W, dtype=bool), np.float32("inf"), PLANE)),
    "depth-negative": _depth(PLANE - 1.0), "depth-one-negative": _depth(np.where(np.eye(H, W, dtype=bool), -0.1, PLANE).astype(np.float32)),
    "neither-depth-nor-rgb": lambda ctx: cp.Frame(None, K),
    "rgb-float": _rgb(np.zeros((H, W, 3), np.float32)), "rgb-gray": _rgb(np.zeros((H, W), np.uint8)),
    "rgb-rgba": _rgb(np.zeros((H, W, 4), np.uint8)), "rgb-uint16": _rgb(np.zeros((H, W, 3), np.uint16)),
    "rgb-CHW": _rgb(np.zeros((3, H, W), np.uint8)), "rgb-list": _rgb([[0, 0, 0]]),
    "pose-3x3": _pose(np.eye(3)), "pose-nan": _pose(np.full((4, 4), np.nan)), "pose-reflection": _pose(_refl),
    "pose-shear": _pose(_shear), "pose-last-row": _pose(_lastrow), "pose-3x4": _pose(np.eye(4)[:3]),
    "raw-bool": lambda ctx: cp.Frame.from_raw(np.ones((H, W), bool), K),
    "raw-str": lambda ctx: cp.Frame.from_raw(np.full((H, W), "8"), K),
    "raw-scale-zero": lambda ctx: cp.Frame.from_raw(np.full((H, W), 800, np.uint16), K, depth_scale_m=0.0),
    "raw-scale-negative": lambda ctx: cp.Frame.from_raw(np.full((H, W), 800, np.uint16), K, depth_scale_m=-0.001),
    "raw-scale-nan": lambda ctx: cp.Frame.from_raw(np.full((H, W), 800, np.uint16), K, depth_scale_m=float("nan")),
    "resize-zero": lambda ctx: cp.Frame(PLANE, K).resized(0.0),
    "resize-up": lambda ctx: cp.Frame(PLANE, K).resized(2.0),
    "resize-nan": lambda ctx: cp.Frame(PLANE, K).resized(float("nan")),
    "hyp-pose-3x3": lambda ctx: cp.Hypothesis("hex_nut", np.eye(3), 1.0, 0),
})


# ------------------------------------------------------------------------- units
cases("units", UnitsError, {
    "frame-depth-mm-as-m": _depth(PLANE * 1000.0),
    "frame-depth-um": _depth(PLANE * 1e6),
    "frame-depth-0.01x": _depth(PLANE * 0.01),
    "raw-mm-scale-1": lambda ctx: cp.Frame.from_raw((PLANE * 1000).astype(np.uint16), K, depth_scale_m=1.0),
    "raw-0.1mm-as-mm": lambda ctx: cp.Frame.from_raw((PLANE * 10000).astype(np.uint16), K, depth_scale_m=0.01),
    "cell-depth-10x": lambda ctx: ctx.pipe(cp.Frame(PLANE * 10, K)),
    "cell-depth-0.1x": lambda ctx: ctx.pipe(cp.Frame(PLANE * 0.1, K)),
    "cell-depth-3x": lambda ctx: ctx.pipe(cp.Frame(PLANE * 3, K)),
    "cell-depth-cm-raw": lambda ctx: ctx.pipe(cp.Frame.from_raw((PLANE * 100).astype(np.uint16), K, 0.001)),
    "cell-depth-0.1mm-raw": lambda ctx: ctx.pipe(cp.Frame.from_raw((PLANE * 1e4).astype(np.uint16), K, 0.001)),
    "nocell-depth-8m": lambda ctx: ctx.pipe_nocell(cp.Frame(PLANE * 10, K)),
    "nocell-depth-8cm": lambda ctx: ctx.pipe_nocell(cp.Frame(PLANE * 0.1, K)),
    "nocell-custom-range": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg, depth_range_m=(1.0, 2.0))(cp.Frame(PLANE, K)),
    "cell-frame-pose-high": lambda ctx: ctx.pipe(cp.Frame(PLANE, K, T_base_cam=_cam_at(4.0))),
    "cell-mm-translation": lambda ctx: Cell(K, _cam_at(800.0)),
    "bin-mm": lambda ctx: cp.cell.BinGeometry(inner_size=(400.0, 300.0, 150.0)),
    "gripper-mm": lambda ctx: cp.cell.GripperGeometry(max_opening=85.0),
})


def _cam_at(height: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.6, 0.0, height]
    return T


# ------------------------------------------------------------------------- instances
def _mask():
    m = np.zeros((H, W), bool)
    m[200:260, 300:360] = True
    return m


def _inst(**kw):
    a = dict(mask=_mask(), obj_ids=["hex_nut"])
    a.update(kw)
    return lambda ctx: cp.Instance(**a)


def _given(given):
    return lambda ctx: ctx.gt_pipe(cp.Frame(PLANE, K), given(ctx) if callable(given) else given)


cases("instance", InputError, {
    "mask-3d": _inst(mask=np.zeros((3, H, W), bool)), "mask-label-image": _inst(mask=np.arange(H * W).reshape(H, W) % 4),
    "mask-float-half": _inst(mask=np.full((H, W), 0.5)), "mask-str": _inst(mask=np.full((H, W), "x")),
    "mask-1d": _inst(mask=np.zeros(H * W, bool)), "obj-ids-string": _inst(obj_ids="hex_nut"),
    "obj-ids-int": _inst(obj_ids=[3]), "score-2": _inst(score=2.0), "score-negative": _inst(score=-0.1),
    "score-str": _inst(score="high"), "probs-count": _inst(obj_probs=[0.5, 0.5]),
    "given-stack": _given(lambda ctx: np.stack([_mask()] * 3)),
    "given-single-instance": _given(lambda ctx: cp.Instance(_mask(), ["hex_nut"])),
    "given-dict": _given([{"mask": _mask()}]),
    "given-mask-other-size": _given([cp.Instance(np.zeros((240, 320), bool), ["hex_nut"])]),
    "given-label-image-array": _given([np.arange(H * W).reshape(H, W) % 3]),
    "given-none-mask": _given([(None, "hex_nut")]),
})
cases("instance", UnknownObjectError, {
    "unknown-name": _given([cp.Instance(_mask(), ["no_such_part"])]),
    "unknown-id-pair": _given([(_mask(), 999)]),
    "unknown-name-pair": _given([(_mask(), "hexnut")]),
})


# ------------------------------------------------------------------------- pipeline up-front checks
cases("pipeline", InputError, {
    "not-a-frame": lambda ctx: ctx.pipe("frame.png"),
    "dict-frame": lambda ctx: ctx.pipe({"depth": PLANE}),
    "4000x3000": lambda ctx: ctx.pipe_nocell(cp.Frame(np.full((3000, 4000), 0.8, np.float32),
                                                       cp.CameraIntrinsics(3000.0, 3000.0, 1999.5, 1499.5, 4000, 3000))),
    "empty-library": lambda ctx: cp.Pipeline(cp.ObjectLibrary([]), None, ctx.cfg),
})
cases("pipeline", IntrinsicsError, {
    "size-vs-cell": lambda ctx: ctx.pipe(cp.Frame(np.full((240, 320), 0.79, np.float32), K.scaled(0.5))),
    "focal-vs-cell": lambda ctx: ctx.pipe(cp.Frame(PLANE, cp.CameraIntrinsics(1066.8, 1067.5, 312.9, 241.3, W, H))),
    "fy-vs-cell": lambda ctx: ctx.pipe(cp.Frame(PLANE, cp.CameraIntrinsics(600.0, 700.0, 319.5, 239.5, W, H))),
    "pp-vs-cell": lambda ctx: ctx.pipe(cp.Frame(PLANE, cp.CameraIntrinsics(600.0, 600.0, 400.0, 239.5, W, H))),
})
cases("pipeline", StageError, {
    "rgb-only-into-depth": lambda ctx: ctx.pipe(cp.Frame(None, K, rgb=np.zeros((H, W, 3), np.uint8))),
    "rgb-only-given": lambda ctx: ctx.gt_pipe(cp.Frame(None, K, rgb=np.zeros((H, W, 3), np.uint8)), [_mask()]),
    "gt-segmenter-without-masks": lambda ctx: ctx.gt_pipe(cp.Frame(PLANE, K), None),
})
cases("pipeline", ConfigError, {
    "misspelled-refiner-param": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg.replace(
        refiner=StageConfig("icp-p2l", {"max_iteration": 10}))),
    "misspelled-estimator-param": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg.replace(
        estimator=StageConfig("fpfh", {"voxel": 0.05}))),
    "misspelled-verify-param": lambda ctx: cp.Pipeline(ctx.lib, None, PipelineConfig.from_dict(
        {**_classical_dict(), "verify": {"params": {"tolerance": 1}}})),
    "unknown-estimator": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg.replace(estimator="ppf")),
    "unknown-refiner": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg.replace(refiner="icp-p2x")),
    "bad-param-value": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg.replace(
        refiner=StageConfig("icp-p2l", {"kernel": "tukeyy"}))),
    "depth-range-reversed": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg, depth_range_m=(2.0, 1.0)),
    "depth-range-zero": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg, depth_range_m=(0.0, 1.0)),
    "max-pixels-zero": lambda ctx: cp.Pipeline(ctx.lib, None, ctx.cfg, max_pixels=0),
    "config-int": lambda ctx: cp.Pipeline(ctx.lib, None, 3),
})
cases("pipeline", UnknownObjectError, {
    "unknown-part-names": lambda ctx: cp.Pipeline(["no_such_part"]),
})


def _classical_dict() -> dict:
    return {"segmenter": "gt", "estimator": "fpfh", "refiner": "icp-p2l", "fallback_estimator": None,
            "fallback_max_violation": None}


# ------------------------------------------------------------------------- cell files
def _cell(mod):
    def run(ctx):
        d = copy.deepcopy(BASE_CELL)
        mod(d)
        return Cell.from_dict(d)
    return run


def _set(path: str, value):
    keys = path.split(".")

    def mod(d):
        x = d
        for k in keys[:-1]:
            x = x[int(k)] if isinstance(x, list) else x[k]
        last = keys[-1]
        if isinstance(x, list):
            x[int(last)] = value
        else:
            x[last] = value
    return mod


def _del(path: str):
    keys = path.split(".")

    def mod(d):
        x = d
        for k in keys[:-1]:
            x = x[k]
        del x[keys[-1]]
    return mod


def _rename(path: str, new: str):
    keys = path.split(".")

    def mod(d):
        x = d
        for k in keys[:-1]:
            x = x[k]
        x[new] = x.pop(keys[-1])
    return mod


cases("cell", ConfigError, {
    "T_base_camera": _cell(_rename("T_base_cam", "T_base_camera")),
    "extra-top-key": _cell(_set("robot", "ur5")), "camera-fx-key": _cell(_set("camera.fx", 600.0)),
    "camera-Width": _cell(_rename("camera.width", "Width")), "bin-walls": _cell(_rename("bin.wall", "walls")),
    "bin-pose-key": _cell(_rename("bin.T_base_bin", "T_bin")), "table-heigth": _cell(_rename("table.height", "heigth")),
    "gripper-max-open": _cell(_rename("gripper.max_opening", "max_open")),
    "gripper-angle-rad-key": _cell(_rename("gripper.max_approach_angle_deg", "max_approach_angle")),
    "missing-camera": _cell(_del("camera")), "missing-K": _cell(_del("camera.K")),
    "missing-width": _cell(_del("camera.width")), "missing-gripper": _cell(_del("gripper")),
    "missing-palm": _cell(_del("gripper.palm_size")), "missing-bin-size": _cell(_del("bin.inner_size")),
    "missing-bin-pose": _cell(_del("bin.T_base_bin")), "missing-table-size": _cell(_del("table.size")),
    "negative-opening": _cell(_set("gripper.max_opening", -0.085)), "zero-opening": _cell(_set("gripper.max_opening", 0.0)),
    "min-over-max": _cell(_set("gripper.min_opening", 0.09)), "negative-min": _cell(_set("gripper.min_opening", -0.01)),
    "negative-wall": _cell(_set("bin.wall", -0.01)), "negative-finger": _cell(_set("gripper.finger_size", [0.012, -0.022, 0.055])),
    "nan-opening": _cell(_set("gripper.max_opening", float("nan"))), "str-opening": _cell(_set("gripper.max_opening", "wide")),
    "str-wall": _cell(_set("bin.wall", "thin")), "inner-size-2": _cell(_set("bin.inner_size", [0.4, 0.3])),
    "inner-size-scalar": _cell(_set("bin.inner_size", 0.4)), "palm-str-list": _cell(_set("gripper.palm_size", ["a", "b", "c"])),
    "zero-approach": _cell(_set("gripper.approach_dir_base", [0, 0, 0])),
    "approach-2d": _cell(_set("gripper.approach_dir_base", [0, 1])),
    "angle-zero": _cell(_set("gripper.max_approach_angle_deg", 0.0)),
    "angle-200": _cell(_set("gripper.max_approach_angle_deg", 200.0)),
    "top-level-list": lambda ctx: Cell.from_dict([BASE_CELL]), "top-level-none": lambda ctx: Cell.from_dict(None),
    "camera-list": _cell(_set("camera", [600, 600])), "bin-str": _cell(_set("bin", "default")),
    "K-8": _cell(_set("camera.K", list(range(8)))), "K-skew": _cell(_set("camera.K", [[600, 3, 320], [0, 600, 240], [0, 0, 1]])),
    "K-fx-1": _cell(_set("camera.K", [[1, 0, 320], [0, 1, 240], [0, 0, 1]])),
    "width-abc": _cell(_set("camera.width", "abc")),
    "T-3x3": _cell(_set("T_base_cam", np.eye(3).tolist())), "T-str": _cell(_set("T_base_cam", "identity")),
    "T-not-rotation": _cell(_set("T_base_cam", (np.eye(4) * 2).tolist())),
    "missing-file": lambda ctx: Cell.from_yaml(ctx.tmp / "no_cell.yaml"),
    "invalid-yaml": lambda ctx: Cell.from_yaml(_write(ctx.tmp / "bad.yaml", "camera: [1, 2\n")),
    "python-tag": lambda ctx: Cell.from_yaml(_write(ctx.tmp / "tag.yaml", "camera: !!python/object/apply:os.system ['true']\n")),
    "empty-yaml": lambda ctx: Cell.from_yaml(_write(ctx.tmp / "empty.yaml", "")),
})
cases("cell", UnitsError, {
    "T-mm": _cell(lambda d: [row.__setitem__(3, row[3] * 1000) for row in d["T_base_cam"][:3]]),
    "bin-pose-mm": _cell(_set("bin.T_base_bin.0.3", 600.0)), "bin-mm": _cell(_set("bin.inner_size", [400, 300, 150])),
    "wall-mm": _cell(_set("bin.wall", 10.0)), "table-mm": _cell(_set("table.size", [1200, 900, 50])),
    "table-height-mm": _cell(_set("table.height", 750.0)), "table-centre-mm": _cell(_set("table.centre_xy", [600, 0])),
    "opening-mm": _cell(_set("gripper.max_opening", 85)), "palm-mm": _cell(_set("gripper.palm_size", [100, 30, 50])),
    "finger-mm": _cell(_set("gripper.finger_size", [12, 22, 55])), "tip-mm": _cell(_set("gripper.finger_tip_past_tcp", 10)),
})


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


# ------------------------------------------------------------------------- configs
def _cfg(d):
    return lambda ctx: PipelineConfig.from_dict(d)


cases("config", ConfigError, {
    "unknown-key": _cfg({"estimater": "fpfh"}), "verify-unknown": _cfg({"verify": {"min_scor": 0.5}}),
    "collision-unknown": _cfg({"collision": {"tolerance": 0.01}}), "grasps-unknown": _cfg({"grasps": {"n": 3}}),
    "stage-extra-key": _cfg({"refiner": {"name": "icp-p2l", "param": {}}}),
    "stage-no-name": _cfg({"refiner": {"params": {}}}), "params-list": _cfg({"refiner": {"name": "icp-p2l", "params": [1]}}),
    "min-score-str": _cfg({"verify": {"min_score": "0.6"}}), "min-score-2": _cfg({"verify": {"min_score": 2.0}}),
    "enabled-str": _cfg({"verify": {"enabled": "no"}}), "tol-negative": _cfg({"collision": {"penetration_tol": -1.0}}),
    "violation-1.5": _cfg({"fallback_max_violation": 1.5}), "threads-str": _cfg({"num_threads": "two"}),
    "max-grasps-float": _cfg({"grasps": {"max_grasps": 2.5}}), "top-list": _cfg([1, 2]), "top-str": _cfg("fpfh"),
    "stage-int": _cfg({"estimator": 3}), "empty-stage-name": _cfg({"estimator": ""}),
    "missing-file": lambda ctx: PipelineConfig.from_yaml(ctx.tmp / "none.yaml"),
    "invalid-yaml": lambda ctx: PipelineConfig.from_yaml(_write(ctx.tmp / "c.yaml", "estimator: {name: fpfh\n")),
    "python-tag": lambda ctx: PipelineConfig.from_yaml(_write(ctx.tmp / "t.yaml", "estimator: !!python/name:os.system\n")),
    "yaml-unknown": lambda ctx: PipelineConfig.from_yaml(_write(ctx.tmp / "u.yaml", "refiner: icp-p2l\nrefine: kiss\n")),
    "pipeline-yaml-unknown": lambda ctx: cp.Pipeline(ctx.lib, None, _write(ctx.tmp / "p.yaml", "segmentor: gt\n")),
})


# ------------------------------------------------------------------------- libraries and meshes
def _libdir(ctx, name: str = "hex_nut") -> Path:
    d = ctx.tmp / "lib"
    d.mkdir()
    for suf in (".json", ".ply", "_grasps.npz"):
        (d / f"{name}{suf}").write_bytes((builtin_dir() / f"{name}{suf}").read_bytes())
    return d


def _corrupt(suffix: str, data: bytes):
    def run(ctx):
        d = _libdir(ctx)
        (d / f"hex_nut{suffix}").write_bytes(data)
        return load_library(str(d))
    return run


def _meta(mod):
    def run(ctx):
        d = _libdir(ctx)
        m = json.loads((d / "hex_nut.json").read_text())
        mod(m)
        (d / "hex_nut.json").write_text(json.dumps(m))
        return load_library(str(d))
    return run


def _box(scale: float = 1.0):
    return trimesh.creation.box((0.05 * scale, 0.04 * scale, 0.03 * scale))


def _open_box():
    m = _box()
    return trimesh.Trimesh(m.vertices, m.faces[:-2], process=False)


cases("library", ModelError, {
    "corrupt-ply-binary": _corrupt(".ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n" + bytes(range(256)) * 4),
    "corrupt-ply-utf8": _corrupt(".ply", bytes(range(128, 256)) * 16),
    "ply-truncated": lambda ctx: _corrupt(".ply", (builtin_dir() / "hex_nut.ply").read_bytes()[:300])(ctx),
    "ply-empty": _corrupt(".ply", b""),
    "json-invalid": _corrupt(".json", b"{name: hex_nut"), "json-binary": _corrupt(".json", bytes(range(128, 256))),
    "json-no-diameter": _meta(lambda m: m.pop("diameter")), "json-no-name": _meta(lambda m: m.pop("name")),
    "missing-dir": lambda ctx: load_library(str(ctx.tmp / "nowhere")),
    "empty-dir": lambda ctx: load_library(str(ctx.tmp)),
    "empty-spec": lambda ctx: load_library("+"),
    "ply-missing": lambda ctx: (_libdir(ctx) / "hex_nut.ply").unlink() or load_library(str(ctx.tmp / "lib")),
    "index-malformed": lambda ctx: _write(_libdir(ctx) / "index.json", "[1, 2]") and load_library(str(ctx.tmp / "lib")),
    "grasps-corrupt": _corrupt("_grasps.npz", b"not a zip"),
    "mesh-mm": lambda ctx: build_model("box", 1, _box(1000.0)),
    "mesh-tiny": lambda ctx: build_model("box", 1, _box(1e-3)),
    "mesh-empty": lambda ctx: build_model("box", 1, trimesh.Trimesh()),
    "mesh-nan": lambda ctx: build_model("box", 1, trimesh.Trimesh(np.full((8, 3), np.nan), _box().faces, process=False)),
    "mesh-open": lambda ctx: build_model("box", 1, _open_box()),
    "mesh-not-trimesh": lambda ctx: build_model("box", 1, np.zeros((8, 3))),
    "sym-reflection": lambda ctx: build_model("box", 1, _box(), symmetries_discrete=[np.diag([1.0, 1, -1, 1])]),
    "sym-not-4x4": lambda ctx: build_model("box", 1, _box(), symmetries_discrete=[np.eye(3)]),
    "sym-axis-zero": lambda ctx: build_model("box", 1, _box(), symmetries_continuous=[{"axis": [0, 0, 0]}]),
    "bop-no-info": lambda ctx: load_library(str(_bop_models(ctx, info=None))),
    "bop-info-invalid": lambda ctx: load_library(str(_bop_models(ctx, info="{1: {"))),
    "bop-info-no-diameter": lambda ctx: load_library(str(_bop_models(ctx, info=json.dumps({"1": {"min_x": 0}})))),
    "bop-mesh-missing": lambda ctx: load_library(str(_bop_models(ctx, info=json.dumps({"2": {"diameter": 60.0}})))),
    "bop-ply-corrupt": lambda ctx: load_library(str(_bop_models(ctx, ply=bytes(range(128, 256)) * 8))),
})


def _bop_models(ctx, info: str | None = '{"1": {"diameter": 70.7}}', ply: bytes | None = None) -> Path:
    d = ctx.tmp / "models"
    d.mkdir()
    if info is not None:
        (d / "models_info.json").write_text(info)
    if ply is None:
        ply = trimesh.exchange.ply.export_ply(_box(1000.0), encoding="ascii")
    (d / "obj_000001.ply").write_bytes(ply)
    return d


# ------------------------------------------------------------------------- BOP datasets
def _scene(ctx, gt: bool = True, masks: bool = True, cam: str | None = None, depth: bool = True) -> Path:
    """A one-image BOP scene (64 x 48) under ctx.tmp/ds/test/000001."""
    s = ctx.tmp / "ds" / "test" / "000001"
    (s / "rgb").mkdir(parents=True)
    cv2.imwrite(str(s / "rgb" / "000000.png"), np.zeros((48, 64, 3), np.uint8))
    if depth:
        (s / "depth").mkdir()
        cv2.imwrite(str(s / "depth" / "000000.png"), np.full((48, 64), 7900, np.uint16))
    camj = {"0": {"cam_K": [60.0, 0, 31.5, 0, 60.0, 23.5, 0, 0, 1], "depth_scale": 0.1}}
    (s / "scene_camera.json").write_text(cam if cam is not None else json.dumps(camj))
    if gt:
        (s / "scene_gt.json").write_text(json.dumps({"0": [{"obj_id": 3, "cam_R_m2c": np.eye(3).ravel().tolist(),
                                                              "cam_t_m2c": [0, 0, 700.0]}]}))
    if masks:
        (s / "mask_visib").mkdir()
        m = np.zeros((48, 64), np.uint8)
        m[20:30, 25:40] = 255
        cv2.imwrite(str(s / "mask_visib" / "000000_000000.png"), m)
    return ctx.tmp / "ds"


def _samples(ds: Path):
    return list(BopDataset(ds).samples())


cases("bop", DatasetError, {
    "not-a-dir": lambda ctx: BopDataset(ctx.tmp / "none"),
    "no-scenes": lambda ctx: BopDataset(ctx.tmp),
    "camera-json-invalid": lambda ctx: BopDataset(_scene(ctx, cam="{0: ")),
    "camera-json-list": lambda ctx: BopDataset(_scene(ctx, cam="[1, 2]")),
    "camera-no-K": lambda ctx: _samples(_scene(ctx, cam=json.dumps({"0": {"depth_scale": 0.1}}))),
    "camera-K-short": lambda ctx: _samples(_scene(ctx, cam=json.dumps({"0": {"cam_K": [1, 2, 3], "depth_scale": 1}}))),
    "camera-imid-str": lambda ctx: BopDataset(_scene(ctx, cam=json.dumps({"first": {"cam_K": [1] * 9}}))),
    "gt-invalid": lambda ctx: _write(_scene(ctx) / "test" / "000001" / "scene_gt.json", "{") and BopDataset(ctx.tmp / "ds"),
    "gt-R-short": lambda ctx: _write(_scene(ctx) / "test" / "000001" / "scene_gt.json",
                                     json.dumps({"0": [{"obj_id": 3, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}))
    and _samples(ctx.tmp / "ds"),
    "no-image-dirs": lambda ctx: [__import__("shutil").rmtree(p) for p in
                                  (_scene(ctx) / "test" / "000001").iterdir() if p.is_dir()] and BopDataset(ctx.tmp / "ds"),
    "split-missing": lambda ctx: BopDataset(_scene(ctx), split_dir="train_pbr"),
})


# ------------------------------------------------------------------------- weights
def _weights(data: bytes | None = None, blob=None):
    def run(ctx):
        p = ctx.tmp / "w.pt"
        if blob is not None:
            torch.save(blob, p)
        else:
            p.write_bytes(data or b"")
        return cp.registry.create("estimator", "pixelfusion-rgbd", weights=str(p))
    return run


class _Payload:
    def __reduce__(self):
        return (print, ("unpickled",))


cases("weights", CheckpointError, {
    "missing": lambda ctx: cp.registry.create("estimator", "pixelfusion-rgbd", weights=str(ctx.tmp / "none.pt")),
    "empty": _weights(b""), "garbage": _weights(bytes(range(256)) * 8), "text": _weights(b"state_dict: {}"),
    "pickled-payload": _weights(blob={"state_dict": {}, "meta": _Payload()}),
    "no-meta": _weights(blob={"state_dict": {}}), "list": _weights(blob=[1, 2, 3]),
    "other-architecture": _weights(blob={"state_dict": {}, "meta": {"format": "cellpose6d-estimator", "architecture": "x"}}),
    "wrong-format": _weights(blob={"state_dict": {}, "meta": {"format": "refiner"}}),
    "empty-state": lambda ctx: _weights(blob={**_shipped_blob(), "state_dict": {}})(ctx),
    "refiner-for-estimator": lambda ctx: cp.registry.create(
        "estimator", "pixelfusion-rgbd", weights=str(cp.config.WEIGHTS_DIR / "pixelfusion-rgbd-refiner.pt")),
    "other-modality": lambda ctx: cp.registry.create(
        "estimator", "pixelfusion-rgbd", weights=str(cp.config.WEIGHTS_DIR / "pixelfusion-depth.pt")),
})


def _shipped_blob() -> dict:
    return torch.load(cp.config.WEIGHTS_DIR / "pixelfusion-rgbd.pt", map_location="cpu", weights_only=True)


# ------------------------------------------------------------------------- command line
def _cli(*argv):
    """Run the CLI; return (exit code, stderr). A typed error exits 2 naming its type."""
    def run(ctx):
        err, out = io.StringIO(), io.StringIO()
        args = [str(a).format(tmp=ctx.tmp, cell=CELL_YAML) for a in argv]
        with redirect_stderr(err), redirect_stdout(out):
            rc = main(args)
        return rc, err.getvalue()
    run.cli = True
    return run


def _prep(fn, cli_fn):
    def run(ctx):
        fn(ctx)
        return cli_fn(ctx)
    run.cli = True
    return run


def _depth_png(ctx, channels: int = 1, value: int = 790) -> Path:
    p = ctx.tmp / "depth.png"
    img = np.full((H, W), value, np.uint16) if channels == 1 else np.full((H, W, 3), 100, np.uint8)
    cv2.imwrite(str(p), img)
    return p


_EST = ("estimate", "--depth", "{tmp}/depth.png", "--cell", "{cell}", "--objects", "hex_nut",
        "--estimator", "fpfh", "--refiner", "icp-p2l")
cases("cli", OutputError, {
    "predict-out-exists": _prep(lambda ctx: _write(ctx.tmp / "r.csv", "x"),
                                _cli("predict", "--dataset", "{tmp}/missing", "--out", "{tmp}/r.csv")),
    "predict-out-is-dir": _cli("predict", "--dataset", "{tmp}/missing", "--out", "{tmp}"),
    "predict-out-parent-file": _prep(lambda ctx: _write(ctx.tmp / "f", "x"),
                                     _cli("predict", "--dataset", "{tmp}/missing", "--out", "{tmp}/f/r.csv")),
    "estimate-out-is-file": _prep(lambda ctx: (_depth_png(ctx), _write(ctx.tmp / "o", "x")), _cli(*_EST, "--out", "{tmp}/o")),
    "demo-out-is-file": _prep(lambda ctx: _write(ctx.tmp / "o", "x"), _cli("demo", "--out", "{tmp}/o")),
})
cases("cli", DatasetError, {
    "predict-gt-without-scene-gt": _prep(lambda ctx: _scene(ctx, gt=False),
                                         _cli("predict", "--dataset", "{tmp}/ds", "--masks", "gt", "--objects",
                                              "builtin", "--out", "{tmp}/r.csv")),
    "predict-gt-without-masks": _prep(lambda ctx: _scene(ctx, masks=False),
                                      _cli("predict", "--dataset", "{tmp}/ds", "--masks", "gt", "--objects",
                                           "builtin", "--out", "{tmp}/r.csv")),
    "predict-missing-dataset": _cli("predict", "--dataset", "{tmp}/missing", "--out", "{tmp}/r.csv"),
})
cases("cli", InputError, {
    "estimate-missing-depth": _cli(*_EST),
    "estimate-3-channel-depth": _prep(lambda ctx: _depth_png(ctx, channels=3), _cli(*_EST)),
    "estimate-depth-not-png": _prep(lambda ctx: _write(ctx.tmp / "depth.png", "text"), _cli(*_EST)),
})
cases("cli", UnitsError, {
    "estimate-depth-scale-m": _prep(lambda ctx: _depth_png(ctx), _cli(*_EST, "--depth-scale", "1.0")),
    "estimate-depth-scale-0.1mm": _prep(lambda ctx: _depth_png(ctx), _cli(*_EST, "--depth-scale", "0.0001")),
    "estimate-depth-scale-cm": _prep(lambda ctx: _depth_png(ctx), _cli(*_EST, "--depth-scale", "0.01")),
})
cases("cli", ConfigError, {
    "estimate-cell-unknown-key": _prep(lambda ctx: (_depth_png(ctx), _write(ctx.tmp / "c.yaml", yaml.safe_dump(
        {**BASE_CELL, "T_base_camera": BASE_CELL["T_base_cam"]}))), _cli(*_EST[:4], "{tmp}/c.yaml", *_EST[5:])),
    "estimate-config-unknown-key": _prep(lambda ctx: (_depth_png(ctx), _write(ctx.tmp / "p.yaml", "refiner: icp-p2l\nrefinr: x\n")),
                                         _cli(*_EST, "--config", "{tmp}/p.yaml")),
    "estimate-unknown-estimator": _prep(lambda ctx: _depth_png(ctx), _cli(*_EST[:-4], "--estimator", "ppf")),
    "estimate-missing-cell": _prep(lambda ctx: _depth_png(ctx), _cli(*_EST[:3], "--cell", "{tmp}/none.yaml", *_EST[5:])),
})
cases("cli", UnknownObjectError, {
    "estimate-unknown-part": _prep(lambda ctx: _depth_png(ctx), _cli(*_EST[:5], "--objects", "hex_nut,wing_nut", *_EST[7:])),
})


# ------------------------------------------------------------------------- the test
class Ctx:
    """Shared, cheap-to-call pipelines (stages are built once per module) and a fresh tmp dir."""

    def __init__(self, lib, pipes, tmp: Path) -> None:
        self.lib, self.tmp = lib, tmp
        self.cfg = PipelineConfig.from_dict(_classical_dict())
        self._pipe, self._nocell, self._gt = pipes

    def pipe(self, frame):
        return self._pipe(frame)

    def pipe_nocell(self, frame):
        return self._nocell(frame)

    def gt_pipe(self, frame, given):
        return self._gt(frame, instances=given)


@pytest.fixture(scope="module")
def shared():
    lib = load_builtin().subset(["hex_nut", "flange"])
    cfg = PipelineConfig.from_dict(_classical_dict())
    auto = cfg.replace(segmenter="classical")
    return lib, (cp.Pipeline(lib, default_cell(), auto), cp.Pipeline(lib, None, auto), cp.Pipeline(lib, default_cell(), cfg))


def test_corpus_is_large_and_names_are_unique():
    names = [c[0] for c in CASES]
    assert len(names) >= 200, len(names)
    assert len(set(names)) == len(names), sorted({n for n in names if names.count(n) > 1})


@pytest.mark.parametrize("name,fn,expected", CASES, ids=[c[0] for c in CASES])
def test_bad_input_raises_typed_error(name, fn, expected, shared, tmp_path):
    ctx = Ctx(shared[0], shared[1], tmp_path)
    if getattr(fn, "cli", False):
        rc, err = fn(ctx)
        assert rc == 2, f"{name}: exit code {rc}, expected 2 ({expected.__name__}); stderr: {err[-300:]}"
        assert f"error: {expected.__name__}:" in err, f"{name}: expected {expected.__name__}, got: {err[-300:]}"
        return
    try:
        out = fn(ctx)
    except expected as e:
        assert str(e).strip(), f"{name}: {expected.__name__} without a message"
        return
    except Exception as e:  # noqa: BLE001 - an untyped or wrongly typed error fails the case
        pytest.fail(f"{name}: expected {expected.__name__}, got {type(e).__name__}: {e}")
    pytest.fail(f"{name}: expected {expected.__name__}, accepted silently (returned {type(out).__name__})")
