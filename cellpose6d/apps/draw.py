"""Overlays a person looks at: model contours, object axes and grasp markers on the image,
and a PLY of the observed scene with the posed models."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import trimesh

from ..geometry.transforms import backproject, project, transform_points
from ..objects.model import ObjectLibrary
from ..render.raycast import render_depth
from ..types import Frame, PoseResult

_PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
            (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]


def base_image(frame: Frame) -> np.ndarray:
    """(H, W, 3) uint8 RGB to draw on: the frame's RGB, else its depth as a grey image."""
    if frame.rgb is not None:
        return frame.rgb.copy()
    d = frame.depth
    valid = d > 0
    img = np.zeros(d.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        img[valid] = np.clip(255 * (1 - (d[valid] - lo) / max(hi - lo, 1e-6)), 30, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def draw_results(frame: Frame, results: list[PoseResult], library: ObjectLibrary,
                 max_grasps: int = 3) -> np.ndarray:
    """(H, W, 3) uint8 RGB overlay: each part's rendered silhouette contour (green when
    grasp-ready, red otherwise), its axes (x red, y green, z blue, 0.3 diameter long), a label,
    and the best grasps as a jaw line + approach tick."""
    img = base_image(frame)
    K = frame.intrinsics
    if not results:
        return img
    meshes = [library[r.obj_id].mesh for r in results]
    _, ids = render_depth(meshes, [r.T_cam_obj for r in results], K)
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    for i, r in enumerate(results):
        m = (ids == i).astype(np.uint8)
        colour = (60, 200, 60) if r.grasp_ready else (60, 60, 230)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(bgr, contours, -1, colour, 2)
        model = library[r.obj_id]
        L = 0.3 * model.diameter
        axes = transform_points(r.T_cam_obj, np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, L]], float))
        if np.all(axes[:, 2] > 0):
            uv = project(K, axes).round().astype(int)
            for j, c in zip((1, 2, 3), ((0, 0, 255), (0, 255, 0), (255, 0, 0))):
                cv2.line(bgr, tuple(uv[0]), tuple(uv[j]), c, 2, cv2.LINE_AA)
            cv2.putText(bgr, f"{r.obj_id} {r.score:.2f}", tuple(uv[0] + np.array([6, -6])),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        for g in r.grasps[:max_grasps]:
            half = g.width / 2
            P = transform_points(g.T_cam_tcp, np.array([[-half, 0, 0], [half, 0, 0], [0, 0, 0],
                                                         [0, 0, -0.03]]))
            if np.all(P[:, 2] > 0):
                uv = project(K, P).round().astype(int)
                cv2.line(bgr, tuple(uv[0]), tuple(uv[1]), (0, 215, 255), 2, cv2.LINE_AA)
                cv2.line(bgr, tuple(uv[2]), tuple(uv[3]), (0, 215, 255), 1, cv2.LINE_AA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_scene_ply(path: str | Path, frame: Frame, results: list[PoseResult], library: ObjectLibrary) -> None:
    """PLY in the camera frame (m): the observed points (grey) and each posed model (coloured)."""
    parts = []
    if frame.depth is not None:
        pts = backproject(frame.depth, frame.intrinsics)[::4]
        if len(pts):
            parts.append(trimesh.PointCloud(pts, colors=np.tile([150, 150, 150, 255], (len(pts), 1))))
    scene_pts, scene_cols = [p.vertices for p in parts], [p.colors for p in parts]
    for i, r in enumerate(results):
        m = library[r.obj_id]
        P = transform_points(r.T_cam_obj, m.mesh.sample(3000, return_index=False) if len(m.points) == 0 else m.points)
        c = np.array(_PALETTE[i % len(_PALETTE)] + (255,), np.uint8)
        scene_pts.append(P)
        scene_cols.append(np.tile(c, (len(P), 1)))
    if not scene_pts:
        return
    cloud = trimesh.PointCloud(np.concatenate(scene_pts), colors=np.concatenate(scene_cols))
    cloud.export(str(path))
