"""cellpose6d: 6D poses and collision-free grasps of parts in a bin, from a depth/RGB-D frame.

>>> import cellpose6d as cp                                     # doctest: +SKIP
>>> results = cp.estimate_and_refine(frame, objects="builtin", cell="calibration/example_cell.yaml")  # doctest: +SKIP
"""
from .cell import Cell
from .config import PipelineConfig, StageConfig
from .errors import (CellPoseError, CheckpointError, ConfigError, DatasetError, InputError, IntrinsicsError,
                     ModelError, StageError, UnitsError, UnknownObjectError)
from .objects.model import ObjectLibrary, ObjectModel
from .pipeline import Pipeline, estimate_and_refine
from .types import CameraIntrinsics, Frame, Grasp, Hypothesis, Instance, PoseResult, RefineFit, VerifyScores

__version__ = "0.1.0"

__all__ = [
    "CameraIntrinsics", "Cell", "CellPoseError", "CheckpointError", "ConfigError", "DatasetError", "Frame", "Grasp",
    "Hypothesis", "InputError", "Instance", "IntrinsicsError", "ModelError", "ObjectLibrary", "ObjectModel",
    "Pipeline", "PipelineConfig", "PoseResult", "RefineFit", "StageConfig", "StageError", "UnitsError",
    "UnknownObjectError", "VerifyScores", "estimate_and_refine",
]
