"""Colour-edge agreement of a posed model with the RGB image: a symmetric, oriented,
truncated chamfer score in [0, 1].

Depth alone cannot tell a box-like part's front from its back, or a part lying pocket-down
from pocket-up, when the two silhouettes agree: the visible surfaces fit the depth equally
well. Their *internal* edges differ: the pocket's rim, the bracket's fold. Differently
oriented faces are lit differently, so those creases are edges in the colour image.

Model edges (:func:`model_edges`) are the pixels of the model rendered alone where a
4-neighbour is background (silhouette), lies more than ``jump_m`` deeper or nearer
(self-occlusion), or has a triangle normal more than ``crease_deg`` away (crease). Image
edges (:func:`image_edges`) are Canny edges of the RGB crop after a small Gaussian blur
against pixel noise (OpenCV takes the strongest channel's gradient per pixel, so edges
between equally bright colours count). Each edge
pixel gets an undirected orientation from the structure tensor of its edge map
(:func:`edge_orientation`).

The agreement (:func:`chamfer_agreement`) is the truncated oriented chamfer matching of
Shotton, Blake and Cipolla (PAMI 2008), taken both ways and combined as an F-measure:

    a(p) = max(0, 1 - d(p) / tau_px) * |cos(theta(p) - theta(q(p)))|

with q(p) the nearest edge pixel of the other map and d(p) its distance (px);
precision = mean a over the model's edge pixels, recall = mean a over the image's edge
pixels, both counted only inside ``region`` (the instance's visible mask, dilated by
``tau_px``: occluders' and neighbours' edges say nothing about this pose), and

    edge score = 2 precision recall / (precision + recall),

the best over image shifts of the model's edges up to ``search_px`` (chamfer matching's
search over translations): a refined pose within 0.1 d may still be a few pixels off, and
the score is to judge which way round the part lies, not its registration.

Precision alone would favour a pose showing fewer internal edges (pocket-down); recall
penalises it for leaving the pocket's image edges unexplained.
"""
from __future__ import annotations

import cv2
import numpy as np
import trimesh

from ..errors import InputError
from ..render.model_crop import projected_box, render_model_crop_normals
from ..types import CameraIntrinsics, mask_box


def image_edges(rgb: np.ndarray, low: float = 30.0, high: float = 90.0, blur_px: float = 1.0) -> np.ndarray:
    """(h, w) bool Canny edges of an (h, w, 3) uint8 RGB crop, Gaussian-blurred by ``blur_px``
    (px; 0 = not) against pixel noise first; hysteresis thresholds ``low`` / ``high`` on the
    L2 Sobel gradient magnitude (3x3 aperture) of the strongest channel."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"rgb must be (h, w, 3) uint8, got {rgb.shape} {rgb.dtype}")
    img = np.ascontiguousarray(rgb)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    return cv2.Canny(img, float(low), float(high), L2gradient=True) > 0


def model_edges(depth: np.ndarray, normals: np.ndarray, crease_deg: float = 30.0,
                jump_m: float = 0.01) -> np.ndarray:
    """(h, w) bool edges of a model rendered alone: rendered pixels (``depth`` (h, w) float
    m > 0) with a 4-neighbour that is background or off the crop, more than ``jump_m`` (m)
    away in depth, or whose triangle normal (``normals`` (h, w, 3) unit, any one frame)
    differs by more than ``crease_deg`` (degrees)."""
    if depth.ndim != 2 or normals.shape != depth.shape + (3,):
        raise InputError(f"depth must be (h, w) and normals (h, w, 3), got {depth.shape} and {normals.shape}")
    rend = depth > 0
    z = np.pad(depth.astype(np.float64), 1)
    n = np.pad(normals.astype(np.float64), ((1, 1), (1, 1), (0, 0)))
    r = np.pad(rend, 1)
    cos_t = np.cos(np.radians(crease_deg))
    edge = np.zeros_like(rend)
    c = (slice(1, -1), slice(1, -1))
    for dv, du in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = (slice(1 + dv, r.shape[0] - 1 + dv), slice(1 + du, r.shape[1] - 1 + du))
        other = r[nb]
        jump = np.abs(z[c] - z[nb]) > jump_m
        crease = np.einsum("ijk,ijk->ij", n[c], n[nb]) < cos_t
        edge |= rend & (~other | (other & (jump | crease)))
    return edge


def edge_orientation(edges: np.ndarray, sigma_px: float = 1.5) -> np.ndarray:
    """(h, w) float64 undirected orientation (rad, in (-pi/2, pi/2]) of the direction across
    each edge of an (h, w) bool edge map: the dominant eigenvector of the structure tensor
    (Gaussian window ``sigma_px``) of the edge map blurred by ``sigma_px``. Meaningful on and
    next to edge pixels."""
    e = cv2.GaussianBlur(edges.astype(np.float32), (0, 0), sigma_px)
    gx = cv2.Sobel(e, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(e, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), sigma_px)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), sigma_px)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), sigma_px)
    return 0.5 * np.arctan2(2.0 * jxy, jxx - jyy).astype(np.float64)


def _nearest(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (px, (h, w) float32) to the nearest edge pixel and that pixel's flat index
    ((h, w) int64), by the exact Euclidean distance transform."""
    dist, lab = cv2.distanceTransformWithLabels((~edges).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    # labels number the zero (edge) pixels in row-major order from 1
    flat = np.flatnonzero(edges)
    return dist, flat[np.maximum(lab, 1) - 1]


def _agreement(pts: np.ndarray, theta: np.ndarray, dist: np.ndarray, nearest: np.ndarray,
               other_theta: np.ndarray, region: np.ndarray, tau_px: float) -> float | None:
    """Mean oriented truncated chamfer agreement of edge pixels ``pts`` ((N, 2) int rows,
    cols; orientations ``theta`` (N,)) with the other map (its distance transform ``dist``,
    nearest edge pixel ``nearest`` (flat index), orientations ``other_theta``; all (h, w)),
    over the pixels inside the crop and ``region``; None when there are none."""
    h, w = dist.shape
    r, c = pts[:, 0], pts[:, 1]
    keep = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    keep[keep] = region[r[keep], c[keep]]
    if not keep.any():
        return None
    r, c = r[keep], c[keep]
    near = np.clip(1.0 - dist[r, c] / tau_px, 0.0, None)
    align = np.abs(np.cos(theta[keep] - other_theta.ravel()[nearest[r, c]]))
    return float(np.mean(near * align))


def chamfer_agreement(model: np.ndarray, image: np.ndarray, region: np.ndarray | None = None,
                      tau_px: float = 4.0, sigma_px: float = 1.5, search_px: int = 0, step_px: int = 2) -> float:
    """Edge score in [0, 1] of (h, w) bool ``model`` edges against (h, w) bool ``image`` edges
    (module doc): F-measure of the two directed oriented truncated chamfer agreements, counted
    inside ``region`` ((h, w) bool; None: everywhere); ``tau_px`` the truncation distance (px),
    ``sigma_px`` the orientation window. With ``search_px`` > 0 the best over image-plane
    shifts of the model edges by up to ``search_px`` px (every ``step_px``) in u and v, as
    chamfer matching searches over translations: a pose right to a few pixels (a refined
    pose within 0.1 d can be 10-20 px off) is judged by its edges' layout, not its
    registration. 0 when either map has no edge pixel in ``region``."""
    if model.shape != image.shape or model.ndim != 2 or (region is not None and region.shape != model.shape):
        raise InputError(f"edge maps and region must share one (h, w) shape, got {model.shape}, {image.shape}"
                         f"{'' if region is None else ', ' + str(region.shape)}")
    if tau_px <= 0 or search_px < 0 or step_px < 1:
        raise InputError(f"expected tau_px > 0, search_px >= 0 and step_px >= 1 pixels, got {tau_px}, {search_px}, "
                         f"{step_px}")
    region = np.ones(model.shape, bool) if region is None else region
    if not (model & region).any() or not (image & region).any():
        return 0.0
    t_m, t_i = edge_orientation(model, sigma_px), edge_orientation(image, sigma_px)
    d_m, n_m = _nearest(model)
    d_i, n_i = _nearest(image)
    pm, pi = np.argwhere(model), np.argwhere(image)
    th_m, th_i = t_m[model], t_i[image]
    # recall counts the image's edges in the region; they move by -s against the model
    pi, th_i = pi[region[image]], th_i[region[image]]
    everywhere = np.ones_like(region)
    offsets = range(-search_px, search_px + 1, step_px) if search_px > 0 else [0]
    best = 0.0
    for dv in offsets:
        for du in offsets:
            s = np.array([dv, du])
            p = _agreement(pm + s, th_m, d_i, n_i, t_i, region, tau_px)
            r = _agreement(pi - s, th_i, d_m, n_m, t_m, everywhere, tau_px)
            if p and r:
                best = max(best, 2.0 * p * r / (p + r))
    return float(best)


def dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """(h, w) bool ``mask`` dilated by a (2 px + 1) square."""
    if px <= 0:
        return mask
    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def pose_edge_score(rgb: np.ndarray, K: CameraIntrinsics, mesh: trimesh.Trimesh, T_cam_obj: np.ndarray,
                    mask: np.ndarray | None, tau_px: float = 4.0, search_px: int = 0, crease_deg: float = 30.0,
                    jump_m: float = 0.01, canny: tuple[float, float] = (30.0, 90.0), blur_px: float = 1.0) -> float:
    """Edge score in [0, 1] of ``mesh`` (trimesh, m) at ``T_cam_obj`` (4x4, m) against the
    (H, W, 3) uint8 ``rgb`` with intrinsics ``K``: the model is ray-cast alone over its
    projected box joined with the instance ``mask``'s ((H, W) bool; None: the rendered
    silhouette stands in) box, widened by ``tau_px`` + ``search_px`` + 2 px, and its edges
    are matched (:func:`chamfer_agreement`, shifts up to ``search_px``) with the crop's Canny
    edges (``canny`` thresholds after a ``blur_px`` blur) inside the mask dilated by
    ``tau_px``. 0 when the part is out of view."""
    pad = int(np.ceil(tau_px)) + int(search_px) + 2
    box = projected_box(mesh, T_cam_obj, K, margin_px=pad)
    if mask is not None and mask.any():
        mb = mask_box(mask)
        mb = (max(mb[0] - pad, 0), max(mb[1] - pad, 0), min(mb[2] + pad, K.width), min(mb[3] + pad, K.height))
        box = mb if box is None else (min(box[0], mb[0]), min(box[1], mb[1]), max(box[2], mb[2]), max(box[3], mb[3]))
    if box is None:
        return 0.0
    r = render_model_crop_normals(mesh, T_cam_obj, K, box)
    if r is None:
        return 0.0
    depth, normals, (u0, v0, u1, v1) = r
    m_edges = model_edges(depth, normals, crease_deg, jump_m)
    i_edges = image_edges(rgb[v0:v1, u0:u1], canny[0], canny[1], blur_px)
    seen = mask[v0:v1, u0:u1] if mask is not None and mask.any() else depth > 0
    return chamfer_agreement(m_edges, i_edges, dilate(seen, int(np.ceil(tau_px))), tau_px, search_px=int(search_px))
