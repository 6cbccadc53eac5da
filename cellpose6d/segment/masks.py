"""Externally given masks (a user's detector, or ground-truth masks in evaluation) -> Instances.

Accepted ``given`` items (mixed freely):
- ``Instance`` (kept, mask validated; ``obj_ids`` as given),
- anything with ``mask_visib`` (or ``mask``) and ``obj_id`` attributes, e.g. a BOP
  ``GTInstance``: the integer id is looked up in the library and becomes its name,
- a (H, W) bool/0-1 array (class unknown: ``obj_ids = []``),
- a (mask, obj) pair with obj a library name or integer id,
A (K, H, W) stack or an integer label image is rejected rather than guessed: pass a list.

Masks can be eroded (depth at object borders mixes foreground and background) and masks with
too few valid depth pixels are dropped; each drop is recorded in ``last_notes`` (and logged),
so a caller can report why an instance is missing.
"""
from __future__ import annotations

import logging

import cv2
import numpy as np

from ..errors import InputError, StageError
from ..objects.model import ObjectLibrary
from ..types import Frame, Instance
from .base import Segmenter

log = logging.getLogger(__name__)


class GivenMasksSegmenter(Segmenter):
    """Args:
        erode_px: erode each mask by a disk of this radius (pixels) before use; 0 = off.
            A mask that erosion would empty is kept un-eroded.
        min_depth_px: drop a mask with fewer valid-depth pixels than this (needs depth).
        source: label written into ``Instance.source`` for masks that do not carry one.
    """

    name = "given"

    def __init__(self, erode_px: int = 0, min_depth_px: int = 30, source: str = "given") -> None:
        if erode_px < 0:
            raise InputError(f"erode_px must be >= 0, got {erode_px}")
        if min_depth_px < 0:
            raise InputError(f"min_depth_px must be >= 0, got {min_depth_px}")
        self.erode_px, self.min_depth_px, self.source = int(erode_px), int(min_depth_px), source
        self.last_notes: list[str] = []

    def segment(self, frame: Frame, library: ObjectLibrary, cell=None,
                given: list | None = None) -> list[Instance]:
        """Instances (one per usable given mask, ``instance_id`` kept from an Instance / BOP
        ``gt_index``, else the position in ``given``). Raises StageError without ``given``."""
        self.last_notes = []
        if given is None:
            raise StageError(f"segmenter {self.name!r} needs externally given masks (given=...), got none; "
                             "use the 'classical' segmenter to find instances from depth alone")
        out: list[Instance] = []
        for i, g in enumerate(given):
            inst = self._to_instance(g, i, frame, library)
            if self.erode_px > 0:
                er = _erode(inst.mask, self.erode_px)
                if er.any():
                    inst.mask = er
            if frame.depth is not None and self.min_depth_px > 0:
                n = int(np.count_nonzero(frame.depth[inst.mask] > 0))
                if n < self.min_depth_px:
                    what = ",".join(inst.obj_ids) or "unknown object"
                    note = (f"instance {inst.instance_id} ({what}): {n} valid depth pixels "
                            f"(< {self.min_depth_px}); dropped")
                    self.last_notes.append(note)
                    log.info(note)
                    continue
            out.append(inst)
        return out

    def _to_instance(self, g, i: int, frame: Frame, library: ObjectLibrary) -> Instance:
        if isinstance(g, Instance):
            inst = Instance(mask=_check_mask(g.mask, frame, i), obj_ids=list(g.obj_ids), score=g.score,
                            source=g.source or self.source, instance_id=g.instance_id,
                            obj_probs=list(g.obj_probs))  # a detector's class probabilities, as the segmenter's
            for o in inst.obj_ids:
                library[o]  # unknown names raise UnknownObjectError now, not in a later stage
            return inst
        mask_attr = getattr(g, "mask_visib", None)
        if mask_attr is None:
            mask_attr = getattr(g, "mask", None)
        if hasattr(g, "obj_id") and (hasattr(g, "mask_visib") or hasattr(g, "mask")):
            name = library[int(g.obj_id)].name if isinstance(g.obj_id, (int, np.integer)) else library[g.obj_id].name
            return Instance(mask=_check_mask(mask_attr, frame, i), obj_ids=[name], score=1.0,
                            source=self.source, instance_id=int(getattr(g, "gt_index", i)))
        if isinstance(g, tuple) and len(g) == 2:
            m, o = g
            name = library[int(o)].name if isinstance(o, (int, np.integer)) else library[o].name
            return Instance(mask=_check_mask(m, frame, i), obj_ids=[name], source=self.source, instance_id=i)
        if isinstance(g, np.ndarray):
            return Instance(mask=_check_mask(g, frame, i), obj_ids=[], source=self.source, instance_id=i)
        raise InputError(f"given[{i}] is a {type(g).__name__}; expected an Instance, a GTInstance-like object "
                         "(mask_visib + obj_id), a (H, W) mask or a (mask, obj) pair")


def _check_mask(m, frame: Frame, i: int) -> np.ndarray:
    if m is None:
        raise InputError(f"given[{i}] has no mask; expected a (H, W) bool array")
    m = np.asarray(m)
    if m.ndim != 2:
        raise InputError(f"given[{i}] mask must be (H, W), got shape {m.shape} (pass a list of masks, not a stack)")
    if m.shape != frame.shape:
        raise InputError(f"given[{i}] mask is {m.shape[1]}x{m.shape[0]} (WxH) but the frame is "
                         f"{frame.shape[1]}x{frame.shape[0]}")
    if m.dtype != bool:
        if m.dtype.kind not in "uif" or not np.isin(np.unique(m), [0, 1, 255]).all():
            raise InputError(f"given[{i}] mask must be bool or 0/1 (0/255), got values {np.unique(m)[:5]}...")
        m = m > 0
    return m


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.erode(mask.astype(np.uint8), k).astype(bool)
