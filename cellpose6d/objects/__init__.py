"""Object library: models, built-in parts, import of meshes and BOP model folders, grasps."""
from .model import ContinuousSymmetry, GraspSet, ObjectLibrary, ObjectModel

__all__ = ["ContinuousSymmetry", "GraspSet", "ObjectLibrary", "ObjectModel"]
