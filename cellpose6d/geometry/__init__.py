"""Pure array geometry: poses, back-projection, normals, sampling, least squares, rotations, symmetry."""
from .kabsch import kabsch, kabsch_pose, kabsch_torch, umeyama
from .normals import (depth_to_normal_angle_image, fill_depth_holes, normal_angle_image, normal_angles,
                      normals_from_depth)
from .rotations import (axis_angle_to_matrix, geodesic_angle, geodesic_angle_torch, matrix_to_axis_angle,
                        matrix_to_quat, matrix_to_quat_torch, matrix_to_rot6d, matrix_to_rot6d_torch,
                        perturb_pose, perturb_rotation, project_to_so3, quat_multiply, quat_to_matrix,
                        quat_to_matrix_torch, random_rotations, random_unit_vectors, rot6d_to_matrix,
                        rot6d_to_matrix_torch, rotation_about_axis, skew)
from .sampling import farthest_point_sampling
from .symmetry import closest_symmetric_pose, symmetric_pose_distance, symmetry_transforms
from .transforms import backproject, invert, make_pose, project, transform_points

__all__ = [
    "backproject", "invert", "make_pose", "transform_points", "project", "farthest_point_sampling",
    "normals_from_depth", "normal_angles", "normal_angle_image", "depth_to_normal_angle_image", "fill_depth_holes",
    "kabsch", "kabsch_pose", "umeyama", "kabsch_torch",
    "quat_to_matrix", "matrix_to_quat", "quat_multiply", "axis_angle_to_matrix", "matrix_to_axis_angle",
    "rotation_about_axis", "rot6d_to_matrix", "matrix_to_rot6d", "geodesic_angle", "project_to_so3", "skew",
    "random_rotations", "random_unit_vectors", "perturb_rotation", "perturb_pose",
    "quat_to_matrix_torch", "matrix_to_quat_torch", "rot6d_to_matrix_torch", "matrix_to_rot6d_torch",
    "geodesic_angle_torch",
    "symmetry_transforms", "symmetric_pose_distance", "closest_symmetric_pose",
]
