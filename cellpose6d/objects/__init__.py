"""Object library: models, built-in parts, import of meshes and BOP model folders, grasps."""
from .model import ContinuousSymmetry, GraspSet, ObjectLibrary, ObjectModel
from .meshes import build_model, mesh_diameter
from .library import (build_builtin, export_bop, import_mesh, load_bop_models, load_builtin,
                      load_library, parse_symmetry)
from .grasps import ensure_grasps, sample_antipodal_grasps

__all__ = ["ContinuousSymmetry", "GraspSet", "ObjectLibrary", "ObjectModel", "build_builtin", "build_model",
           "ensure_grasps", "export_bop", "import_mesh", "load_bop_models", "load_builtin", "load_library",
           "mesh_diameter", "parse_symmetry", "sample_antipodal_grasps"]
