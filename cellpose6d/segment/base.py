"""Segmenter interface: Frame -> list[Instance]."""
from __future__ import annotations

from abc import ABC, abstractmethod

from ..objects.model import ObjectLibrary
from ..types import Frame, Instance


class Segmenter(ABC):
    """Finds object instances in a frame.

    ``given`` carries externally supplied instances (a user's detector, or ground-truth masks
    in evaluation); segmenters that do not use them ignore it.
    """

    name: str = "segmenter"

    @abstractmethod
    def segment(self, frame: Frame, library: ObjectLibrary, cell=None,
                given: list[Instance] | None = None) -> list[Instance]:
        ...
