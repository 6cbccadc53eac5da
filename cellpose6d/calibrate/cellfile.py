"""Merge calibration results into a cell YAML file.

A step's values (``camera`` for intrinsics; ``T_base_cam`` or ``T_tcp_cam`` for hand-eye;
``depth_camera`` for registration) are written into the file, every other key is kept.
A value already in the file is never replaced by a different one unless ``force`` is set.
A new file takes the gripper, bin and table geometry of :func:`cellpose6d.cell.default_cell`
(edit them for the real cell). ``calibration`` records, per step, the date, the residuals and
the command, with ``date`` and ``rms_px`` of the latest step at the top::

    calibration:
      date: '2026-01-01T12:00:00Z'
      rms_px: 0.11
      residuals: {intrinsics: {...}, handeye: {...}}
      command: {intrinsics: 'cellpose6d calibrate intrinsics ...', handeye: '...'}

The merged file is parsed with :class:`cellpose6d.cell.Cell` before it is written, so a
written cell file always loads.
"""
from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..cell import Cell, default_cell
from ..errors import ConfigError
from ..yamlio import read_yaml_mapping

HEADER = ("# Grasp cell. Units: metres; T_* are 4x4 row-major poses T_a_b (maps frame-b points to frame a).\n"
          "# camera.dist: OpenCV order (k1, k2, p1, p2, k3[, k4, k5, k6]). Written by cellpose6d calibrate.\n")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    try:
        return bool(np.allclose(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), rtol=1e-9, atol=1e-12))
    except (TypeError, ValueError):
        return a == b


def _plain(v: Any) -> Any:
    """numpy -> plain Python for yaml.safe_dump."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    return v


def new_cell_dict() -> dict:
    """Geometry of the default cell without camera or hand-eye (those come from calibration)."""
    d = default_cell().to_dict()
    d.pop("camera", None)
    d.pop("T_base_cam", None)
    return d


def camera_dict(K) -> dict:
    """``camera`` section of a CameraIntrinsics (K, width, height[, dist])."""
    d = {"K": K.K.tolist(), "width": int(K.width), "height": int(K.height)}
    if K.dist is not None:
        d["dist"] = [float(x) for x in K.dist]
    return d


def merge_cell(path: str | Path, values: dict[str, Any], step: str, residuals: dict, command: str,
               rms_px: float | None = None, force: bool = False, base: dict | None = None) -> dict:
    """Merge one calibration step into the cell file at ``path`` and write it.

    Args:
        values: top-level keys to set, e.g. ``{"camera": camera_dict(K)}``.
        step: "intrinsics" | "handeye" | "register" (names the record under ``calibration``).
        residuals: plain numbers describing the step's quality.
        command: the command line that produced it.
        rms_px: reprojection RMS to record at the top of ``calibration`` (if any).
        force: replace values that differ from those already in the file.
        base: starting dict for a new file (default :func:`new_cell_dict`).
    Returns the written dict. Raises ConfigError (nothing written) when an existing value
    would change without ``force``, or the result is not a loadable cell.
    """
    path = Path(path)
    if path.exists():
        data = read_yaml_mapping(path, "cell file")
    else:
        data = dict(base) if base is not None else new_cell_dict()
    values = _plain(values)
    clash = [k for k, v in values.items() if data.get(k) is not None and not _same(data[k], v)]
    if clash and not force:
        raise ConfigError(f"cell file {path} already holds {', '.join(clash)} with other values; refusing to "
                          "overwrite them: pass --force to replace, or write to a new cell file")
    data.update(values)
    now = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    cal = dict(data.get("calibration") or {})
    cal["date"] = now
    if rms_px is not None:
        cal["rms_px"] = round(float(rms_px), 4)
    cal["residuals"] = {**(cal.get("residuals") or {}), step: _plain(residuals)}
    cal["command"] = {**(cal.get("command") or {}), step: command}
    data["calibration"] = cal
    order = ["name", "camera", "T_base_cam", "T_tcp_cam", "depth_camera"]
    data = {**{k: data[k] for k in order if k in data}, **{k: v for k, v in data.items() if k not in order}}
    data["calibration"] = data.pop("calibration")
    Cell.from_dict(data, where=str(path))  # a written cell file always loads
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(HEADER + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120))
    return data
