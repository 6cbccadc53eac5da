"""Pure array geometry: poses, back-projection, normals, sampling, least squares, rotations, symmetry."""
from .transforms import backproject, invert, make_pose, transform_points

__all__ = ["backproject", "invert", "make_pose", "transform_points"]
