"""Undistortion of frames before the pipeline (the one place lens distortion is handled).

A frame whose intrinsics carry ``dist`` is remapped to the pinhole camera with the same
``K`` and size: RGB bilinearly, depth and instance masks nearest-neighbour, so a depth
value is always one the sensor measured -- never a blend of a foreground and a background
pixel across an edge. Pixels whose source lies outside the image become depth 0
(missing) / black. The camera frame is unchanged (no rectifying rotation), so poses found
in the undistorted frame are poses in the physical camera frame.
"""
from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import cv2
import numpy as np

from ..types import CameraIntrinsics, Frame, Instance


@lru_cache(maxsize=8)
def _maps(K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    # For each pinhole pixel, the distorted pixel it comes from (float maps: exact nearest).
    return cv2.initUndistortRectifyMap(K.K, np.asarray(K.dist), None, K.K, (K.width, K.height), cv2.CV_32FC1)


def pinhole(K: CameraIntrinsics) -> CameraIntrinsics:
    """The same camera without distortion."""
    return replace(K, dist=None)


def undistort_image(img: np.ndarray, K: CameraIntrinsics, nearest: bool = False) -> np.ndarray:
    """Remap one (H, W[, C]) image of camera ``K`` (with ``dist``) to its pinhole image."""
    if K.dist is None:
        return img
    mx, my = _maps(K)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    if img.dtype == bool:
        return cv2.remap(img.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    return cv2.remap(img, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def frame_distortion(frame: Frame, cell_intrinsics: CameraIntrinsics | None) -> CameraIntrinsics | None:
    """The distorted camera model that applies to ``frame``: its own intrinsics when they
    carry ``dist``; else the cell camera's when the frame has the cell's K and size (a frame
    from the cell's camera); None when the frame is already pinhole."""
    K = frame.intrinsics
    if K.dist is not None:
        return K
    if cell_intrinsics is not None and cell_intrinsics.dist is not None and \
            np.allclose(K.K, cell_intrinsics.K) and (K.width, K.height) == (cell_intrinsics.width, cell_intrinsics.height):
        return cell_intrinsics
    return None


def undistort_frame(frame: Frame, K: CameraIntrinsics,
                    instances: list[Instance] | None = None) -> tuple[Frame, list[Instance] | None]:
    """Pinhole version of ``frame`` (taken by camera ``K`` with distortion) and of the given
    instance masks (nearest-neighbour)."""
    depth = None if frame.depth is None else undistort_image(frame.depth, K, nearest=True)
    rgb = None if frame.rgb is None else undistort_image(frame.rgb, K)
    out = Frame(depth=depth, intrinsics=pinhole(K), rgb=rgb, T_base_cam=frame.T_base_cam, frame_id=frame.frame_id)
    if instances is not None:
        instances = [replace(i, mask=undistort_image(np.asarray(i.mask, bool), K, nearest=True)) for i in instances]
    return out, instances
