"""Checkpoints of learned stages: ``torch.save({"state_dict", "meta", ...})``, read back with
``torch.load(weights_only=True)`` only (no pickled code is ever executed).

``meta`` is JSON-able (str, int, float, bool, None, lists, dicts): the architecture name,
the network class and its constructor kwargs, the modality, the object names / BOP ids /
diameters (m) the output heads belong to, the crop settings, the training config and the
final validation figures. Everything a loader must check is in ``meta``.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from .errors import CheckpointError

FORMAT_ESTIMATOR = "cellpose6d-crop-net/1"
FORMAT_REFINER = "cellpose6d-refiner/1"


def _jsonable(meta: dict[str, Any]) -> dict[str, Any]:
    """Round-trip through JSON so that only plain types go into the file (tuples -> lists)."""
    try:
        return json.loads(json.dumps(meta))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint meta must be JSON-able (str/int/float/bool/None/list/dict): {e}") from e


def save_checkpoint(path: str | Path, state_dict: dict[str, torch.Tensor], meta: dict[str, Any],
                    **extra: Any) -> Path:
    """Write ``{"state_dict", "meta", **extra}`` atomically (tmp file + rename). ``extra`` holds
    resume state (optimizer state_dict, epoch, history), all weights_only-loadable."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    blob = {"state_dict": {k: v.detach().cpu() for k, v in state_dict.items()}, "meta": _jsonable(meta)}
    blob.update(extra)
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, fmt: str | None = None, architecture: str | None = None,
                    modality: str | None = None) -> dict[str, Any]:
    """Read a checkpoint and check what it is for.

    Raises CheckpointError when the file is missing or unreadable, or when its format,
    architecture or modality differs from the expected one (each ``None`` = not checked).
    Returns the dict with ``state_dict`` and ``meta`` (and any resume entries).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"weights file {str(path)!r} does not exist; train one with `cellpose6d train ...` "
                              "or pass the path of an existing checkpoint")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means "not our checkpoint"
        raise CheckpointError(f"{path}: not a readable cellpose6d checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(blob, dict) or "state_dict" not in blob or "meta" not in blob:
        raise CheckpointError(f"{path}: expected a dict with 'state_dict' and 'meta' (a cellpose6d checkpoint)")
    meta = blob["meta"]
    if fmt is not None and meta.get("format") != fmt:
        raise CheckpointError(f"{path}: checkpoint format is {meta.get('format')!r}, expected {fmt!r}")
    if architecture is not None and meta.get("architecture") != architecture:
        raise CheckpointError(f"{path}: checkpoint is for architecture {meta.get('architecture')!r}, "
                              f"expected {architecture!r}")
    if modality is not None and meta.get("modality") != modality:
        raise CheckpointError(f"{path}: checkpoint is for modality {meta.get('modality')!r}, expected {modality!r}")
    return blob


def fingerprint(path: str | Path) -> str:
    """sha256 (first 16 hex digits) of a file: ties a refiner to the estimator it was trained on."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def state_fingerprint(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 (16 hex) of a state_dict's tensors (names + bytes), independent of the file."""
    h = hashlib.sha256()
    for k in sorted(state_dict):
        h.update(k.encode())
        h.update(state_dict[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def load_state_strict(module: torch.nn.Module, state_dict: dict[str, torch.Tensor], where: str) -> None:
    """``load_state_dict(strict=True)`` with a CheckpointError naming the mismatch."""
    try:
        module.load_state_dict(state_dict, strict=True)
    except RuntimeError as e:
        msg = str(e).splitlines()[0:3]
        raise CheckpointError(f"{where}: weights do not fit the network ({' '.join(msg)}); "
                              "the checkpoint is for another architecture or other sizes") from e
