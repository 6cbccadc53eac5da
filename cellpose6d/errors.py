"""Typed errors. Every message says what was wrong and what was expected."""
from __future__ import annotations


class CellPoseError(Exception):
    """Base class of all cellpose6d errors."""


class InputError(CellPoseError, ValueError):
    """An input array or value has the wrong dtype, shape or content (NaN, empty, ...)."""


class UnitsError(InputError):
    """Values are in implausible units (e.g. depth in mm passed as metres)."""


class IntrinsicsError(InputError):
    """Camera intrinsics do not match the image or are not a valid pinhole matrix."""


class ModelError(CellPoseError, ValueError):
    """An object mesh is broken (empty, not watertight, degenerate) or metadata is inconsistent."""


class UnknownObjectError(CellPoseError, KeyError):
    """An object name or id is not in the library / not known to a network."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else "unknown object"


class ConfigError(CellPoseError, ValueError):
    """A config or cell file is missing keys or has invalid values."""


class DatasetError(CellPoseError, ValueError):
    """A dataset folder is not BOP format or its JSON is malformed."""


class CheckpointError(CellPoseError, ValueError):
    """A weights file is missing, for another architecture, or for other objects."""


class StageError(CellPoseError, RuntimeError):
    """A pipeline stage could not run (e.g. needs RGB but the frame has none)."""


class ConcurrencyError(CellPoseError, RuntimeError):
    """One Pipeline was called from two threads at once (use one Pipeline per thread)."""


class OutputError(CellPoseError, OSError):
    """An output path cannot be written (exists already, is a folder where a file is expected,
    or its parent is a file); checked before the work starts."""
