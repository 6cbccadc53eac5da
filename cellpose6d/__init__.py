"""cellpose6d: 6D poses and collision-free grasps of parts in a bin, from a depth/RGB-D frame.

>>> import cellpose6d as cp                                     # doctest: +SKIP
>>> results = cp.estimate_and_refine(frame, objects="builtin", cell="calibration/example_cell.yaml")  # doctest: +SKIP
"""
import os as _os

# Before torch / Open3D load their OpenMP runtimes: idle OpenMP workers that spin-wait steal
# the cores of the other processes of a small cell PC (measured: two 1-thread trainings on 2
# cores took >240 s instead of 36 s for 50 steps with the default active wait). A user's own setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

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
