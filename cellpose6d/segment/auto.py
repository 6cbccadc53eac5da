"""The product's segmenter: the centre-voting network when its weights fit, else classical.

Per call it picks ``centervote-rgbd`` (frame has RGB) or ``centervote-depth`` when shipped
weights were trained on exactly the library's objects, and the classical segmenter otherwise
(a user's own meshes without trained segmenter weights, a subset of the built-in parts, or no
weights). The choice is written into ``last_notes`` so a result can be traced to it.
Naming ``centervote-*`` explicitly instead raises ``CheckpointError`` on a library the
weights do not fit.
"""
from __future__ import annotations

from ..objects.model import ObjectLibrary
from ..types import Frame, Instance
from .base import Segmenter
from .centervote import CenterVoteSegmenter, weights_fit_library
from .classical import ClassicalSegmenter


class AutoSegmenter(Segmenter):
    """Args: ``threads``: torch threads for the network (0 = leave torch's setting, which the
    Pipeline sets from its config; torch's count is process-wide, so changing it per call
    would race with other Pipelines' threads); ``classical``: keyword parameters of the
    classical segmenter used as fallback."""

    name = "auto"

    def __init__(self, threads: int = 0, classical: dict | None = None) -> None:
        self.threads = int(threads)
        self.classical = ClassicalSegmenter(**(classical or {}))
        # (id(library), modality) -> network segmenter or None; the library is held to keep
        # its id from being reused while the entry lives.
        self._chosen: dict[tuple[int, str], tuple[ObjectLibrary, Segmenter | None]] = {}
        self.last_notes: list[str] = []

    def choose(self, frame: Frame, library: ObjectLibrary) -> Segmenter:
        """The segmenter this frame and library get (built once per library and modality)."""
        modality = "rgbd" if frame.rgb is not None else "depth"
        key = (id(library), modality)
        ent = self._chosen.get(key)
        if ent is None or ent[0] is not library:
            net = (CenterVoteSegmenter(modality, threads=self.threads)
                   if weights_fit_library(library, modality) else None)
            ent = (library, net)
            self._chosen[key] = ent
        return ent[1] if ent[1] is not None else self.classical

    def segment(self, frame: Frame, library: ObjectLibrary, cell=None,
                given: list[Instance] | None = None) -> list[Instance]:
        seg = self.choose(frame, library)
        out = seg.segment(frame, library, cell, given=given)
        self.last_notes = [f"segmenter: {seg.name}"] + list(getattr(seg, "last_notes", []))
        return out
