"""Segmenter interface: Frame -> list[Instance]."""
from __future__ import annotations

from abc import ABC, abstractmethod

from ..objects.model import ObjectLibrary
from ..types import Frame, Instance


class Segmenter(ABC):
    """Finds object instances in a frame.

    ``given`` carries externally supplied instances (a user's detector, or ground-truth masks
    in evaluation); segmenters that do not use them ignore it.

    Capabilities (class attributes): ``uses_device`` (takes a ``device`` parameter: the
    Pipeline passes its configured device), ``trainable`` (``cellpose6d train`` trains it).
    """

    name: str = "segmenter"
    uses_device: bool = False
    trainable: bool = False

    @abstractmethod
    def segment(self, frame: Frame, library: ObjectLibrary, cell=None,
                given: list[Instance] | None = None) -> list[Instance]:
        ...
