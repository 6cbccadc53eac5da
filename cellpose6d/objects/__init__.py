"""Object library: models, built-in parts, import of meshes and BOP model folders, grasps."""
from .model import ContinuousSymmetry, GraspSet, ObjectLibrary, ObjectModel
from .library import build_builtin, build_model, load_builtin, load_library, mesh_diameter

__all__ = ["ContinuousSymmetry", "GraspSet", "ObjectLibrary", "ObjectModel", "build_builtin", "build_model",
           "load_builtin", "load_library", "mesh_diameter"]
