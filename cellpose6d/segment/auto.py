"""The product's segmenter: the centre-voting network when its weights fit, else classical.

Per call it picks ``centervote-rgbd`` (frame has RGB) or ``centervote-depth`` when shipped
weights were trained on every object of the library (all the built-in parts, or some of them:
a bin known to hold those; the network then classes its clusters among them), and the
classical segmenter otherwise (a user's own meshes without trained segmenter weights, or no
weights). The choice is written into ``last_notes`` so a result can be traced to it.
Naming ``centervote-*`` explicitly instead raises ``CheckpointError`` on a library the
weights do not fit.
"""
from __future__ import annotations

from .. import registry
from ..errors import CheckpointError, ConfigError
from ..nn.onnx_backend import check_backend
from ..objects.model import ObjectLibrary
from ..types import Frame, Instance
from .base import Segmenter
from .centervote import CenterVoteSegmenter, default_weights
from .classical import ClassicalSegmenter


# network parameters the auto segmenter sets itself
_OWN = ("modality", "threads", "backend", "weights")


class AutoSegmenter(Segmenter):
    """Args: ``threads``: torch threads for the network (0 = leave torch's setting, which the
    Pipeline sets from its config; torch's count is process-wide, so changing it per call
    would race with other Pipelines' threads); ``classical``: keyword parameters of the
    classical segmenter used as fallback; ``backend``: "torch" or "onnx" for the network
    (:class:`~cellpose6d.segment.centervote.CenterVoteSegmenter`); ``network``: further keyword
    parameters of the network segmenter (e.g. ``mirror``, ``input_size``)."""

    name = "auto"

    def __init__(self, threads: int = 0, classical: dict | None = None, backend: str = "torch",
                 network: dict | None = None) -> None:
        self.threads = int(threads)
        self.backend = check_backend(backend, "auto segmenter")
        self.classical = ClassicalSegmenter(**(classical or {}))
        self.network = dict(network or {})
        for k in _OWN:
            if k in self.network:
                raise ConfigError(f"auto segmenter: network parameter {k!r} is not settable here "
                                  "(the modality follows the frame, threads and backend are the auto segmenter's own, "
                                  "the weights are the shipped ones)")
        # checked here, not when the network is first built inside a call
        settable = (registry.accepted_params(CenterVoteSegmenter) or set()) - set(_OWN)
        unknown = sorted(set(self.network) - settable)
        if unknown:
            raise ConfigError(f"auto segmenter: unknown network parameter(s) {unknown}; accepted: {sorted(settable)}")
        # modality -> the network segmenter of the shipped weights (None: none readable),
        # loaded on first use; whether it fits a library is a check of its object names.
        self._nets: dict[str, CenterVoteSegmenter | None] = {}
        self.last_notes: list[str] = []

    def choose(self, frame: Frame, library: ObjectLibrary) -> Segmenter:
        """The segmenter this frame and library get (the network is loaded once per modality)."""
        modality = "rgbd" if frame.rgb is not None else "depth"
        if modality not in self._nets:
            try:
                self._nets[modality] = (CenterVoteSegmenter(modality, threads=self.threads, backend=self.backend,
                                                            **self.network)
                                        if default_weights(modality).is_file() else None)
            except CheckpointError:  # unreadable or another format: the classical segmenter serves
                self._nets[modality] = None
        net = self._nets[modality]
        return net if net is not None and net.fits(library) else self.classical

    def segment(self, frame: Frame, library: ObjectLibrary, cell=None,
                given: list[Instance] | None = None) -> list[Instance]:
        seg = self.choose(frame, library)
        out = seg.segment(frame, library, cell, given=given)
        self.last_notes = [f"segmenter: {seg.name}"] + list(getattr(seg, "last_notes", []))
        return out
