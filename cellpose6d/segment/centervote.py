"""Learned scene-level instance segmentation by centre voting (``centervote-rgbd``, ``centervote-depth``).

The front ends of the seed papers: the pixel-wise fusion network segments semantically before
pose estimation (PSPNet on a ResNet-18), DMG6D separates instances by letting every pixel
vote for its object's centre and clustering the votes (MeanShift). Here one small
encoder-decoder (``nn/encdec.py``) runs once on the whole, downsampled frame and predicts
per pixel (at half its input resolution):

- class logits over ``background + library objects``,
- the offset to the centre of the pixel's instance: image offset (du, dv) in input pixels
  and depth offset dz (m), the centre being the mean pixel and median depth of the visible part.

Votes ``(u + du, v + dv, z + dz)`` are back-projected to camera-frame points (m) and grouped
by a deterministic flat-kernel mean shift (:func:`cluster_votes`); touching parts of one class
have distinct centres and so come apart. Each cluster becomes an :class:`Instance` whose mask
is upsampled to the frame's full resolution (the foreground probability bilinearly, so edges
are not 4-pixel blocks) and whose ``obj_ids``/``obj_probs`` are the ranked classes (mean
softmax over its pixels). A cluster no class explains is reported in ``last_notes``, not
returned.

The parts' geometry is known, so each cluster is checked against its class (:func:`class_geometry`):
pixels farther from the cluster's vote centre than the part can reach (``sphere_factor`` x its
diameter) are dropped (the foreground bleeding onto the floor around a small part), and a
cluster far smaller than the part's mean silhouette at its depth (``min_area_frac``) is a
fragment, reported in ``last_notes``. With a cell that describes the bin or table and a
hand-eye calibration, pixels on the bin walls, floor and table are removed too.

Geometric growth (``grow_px``, with such a cell): on looks far from training the network's
masks cover only the core of a part. Each mask grows, one pixel ring per step, into free
foreground pixels (valid depth, not the cell's geometry, no other mask) whose depth is
continuous with the neighbour it grows from (the classical segmenter's depth-step rule) and
that lie within the class's reach of the mask's median point, and into pixels without depth
(a dark or shiny face the sensor drops) whose background probability is below ``hole_bg``
(off by default: the masks match the parts better, the poses and grasps do not gain); there
is no depth to test those with. All masks grow one ring per step, so touching parts share the
free pixels between them.

Inputs (channels, at ``input_size``): RGB-D = RGB/255, DMG6D normal-angle image/255,
relative depth, depth validity, apparent scale; depth-only drops the RGB. A frame of any size
is resized to ``input_size``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import CheckpointError, InputError
from ..geometry.normals import fill_depth_holes
from ..geometry.transforms import DEPTH_STEP_M, DEPTH_STEP_REL, invert, pixel_points, project, transform_points
from ..nn.encdec import EncoderDecoder, InputSkipUp
from ..nn.onnx_backend import OnnxImageNet, check_backend
from ..nn.resnet import bn_fuser
from ..nn.threads import torch_threads
from ..objects.model import ObjectLibrary
from ..types import CameraIntrinsics, Frame, Instance
from ..weights import load_checkpoint, load_state_strict
from .base import Segmenter
from .classical import ClassicalSegmenter, cell_clearance

log = logging.getLogger(__name__)

FORMAT_SEGMENTER = "cellpose6d-segmenter/1"
ARCHITECTURE = "centervote"
MODALITIES = ("rgbd", "depth")
OFFSET_SCALE_PX = 32.0  # network image offsets are in units of 32 input pixels
DZ_SCALE_M = 0.05  # and depth offsets in units of 5 cm
DEPTH_SCALE_M = 0.2  # relative depth channel: (z - median z) / 20 cm
SIZE_REF_M = 0.05  # apparent-scale channel: pixels spanned by 5 cm at the pixel's depth, / 10


def in_channels(modality: str) -> int:
    if modality not in MODALITIES:
        raise InputError(f"modality must be one of {MODALITIES}, got {modality!r}")
    return 9 if modality == "rgbd" else 6


class CenterVoteNet(nn.Module):
    """Encoder-decoder + a 3x3 conv and 1x1 heads: (B, C_in, H, W) -> logits (B, n_classes, H/2, W/2)
    and offsets (B, 3, H/2, W/2) (du, dv in units of OFFSET_SCALE_PX input pixels, dz in DZ_SCALE_M).

    ``out_stride`` 1: the class logits at the input's resolution, (B, n_classes, H, W): the
    stride-2 logits upsampled bilinearly plus a correction from one more decoder step
    (:class:`InputSkipUp`, ``fine_width`` channels, its skip a conv of the input image), for
    the parts whose walls are a pixel or two wide. The correction's 1x1 head starts at zero,
    so untrained it gives the stride-2 network's upsampled logits. The offsets stay at stride
    2 (the votes are clustered there). ``out_stride`` 2 builds exactly the stride-2 network."""

    def __init__(self, in_channels: int, n_classes: int, widths=(16, 32, 48, 64), dec_widths=(48, 32, 24, 16),
                 ppm_bins=(1, 2, 4), out_stride: int = 2, fine_width: int = 8) -> None:
        super().__init__()
        if out_stride not in (1, 2) or fine_width < 1:
            raise InputError(f"out_stride must be 1 or 2 and fine_width >= 1, got {out_stride}, {fine_width}")
        self.body = EncoderDecoder(in_channels, widths, dec_widths, ppm_bins)
        c = self.body.out_channels
        self.mix = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True))
        self.cls = nn.Conv2d(c, int(n_classes), 1)
        self.off = nn.Conv2d(c, 3, 1)
        self.out_stride = int(out_stride)
        if self.out_stride == 1:
            self.fine = InputSkipUp(c, in_channels, int(fine_width))
            self.fine_cls = nn.Conv2d(int(fine_width), int(n_classes), 1)
            nn.init.zeros_(self.fine_cls.weight)
            nn.init.zeros_(self.fine_cls.bias)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, c, H/2, W/2) features the heads read."""
        return self.mix(self.body(x))

    def fine_logits(self, f: torch.Tensor, logits: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Stride-1 logits (B, n_classes, H, W) from the features ``f``, the stride-2 ``logits``
        and the input ``x`` (``out_stride`` 1 only)."""
        up = F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return up + self.fine_cls(self.fine(f, x))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.features(x)
        logits, off = self.cls(f), self.off(f)
        if self.out_stride == 1:
            logits = self.fine_logits(f, logits, x)
        return logits, off


# ------------------------------------------------------------------------------ input

@dataclass(frozen=True)
class Pinhole:
    """The camera of a network input (a resized frame or crop), pixels. Unlike
    :class:`CameraIntrinsics` its principal point may lie outside the image (an off-centre crop)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


def resize_frame(frame: Frame, size: tuple[int, int],
                 roi: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray | None, np.ndarray, Pinhole]:
    """(rgb (h, w, 3) uint8 or None, depth (h, w) float32 m with 0 = missing, camera) of the
    frame, or of its pixels ``roi = (u0, v0, u1, v1)``, resized to ``size = (w, h)``
    (area-averaged colour, nearest depth: no mixed depths)."""
    w, h = size
    if frame.depth is None:
        raise InputError("the centre-voting segmenter needs depth (Frame.depth is None)")
    depth, rgb, K0 = frame.depth, frame.rgb, frame.intrinsics
    u0, v0, u1, v1 = roi if roi is not None else (0, 0, K0.width, K0.height)
    if roi is not None:
        depth = depth[v0:v1, u0:u1]
        rgb = None if rgb is None else rgb[v0:v1, u0:u1]
    W, H = u1 - u0, v1 - v0
    sx, sy = w / W, h / H
    K = Pinhole(K0.fx * sx, K0.fy * sy, (K0.cx - u0) * sx, (K0.cy - v0) * sy, w, h)
    if (W, H) != (w, h):
        depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        rgb = None if rgb is None else cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return rgb, depth, K


def cell_roi(K: CameraIntrinsics, T_base_cam: np.ndarray, cell, above_m: float, aspect: float,
             max_zoom: float, margin: float = 0.03, min_gain: float = 1.1) -> tuple[int, int, int, int] | None:
    """Pixel box (u0, v0, u1, v1) of a ``K`` frame that holds the cell's bin: its outer walls
    from the floor up to ``above_m`` above the rim (parts piled higher), widened by ``margin`` x
    the frame size, then to the width / height ratio ``aspect`` (square pixels after resizing)
    and to at least 1 / ``max_zoom`` of the frame's width. None where there is no bin, a corner
    lies behind the camera, or the box would magnify less than ``min_gain`` (it fills the frame)."""
    b = getattr(cell, "bin", None)
    if b is None:
        return None
    L, Wb, Hb = b.inner_size
    x, y = L / 2 + b.wall, Wb / 2 + b.wall
    corners = np.array([[sx * x, sy * y, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, b.floor + Hb + above_m)])
    P = transform_points(invert(T_base_cam) @ b.T_base_bin, corners)
    if (P[:, 2] < 0.05).any():
        return None
    u, v = project(K, P).T
    W, H = K.width, K.height
    u0, u1 = max(u.min() - margin * W, 0.0), min(u.max() + margin * W, float(W))
    v0, v1 = max(v.min() - margin * H, 0.0), min(v.max() + margin * H, float(H))
    if u1 <= u0 or v1 <= v0:
        return None  # the bin is not in view
    w = min(max(u1 - u0, (v1 - v0) * aspect, W / max_zoom), float(W))
    h = min(max(v1 - v0, w / aspect), float(H))  # the input's ratio where the frame has room for it
    if W * H / (w * h) < min_gain ** 2:
        return None
    cu = min(max((u0 + u1) / 2, w / 2), W - w / 2)
    cv = min(max((v0 + v1) / 2, h / 2), H - h / 2)
    a, c = int(round(cu - w / 2)), int(round(cv - h / 2))
    return a, c, min(a + int(round(w)), W), min(c + int(round(h)), H)


def normal_angles_fast(zf: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """DMG6D eq. 1 on a hole-free depth (h, w) m: (3, h, w) float32 angles of the surface
    normal to the camera x, y, z axes, divided by pi (0..1). Central-difference tangents of the
    back-projected points (float32: several times faster than ``geometry.normals`` at the
    network's input size, which handles holes and depth jumps); 0 where undefined."""
    h, w = zf.shape
    xs = ((np.arange(w, dtype=np.float32) - np.float32(K.cx)) / np.float32(K.fx))[None, :]
    ys = ((np.arange(h, dtype=np.float32) - np.float32(K.cy)) / np.float32(K.fy))[:, None]
    X, Y = xs * zf, ys * zf
    d = [cv2.Sobel(a, cv2.CV_32F, dx, dy, ksize=1) for a in (X, Y, zf) for dx, dy in ((1, 0), (0, 1))]
    xu, xv, yu, yv, zu, zv = d
    nx, ny, nz = yu * zv - zu * yv, zu * xv - xu * zv, xu * yv - yu * xv
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    flip = np.where(nx * X + ny * Y + nz * zf > 0, np.float32(-1.0), np.float32(1.0)) / np.maximum(norm, np.float32(1e-20))
    n = np.stack([nx * flip, ny * flip, nz * flip])
    with torch_threads(1):  # torch's vectorised acos is ~5x numpy's; one thread: the same bits at any count
        out = torch.acos(torch.from_numpy(np.clip(n, -1.0, 1.0))).numpy() * np.float32(1.0 / np.pi)
    out[:, norm <= 1e-20] = 0.0
    return out.astype(np.float32)


def network_input(rgb: np.ndarray | None, depth: np.ndarray, K: CameraIntrinsics, modality: str) -> tuple[np.ndarray, np.ndarray]:
    """(C, h, w) float32 network input and the hole-filled depth (h, w) float32 m it used.

    Channels: [RGB/255 (rgbd only)], normal-angle image (DMG6D eq. 1)/255, (z - median z) /
    DEPTH_SCALE_M, validity of the measured depth, fx * SIZE_REF_M / z / 10. Colour and
    normal-angle channels are quantised to 8 bits (as cached for training)."""
    in_channels(modality)
    valid = depth > 0
    zf = fill_depth_holes(depth, kernel_sizes=(3, 5, 9, 17, 33))
    vz = depth[::3, ::3]
    vz = vz[vz > 0]
    med = float(np.median(vz)) if vz.size else (float(np.median(depth[valid])) if valid.any() else 1.0)
    zf = np.where(zf > 0, zf, med).astype(np.float32)
    nimg = np.rint(normal_angles_fast(zf, K) * np.float32(255.0)) * np.float32(1.0 / 255.0)
    chans = []
    if modality == "rgbd":
        if rgb is None:
            raise InputError("centervote-rgbd needs an RGB image (Frame.rgb is None); use centervote-depth")
        chans.append(rgb.transpose(2, 0, 1).astype(np.float32) * np.float32(1.0 / 255.0))
    chans.append(nimg)
    rel = ((zf - np.float32(med)) / np.float32(DEPTH_SCALE_M))[None]
    scale = (np.float32(K.fx * SIZE_REF_M / 10.0) / zf)[None]
    chans += [rel, valid[None].astype(np.float32), scale]
    return np.concatenate(chans, 0).astype(np.float32, copy=False), zf


def flipped_input(x: torch.Tensor, modality: str, flip_w: bool = True, flip_h: bool = False) -> torch.Tensor:
    """The network input (1, C, h, w) of the image mirrored left-right (``flip_w``) and/or
    upside down (``flip_h``; both: turned half a turn about the optical axis): every channel
    flipped, and the normal's angle to each flipped axis a -> 1 - a (in units of pi), since
    flipping an axis negates the normals' components along it (0 = undefined stays 0)."""
    dims = [d for d, f in ((-1, flip_w), (-2, flip_h)) if f]
    xm = x.flip(dims) if dims else x.clone()
    c = 3 if modality == "rgbd" else 0
    undefined = (xm[:, c:c + 3] == 0).all(1)
    for j, f in ((c, flip_w), (c + 1, flip_h)):
        if f:
            xm[:, j] = torch.where(undefined, xm[:, j], 1.0 - xm[:, j])
    return xm


def mirrored_input(x: torch.Tensor, modality: str) -> torch.Tensor:
    """The network input (1, C, h, w) of the left-right mirrored image
    (:func:`flipped_input`)."""
    return flipped_input(x, modality, True, False)


# ------------------------------------------------------------------------------ clustering

def vote_seeds(P: np.ndarray, bandwidth: float, max_seeds: int) -> np.ndarray:
    """(S, 3) mean shift seeds of the votes ``P`` (N >= 1, 3) (m): the mean vote of every
    occupied cube of side ``bandwidth``, at most ``max_seeds``, most populated first, ties in
    cube order."""
    keys = np.floor(P / bandwidth).astype(np.int64)
    # one int64 code per cube, ordered as its (x, y, z) cube indices lexicographically
    kmin = keys.min(0)
    span = keys.max(0) - kmin + 1
    code = ((keys[:, 0] - kmin[0]) * span[1] + (keys[:, 1] - kmin[1])) * span[2] + (keys[:, 2] - kmin[2])
    _, inv, counts = np.unique(code, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    n_cubes = len(counts)
    sums = np.stack([np.bincount(inv, P[:, j], n_cubes) for j in range(3)], 1)
    order = np.lexsort((np.arange(n_cubes), -counts))[:max_seeds]
    return sums[order] / counts[order, None]


def cluster_votes(points: np.ndarray, bandwidth: float, min_votes: int = 10, max_iter: int = 10,
                  max_seeds: int = 100, max_points: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic flat-kernel mean shift of votes ``points`` (N, 3) (m).

    Seeds: the mean vote of every occupied cube of side ``bandwidth`` (at most ``max_seeds``,
    most populated first, ties in cube order). Each seed moves to the mean of the votes
    within ``bandwidth`` (of at most ``max_points`` votes, an even subsample) until it stops
    moving (1e-4 bandwidth) or ``max_iter``. Modes supported by at least ``min_votes`` votes
    (counted on all votes) are kept, most supported first, dropping any closer than
    ``bandwidth`` to a kept one. Each vote goes to its nearest mode if that lies within
    ``2 * bandwidth``, else stays unassigned (-1).

    Returns (modes (M, 3) ordered by support, labels (N,) int in -1..M-1).
    """
    P = np.asarray(points, np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"votes must be (N, 3), got {P.shape}")
    if bandwidth <= 0:
        raise InputError(f"bandwidth must be > 0 m, got {bandwidth}")
    N = P.shape[0]
    if N == 0:
        return np.zeros((0, 3)), np.zeros(0, int)
    seeds = vote_seeds(P, bandwidth, max_seeds)
    Q = P[:: max(1, int(np.ceil(N / max_points)))]
    b2 = bandwidth * bandwidth

    def within(A: np.ndarray, B: np.ndarray, BB: np.ndarray) -> np.ndarray:
        """(len(A), len(B)) bool: squared distance |a|^2 + |b|^2 - 2 a.b <= b2 (BB = |b|^2)."""
        ab = A @ B.T
        ab *= 2.0
        d = (A * A).sum(1)[:, None] + BB[None, :]
        d -= ab
        return d <= b2

    QQ = (Q * Q).sum(1)
    # A seed that did not move is a fixed point: its row of the distance test would come out
    # the same, so only the rows of the seeds that moved are tested again. The mean's product
    # is still taken over all seeds: BLAS may split a product of another shape over threads
    # and sum it in another order.
    Wm = within(seeds, Q, QQ)
    n = np.count_nonzero(Wm, axis=1).astype(np.float64)
    Wm = Wm.astype(np.float64)
    for it in range(max_iter):
        if it:
            rows = _gemm_rows(np.flatnonzero(moved), len(seeds))
            Wr = within(seeds[rows], Q, QQ)
            Wm[rows] = Wr
            n[rows] = np.count_nonzero(Wr, axis=1)
        new = np.where(n[:, None] > 0, (Wm @ Q) / np.maximum(n, 1)[:, None], seeds)
        shift = np.abs(new - seeds).max()
        moved = (new != seeds).any(1)
        seeds = new
        if shift < 1e-4 * bandwidth:
            break
    PP = (P * P).sum(1)
    support = np.count_nonzero(within(seeds, P, PP), axis=1)
    # greedy in support order: a mode is kept unless within the bandwidth of a kept one
    ranked = np.lexsort((np.arange(len(seeds)), -support))
    ranked = ranked[support[ranked] >= min_votes]
    close = (((seeds[ranked, None, :] - seeds[None, ranked, :]) ** 2).sum(-1) <= b2)
    kept: list[int] = []
    for j in range(len(ranked)):
        if not close[j, kept].any():
            kept.append(j)
    if not kept:
        return np.zeros((0, 3)), np.full(N, -1, int)
    M = seeds[ranked[kept]]
    ab = M @ P.T
    ab *= 2.0
    d2 = (M * M).sum(1)[:, None] + PP[None, :]
    d2 -= ab
    lab = np.argmin(d2, axis=0)
    lab[d2[lab, np.arange(N)] > 4.0 * b2] = -1
    return M, lab


def _gemm_rows(active: np.ndarray, n_seeds: int) -> np.ndarray:
    """The seed rows (sorted, int) to test again: ``active``, with one more row where it holds
    a single seed of several, so that the product stays matrix-matrix (BLAS computes a one-row
    product as matrix-vector, with other rounding than the rows of the all-seed first pass)."""
    if active.size != 1 or n_seeds == 1:
        return active
    return np.sort(np.r_[active, 1 if active[0] == 0 else 0])


def rank_classes(probs: np.ndarray, names: list[str], top_k: int, min_prob: float,
                 cum_prob: float) -> tuple[list[str], list[float]]:
    """Ranked (names, probabilities) of a class distribution ``probs`` (n,): the best one, then
    the next while the kept mass is below ``cum_prob`` and each is at least ``min_prob`` (at most ``top_k``)."""
    order = np.argsort(-probs, kind="stable")
    out_n, out_p, mass = [], [], 0.0
    for i in order[:top_k]:
        p = float(probs[i])
        if out_n and (mass >= cum_prob or p < min_prob):
            break
        out_n.append(names[int(i)])
        out_p.append(p)
        mass += p
    return out_n, out_p


def class_geometry(library: ObjectLibrary, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(diameters (n,) m, mean silhouette areas (n,) m^2) of the objects ``names`` of ``library``.
    The mean area of a convex body's projection over all directions is a quarter of its surface
    area (Cauchy), taken of the mesh's convex hull."""
    diam = np.array([float(library[n].diameter) for n in names])
    area = np.array([float(library[n].mesh.convex_hull.area) / 4.0 for n in names])
    return diam, area


def stride2_probs(probs: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
    """A stride-1 softmax ``probs`` (C, H, W) (class 0 = background) as the stride-2 map the
    votes are clustered on, (C, h, w) = ``size``: a cell's background probability is the least
    of its 2 x 2 pixels' (a cell with any part pixel votes, so a wall one pixel wide keeps
    its votes), its part classes the mean over the pixels, scaled to the rest of the mass.
    Also returns the stride-1 background probability (H, W) float32 for the masks."""
    p = probs[None]
    bg = -F.max_pool2d(-p[:, :1], 2, ceil_mode=True)
    obj = F.avg_pool2d(p[:, 1:], 2, ceil_mode=True)
    if bg.shape[-2:] != tuple(size):
        bg = F.interpolate(bg, size=size, mode="nearest")
        obj = F.interpolate(obj, size=size, mode="nearest")
    obj = obj * ((1.0 - bg) / obj.sum(1, keepdim=True).clamp(min=1e-12))
    return torch.cat([bg, obj], 1)[0], np.ascontiguousarray(probs[0].numpy(), dtype=np.float32)


def _median_columns(P: np.ndarray) -> np.ndarray:
    """``np.median(P, 0)`` of (n, 3) points, n >= 1, by a partition of each contiguous column:
    the same order statistics and the same mean of the two middle ones."""
    n = P.shape[0]
    m = n // 2
    out = np.empty(P.shape[1])
    for j in range(P.shape[1]):
        col = np.ascontiguousarray(P[:, j])
        if n % 2:
            out[j] = np.partition(col, m)[m]
        else:
            q = np.partition(col, (m - 1, m))
            out[j] = (q[m - 1] + q[m]) / 2.0
    return out


def _nearest_source(n_src: int, n_dst: int) -> np.ndarray:
    """(n_dst,) int: the source index of each destination row (column) of OpenCV's
    nearest-neighbour resize from ``n_src`` to ``n_dst``, read from OpenCV itself (a one-row
    resize of the indices: its column mapping depends on the two widths only)."""
    return cv2.resize(np.arange(n_src, dtype=np.int32)[None], (n_dst, 1), interpolation=cv2.INTER_NEAREST)[0].astype(np.int64)


# ------------------------------------------------------------------------------ segmenter

def default_weights(modality: str) -> Path:
    """objects/weights/centervote-{modality}.pt of the repository (may not exist)."""
    return Path(__file__).resolve().parents[2] / "objects" / "weights" / f"centervote-{modality}.pt"


def weights_fit_library(library: ObjectLibrary, modality: str = "rgbd", weights: str | Path | None = None) -> bool:
    """True when the weights exist and were trained on every object of ``library`` (a cheap
    check for choosing this segmenter over the classical one; :meth:`CenterVoteSegmenter.fits`)."""
    path = Path(weights) if weights is not None else default_weights(modality)
    if not path.is_file():
        return False
    try:
        meta = load_checkpoint(path, fmt=FORMAT_SEGMENTER, architecture=ARCHITECTURE, modality=modality)["meta"]
    except CheckpointError:
        return False
    names = {m.name for m in library}
    return bool(names) and names <= set(meta.get("objects", []))


class CenterVoteSegmenter(Segmenter):
    """Scene-level instances from one network pass and centre-vote clustering.

    Args:
        modality: "rgbd" or "depth".
        weights: checkpoint path; None = ``objects/weights/centervote-{modality}.pt``.
        bandwidth_m: mean-shift kernel radius in camera space (m).
        min_pixels: smallest instance kept, in full-resolution pixels.
        min_class_prob: a cluster whose best class is less probable than this is reported in
            ``last_notes`` as unexplained, not returned.
        top_k, min_prob, cum_prob: the ranked class list (see :func:`rank_classes`).
        sphere_factor: a pixel farther than this times the top class's diameter (+ 3 mm) from
            its cluster's vote centre is dropped from the mask (0 = off).
        min_area_frac: a cluster smaller than this fraction of its top class's mean
            silhouette area at the centre's depth is a fragment and not returned (0 = off).
        cell_tol_m: with a cell describing the bin/table and ``T_base_cam``, pixels within
            this distance of the bin's walls and floor or below the table top are removed.
        min_clearance_m: with such a cell, a cluster whose pixels with depth lie, by their
            upper quartile, less than this farther from the bin or table than the measured
            background near them is the cell's geometry and not returned (0 = off).
        grow_px: with such a cell, masks grow by up to this many pixels (at 480 rows, scaled)
            into depth-continuous free foreground (module doc; 0 = off).
        hole_bg: growth also takes pixels without depth whose background probability (the
            network's, bilinear at the frame's resolution) is below this (0 = none).
        max_zoom: with a cell that has a bin and ``T_base_cam``, the network sees only the part
            of the frame that holds the bin (:func:`cell_roi`), magnified up to this factor
            (1 = always the whole frame).
        mirror: the network also sees its input mirrored left-right (:func:`mirrored_input`);
            class probabilities and centre offsets are the mean of both passes.
        rot180: the network also sees its input turned half a turn (and, with ``mirror``,
            upside down: four passes); the mean of all passes.
        tta_below: the passes after the first (``mirror``, ``rot180``) run only when the first
            pass's mean class confidence over its foreground pixels (the top part class's
            probability among the part classes) is below this (1: always; 0: never).
            ``last_passes`` and ``last_confidence`` tell what the last frame got.
        input_size: (w, h) pixels the network sees, None = the size it was trained at (the
            checkpoint's); a smaller input is faster (the network's cost grows with its
            pixels) and sees the parts smaller (docs/segmentation.md: what it costs).
        threads: torch CPU threads for the network (0 = leave torch's setting).
        backend: "torch" or "onnx" (the network in onnxruntime at the fixed input size, CPU;
            :mod:`cellpose6d.nn.onnx_backend`; ``threads`` 0 = torch's current count).
    """

    def __init__(self, modality: str = "rgbd", weights: str | Path | None = None, bandwidth_m: float = 0.03,
                 min_pixels: int = 100, min_class_prob: float = 0.2, top_k: int = 3, min_prob: float = 0.05,
                 cum_prob: float = 0.95, sphere_factor: float = 0.65, min_area_frac: float = 0.12,
                 cell_tol_m: float = 0.004, min_clearance_m: float = 0.004, grow_px: int = 12, hole_bg: float = 0.0,
                 max_zoom: float = 2.0, mirror: bool = True, rot180: bool = False, tta_below: float = 1.0,
                 input_size: tuple[int, int] | None = None, threads: int = 0, backend: str = "torch") -> None:
        in_channels(modality)
        check_backend(backend, f"centervote-{modality}")
        self.modality = modality
        self.name = f"centervote-{modality}"
        path = Path(weights) if weights is not None else default_weights(modality)
        blob = load_checkpoint(path, fmt=FORMAT_SEGMENTER, architecture=ARCHITECTURE, modality=modality)
        meta = blob["meta"]
        self.meta: dict[str, Any] = meta
        self.weights_path = path
        self.obj_names: list[str] = list(meta["objects"])
        self.input_size = (int(meta["input_size"][0]), int(meta["input_size"][1]))
        if input_size is not None:
            if len(input_size) != 2 or min(int(x) for x in input_size) < 32:
                raise InputError(f"input_size must be (w, h) pixels, each >= 32; got {input_size}")
            self.input_size = (int(input_size[0]), int(input_size[1]))
        self.net = CenterVoteNet(in_channels(modality), len(self.obj_names) + 1, **meta.get("net_kwargs", {}))
        load_state_strict(self.net, blob["state_dict"], str(path))
        self.net = bn_fuser()(self.net.eval())  # BatchNorms folded into the convs: same outputs, faster
        w, h = self.input_size
        self.onnx = None if backend == "torch" else OnnxImageNet(
            self.net, (1, in_channels(modality), h, w), ("logits", "offsets"), self.name,
            {"meta": meta.get("net_kwargs", {}), "n_classes": len(self.obj_names) + 1}, threads or None)
        if bandwidth_m <= 0 or min_pixels < 1 or not 0 <= min_class_prob <= 1:
            raise InputError(f"need bandwidth_m > 0, min_pixels >= 1, 0 <= min_class_prob <= 1; got "
                             f"{bandwidth_m}, {min_pixels}, {min_class_prob}")
        self.bandwidth_m, self.min_pixels, self.min_class_prob = float(bandwidth_m), int(min_pixels), float(min_class_prob)
        self.top_k, self.min_prob, self.cum_prob = int(top_k), float(min_prob), float(cum_prob)
        if sphere_factor < 0 or not 0 <= min_area_frac < 1 or cell_tol_m < 0:
            raise InputError(f"need sphere_factor >= 0, 0 <= min_area_frac < 1, cell_tol_m >= 0 m; got "
                             f"{sphere_factor}, {min_area_frac}, {cell_tol_m}")
        self.sphere_factor, self.min_area_frac = float(sphere_factor), float(min_area_frac)
        if grow_px < 0 or min_clearance_m < 0:
            raise InputError(f"need grow_px >= 0 and min_clearance_m >= 0 m, got {grow_px}, {min_clearance_m}")
        self.min_clearance_m = float(min_clearance_m)
        self.grow_px = int(grow_px)
        if not 0 <= hole_bg <= 1:
            raise InputError(f"need 0 <= hole_bg <= 1 (a background probability), got {hole_bg}")
        self.hole_bg = float(hole_bg)
        if not 1.0 <= max_zoom <= 8.0:
            raise InputError(f"need 1 <= max_zoom <= 8, got {max_zoom}")
        self.max_zoom = float(max_zoom)
        self.mirror = bool(mirror)
        self.rot180 = bool(rot180)
        if not 0.0 <= tta_below <= 1.0:
            raise InputError(f"need 0 <= tta_below <= 1 (a mean class probability), got {tta_below}")
        self.tta_below = float(tta_below)
        self.last_passes = 0  # network passes of the last frame
        self.last_confidence: float | None = None  # the first pass's, where tta_below decided
        self._background = ClassicalSegmenter(background="cell", cell_tol_m=cell_tol_m)
        self._geometry: tuple[np.ndarray, np.ndarray] | None = None
        self.threads = int(threads)
        self.last_notes: list[str] = []
        # per library (sorted object names): the trained classes it allows (None: all) and their geometry
        self._libraries: dict[tuple[str, ...], tuple[np.ndarray | None, tuple[np.ndarray, np.ndarray]]] = {}
        self._allowed: np.ndarray | None = None

    @classmethod
    def rgbd(cls, **kw: Any) -> "CenterVoteSegmenter":
        return cls(modality="rgbd", **kw)

    @classmethod
    def depth(cls, **kw: Any) -> "CenterVoteSegmenter":
        return cls(modality="depth", **kw)

    def fits(self, library: ObjectLibrary) -> bool:
        """True when every object of ``library`` (at least one) is one the weights were trained
        on: the library of the training, or some of its objects (a bin known to hold those)."""
        names = {m.name for m in library}
        return bool(names) and names <= set(self.obj_names)

    def check_library(self, library: ObjectLibrary) -> None:
        """CheckpointError unless the weights were trained on every object of the library. With
        some of the trained objects only, clusters are classed among those (each cluster's
        class distribution restricted to them; one whose best of them has p < ``min_class_prob``
        is reported as unexplained)."""
        names = tuple(sorted(m.name for m in library))
        state = self._libraries.get(names)
        if state is None:
            if not self.fits(library):
                raise CheckpointError(
                    f"{self.weights_path}: segmenter weights are for the objects {sorted(self.obj_names)}, the library "
                    f"has {list(names)}, not all of them among those; train weights for this library with `cellpose6d "
                    f"train --segmenter {self.name} --objects LIB --synth N --out DIR` and pass them as "
                    f"weights=DIR/{self.name}.pt")
            allowed = np.array([n in names for n in self.obj_names])
            diam, area = np.full(len(allowed), np.nan), np.full(len(allowed), np.nan)
            diam[allowed], area[allowed] = class_geometry(library, [n for n in self.obj_names if n in names])
            state = (None if allowed.all() else allowed, (diam, area))
            self._libraries[names] = state
        self._allowed, self._geometry = state

    @torch.no_grad()
    def predict_maps(self, frame: Frame, roi: tuple[int, int, int, int] | None = None) -> dict[str, Any]:
        """Network outputs at half the input resolution for the frame or its pixels ``roi``
        (u0, v0, u1, v1): ``probs`` (n_classes, h, w) softmax, ``offsets`` (3, h, w) (du, dv
        input px; dz m), the resized depth ``depth_filled`` and the input's camera ``K``; with a
        stride-1 class head ``probs`` is pooled to stride 2 (:func:`stride2_probs`) and
        ``bg_fine`` (H_in, W_in) is the background probability at the input's resolution.

        The torch network runs on ``threads`` (else torch's count); the element-wise torch
        work around it (mirroring, softmax, flips) on one thread: a second OpenMP thread
        saves little there and, waiting between those small operations, takes the CPU from
        the network's threads. torch's count is as set before when it returns."""
        n = self.threads if self.threads > 0 else torch.get_num_threads()
        with torch_threads(1):
            return self._predict_maps(frame, roi, n)

    def _forward(self, x: torch.Tensor, threads: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits, offsets) of the batch ``x``; the torch network on ``threads`` torch threads
        (an onnxruntime session has its own)."""
        if self.onnx is not None:
            return self.onnx(x)
        with torch_threads(threads):
            return self.net(x)

    def _predict_maps(self, frame: Frame, roi: tuple[int, int, int, int] | None, threads: int) -> dict[str, Any]:
        """:meth:`predict_maps`, the network on ``threads`` torch threads, the rest on torch's current count."""
        rgb, depth, K = resize_frame(frame, self.input_size, roi)
        x, zf = network_input(rgb, depth, K, self.modality)
        xt = torch.from_numpy(x)[None]
        flips = [(False, False)] + [(True, False)] * self.mirror
        if self.rot180:
            flips += [(True, True)] + [(False, True)] * self.mirror
        first, probs = None, None
        if self.tta_below < 1.0 and len(flips) > 1:  # the first pass alone decides whether the others are run
            first = self._forward(xt, threads)
            p = torch.softmax(first[0][0], 0)
            fg = p[0] < 0.5
            conf = float((p[1:].amax(0)[fg] / (1.0 - p[0][fg])).mean()) if bool(fg.any()) else 1.0
            self.last_confidence = conf
            if conf >= self.tta_below:
                flips = flips[:1]
        self.last_passes = len(flips)
        xs = [xt] + [flipped_input(xt, self.modality, fw, fh) for fw, fh in flips[1:]]
        if first is not None and (len(xs) == 1 or self.onnx is not None):
            # (torch runs the passes as one batch, as ungated, so that each mode's results
            # are bitwise its own: the first pass is run again there)
            runs = [first] + [self._forward(xi, threads) for xi in xs[1:]]
            logits, off = torch.cat([r[0] for r in runs]), torch.cat([r[1] for r in runs])
            probs = p  # the first pass's softmax, taken already
        elif self.onnx is None:
            logits, off = self._forward(torch.cat(xs), threads)
        else:  # the graph takes one image: two runs were no slower than one batch of two (docs/segmentation.md)
            runs = [self.onnx(xi) for xi in xs]
            logits, off = torch.cat([r[0] for r in runs]), torch.cat([r[1] for r in runs])
        if probs is None:
            probs = torch.softmax(logits[0], 0)
        offs = off[0]
        for k, (fw, fh) in enumerate(flips[1:], 1):
            dims = [d for d, f in ((-1, fw), (-2, fh)) if f]
            probs = probs + torch.softmax(logits[k], 0).flip(dims)
            om = off[k].flip(dims)
            if fw:
                om[0] = -om[0]  # a mirrored image's horizontal offsets point the other way
            if fh:
                om[1] = -om[1]  # and an upside-down one's vertical offsets
            offs = offs + om
        if len(flips) > 1:
            probs, offs = probs / float(len(flips)), offs / float(len(flips))
        off = offs
        fine = None
        if probs.shape[-2:] != off.shape[-2:]:  # a stride-1 class head: votes still at stride 2
            probs, fine = stride2_probs(probs, tuple(off.shape[-2:]))
        probs = probs.numpy()
        off = off.numpy().astype(np.float64)
        off[:2] *= OFFSET_SCALE_PX
        off[2] *= DZ_SCALE_M
        maps = {"probs": probs, "offsets": off, "depth_filled": zf, "K": K}
        if fine is not None:
            maps["bg_fine"] = fine
        return maps

    def segment(self, frame: Frame, library: ObjectLibrary, cell=None,
                given: list[Instance] | None = None) -> list[Instance]:
        """Instances ordered by vote support; masks (H, W) bool at the frame's resolution;
        ``obj_ids`` ranked classes with their ``obj_probs``; ``score`` = the best class probability
        times the mean foreground probability of the mask. ``cell``: its bin/table (with the
        hand-eye ``T_base_cam`` of the frame or cell) are removed from the masks and the masks
        grown into the depth-continuous foreground around them (``grow_px``). ``given`` is ignored."""
        self.check_library(library)
        self.last_notes = []
        T_base_cam = frame.T_base_cam if frame.T_base_cam is not None else getattr(cell, "T_base_cam", None)
        if cell is None or T_base_cam is None or (getattr(cell, "bin", None) is None and getattr(cell, "table", None) is None):
            return self.instances_from_maps(self.predict_maps(frame), frame.shape)
        roi = None
        if self.max_zoom > 1.0:
            w, h = self.input_size
            roi = cell_roi(frame.intrinsics, T_base_cam, cell, float(np.nanmax(self._geometry[0])), w / h, self.max_zoom)
        maps = self.predict_maps(frame, roi)
        H, W = frame.shape
        depth = frame.depth.reshape(-1)
        K = frame.intrinsics
        known = np.zeros(H * W, np.int8)  # per pixel: 0 not tested yet, 1 off the cell's geometry, 2 on it
        tests = self._background.cell_tests(T_base_cam, cell)

        def free_of_cell(idx: np.ndarray) -> np.ndarray:
            """(n,) bool: the frame's pixels ``idx`` (flat, int) are not on the cell's bin or table
            (pixels without depth count as free). Each pixel is tested once per frame, and only
            the pixels asked about: a few percent of the frame."""
            todo = idx[known[idx] == 0]
            if todo.size:
                z = depth[todo].astype(np.float64)
                has = z > 0
                t, z = todo[has], z[has]
                v, u = np.divmod(t, W)
                pts = pixel_points(u, v, z, K)
                known[t] = np.where(self._background.cell_hits(pts, tests=tests), 2, 1)
                known[todo[~has]] = 1
            return known[idx] == 1

        cu0, cv0 = (0, 0) if roi is None else roi[:2]

        def background_clearance() -> float:
            """Upper quartile of the clearance (m) of the measured background near the cell's
            geometry: the pixels of every third row and column of the network's output grid it
            calls background, with depth, within 3 cm of the bin or table (0 with fewer than
            100): a sensor's or calibration's offset of the floor, and its noise."""
            bg = maps["probs"][0]
            gh, gw = bg.shape
            ru0, rv0, ru1, rv1 = roi if roi is not None else (0, 0, W, H)
            gy, gx = np.nonzero(bg[::3, ::3] >= 0.5)
            gy, gx = 3 * gy, 3 * gx
            v = np.minimum(rv0 + ((gy + 0.5) * (rv1 - rv0) / gh).astype(np.int64), H - 1)
            u = np.minimum(ru0 + ((gx + 0.5) * (ru1 - ru0) / gw).astype(np.int64), W - 1)
            z = depth[v * W + u].astype(np.float64)
            has = z > 0
            if has.sum() < 100:
                return 0.0
            c = cell_clearance(pixel_points(u[has], v[has], z[has], K), T_base_cam, cell)
            c = c[c < 0.03]
            return float(np.quantile(c, 0.75)) if c.size >= 100 else 0.0

        def lies_on_cell(vs: np.ndarray, us: np.ndarray, lab: np.ndarray, n_lab: int) -> np.ndarray:
            """(n_lab,) bool: the clusters whose pixels with depth lie, by their upper quartile,
            less than ``min_clearance_m`` farther from the bin or table than the background near
            it does (:func:`background_clearance`): a noisy or offset floor or wall the network
            took for a part (the cell test removes only its pixels within ``cell_tol_m`` of the
            true geometry). The same quantile on both sides cancels the noise; the upper one
            keeps a part whose most pixels are a thin plate on the floor (an L bracket's 6 mm
            base) when a few of them stand higher."""
            out = np.zeros(max(n_lab, 1), bool)
            if self.min_clearance_m <= 0:
                return out
            limit = background_clearance() + self.min_clearance_m
            # every fourth pixel (in raster order: spread over each cluster) is plenty for a quartile
            idx = (vs[::4] + cv0) * W + (us[::4] + cu0)
            lab = lab[::4]
            z = depth[idx].astype(np.float64)
            has = z > 0
            idx, lab = idx[has], lab[has]
            if not idx.size:
                return out
            v, u = np.divmod(idx, W)
            c = cell_clearance(pixel_points(u, v, z[has], K), T_base_cam, cell)
            order = np.argsort(lab, kind="stable")
            lab, c = lab[order], c[order]
            starts = np.searchsorted(lab, np.arange(n_lab + 1))
            for k in range(n_lab):
                if starts[k + 1] > starts[k]:
                    out[k] = float(np.quantile(c[starts[k]:starts[k + 1]], 0.75)) < limit
            return out

        if roi is None:
            out, pix = self._instances_and_pixels(maps, frame.shape, lambda vs, us: free_of_cell(vs * W + us),
                                                  lies_on_cell=lies_on_cell)
        else:  # clusters of the crop, their masks placed into the frame
            u0, v0, u1, v1 = roi
            out, pix = self._instances_and_pixels(maps, (v1 - v0, u1 - u0),
                                                  lambda vs, us: free_of_cell((vs + v0) * W + (us + u0)), (u0, v0),
                                                  frame.shape, lies_on_cell)
        if self.grow_px > 0 and out:
            holes = None
            if self.hole_bg > 0:  # pixels without depth the network calls likely foreground
                u0, v0, u1, v1 = roi if roi is not None else (0, 0, W, H)
                bg = np.ones((H, W), np.float32)
                bg[v0:v1, u0:u1] = cv2.resize(np.ascontiguousarray(maps.get("bg_fine", maps["probs"][0])),
                                              (u1 - u0, v1 - v0), interpolation=cv2.INTER_LINEAR)
                holes = (depth <= 0) & (bg.reshape(-1) < self.hole_bg)
            out = self._grow(frame, free_of_cell, out, pix, holes)
        return out

    def _grow(self, frame: Frame, free_of_cell, found: list[Instance],
              pixels: list[np.ndarray] | None = None, holes: np.ndarray | None = None) -> list[Instance]:
        """``found`` with masks grown into depth-continuous free foreground (module doc);
        ``free_of_cell``: (n,) flat pixel indices -> (n,) bool, off the cell's geometry;
        ``pixels``: each mask's flat pixel indices, ascending (None: read from the masks);
        ``holes``: None, or (H * W,) bool pixels without depth that may be grown into from any
        labelled neighbour (no depth to test continuity or reach with; the rings bound them).

        Ring by ring, a free pixel (valid depth, in no mask, off the cell) takes the label of
        its first labelled 4-neighbour (right, left, down, up; labels as before the ring) whose
        depth is continuous with it, if it lies within that label's reach. Only the pixels
        beside a pixel the last ring took (beside a mask, for the first) are looked at: a
        pixel whose neighbours did not change would be refused again; ``grow_px`` rings reach
        no farther than ``grow_px`` pixels from a mask."""
        H, W = frame.shape
        steps = max(1, int(round(self.grow_px * H / 480.0)))
        lab = np.full(H * W, -1, np.int32)
        depth32 = frame.depth.reshape(-1)
        K = frame.intrinsics

        def points(idx: np.ndarray) -> np.ndarray:
            v, u = np.divmod(idx, W)
            z = depth32[idx].astype(np.float64)
            return np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], -1)

        diam = self._geometry[0]
        centre = np.zeros((len(found), 3))
        reach2 = np.zeros(len(found))
        for k, inst in enumerate(found):
            idx = np.flatnonzero(inst.mask.reshape(-1)) if pixels is None else pixels[k]
            lab[idx[lab[idx] < 0]] = k
            idx = idx[depth32[idx] > 0]
            centre[k] = _median_columns(points(idx)) if idx.size else np.inf
            reach2[k] = (self.sphere_factor * diam[self.obj_names.index(inst.obj_ids[0])] + 0.003) ** 2
        valid = depth32 > 0
        free = (lab < 0) & (valid if holes is None else valid | holes)  # off the cell too where tested
        tested = np.zeros(H * W, bool)
        cross = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
        beside = cv2.dilate((lab >= 0).reshape(H, W).astype(np.uint8), cross).reshape(-1).astype(bool)
        ev = np.flatnonzero(beside & free)
        grown_px, grown_lab = [], []
        for _ in range(steps):
            new = ev[~tested[ev]]
            if new.size:
                tested[new] = True
                free[new[~free_of_cell(new)]] = False
                ev = ev[free[ev]]
            if ev.size == 0:
                break
            col = ev % W
            dz = depth32[ev].astype(np.float64)
            jump = DEPTH_STEP_M + DEPTH_STEP_REL * dz  # the classical segmenter's depth step between neighbours
            take = np.full(ev.size, -1, np.int32)
            for off, inside in ((1, col < W - 1), (-1, col > 0), (W, ev < (H - 1) * W), (-W, ev >= W)):
                nb = np.where(inside, ev + off, ev)
                src = lab[nb]
                ok = inside & (take < 0) & (src >= 0) & ((np.abs(depth32[nb].astype(np.float64) - dz) < jump) | (dz <= 0))
                take[ok] = src[ok]
            gi = np.flatnonzero(take >= 0)
            if gi.size == 0:
                break
            far = ((points(ev[gi]) - centre[take[gi]]) ** 2).sum(1) > reach2[take[gi]]
            gi = gi[~far | (dz[gi] <= 0)]
            if gi.size == 0:
                break
            got, got_lab = ev[gi], take[gi]
            lab[got] = got_lab
            free[got] = False
            grown_px.append(got)
            grown_lab.append(got_lab)
            c = got % W
            nb = np.concatenate([got[c < W - 1] + 1, got[c > 0] - 1, got[got < (H - 1) * W] + W, got[got >= W] - W])
            nb = np.sort(nb[free[nb]])
            ev = nb[np.r_[True, nb[1:] != nb[:-1]]] if nb.size else nb
        if not grown_px:
            return found
        grown, glab = np.concatenate(grown_px), np.concatenate(grown_lab)
        out = []
        for k, inst in enumerate(found):
            mask = inst.mask.copy()
            mask.reshape(-1)[grown[glab == k]] = True
            out.append(Instance(mask=mask, obj_ids=inst.obj_ids, obj_probs=inst.obj_probs,
                                score=inst.score, source=inst.source, instance_id=inst.instance_id))
        return out

    def instances_from_maps(self, maps: dict[str, Any], full_shape: tuple[int, int],
                            keep=None, origin: tuple[int, int] = (0, 0)) -> list[Instance]:
        """Instances of the network outputs ``maps`` (:meth:`predict_maps`) with masks at
        ``full_shape`` (H, W), the frame's or its crop's; ``keep``: None, or a function of the
        candidate pixels' rows and columns ((n,) int each, at ``full_shape``) giving the (n,) bool
        pixels allowed in a mask; ``origin``: the (u, v) in the frame of the crop's pixel (0, 0)
        (for the notes)."""
        return self._instances_and_pixels(maps, full_shape, keep, origin)[0]

    def _instances_and_pixels(self, maps: dict[str, Any], full_shape: tuple[int, int], keep=None,
                              origin: tuple[int, int] = (0, 0), mask_shape: tuple[int, int] | None = None,
                              lies_on_cell=None) -> tuple[list[Instance], list[np.ndarray]]:
        """:meth:`instances_from_maps`, with the masks at ``mask_shape`` (the frame's; None:
        ``full_shape``), the crop's pixel (0, 0) at ``origin`` in them, and each mask's flat
        pixel indices (ascending, at ``mask_shape``) beside the instances. ``lies_on_cell``:
        None, or a function of the clusters' pixels within reach (rows, columns at
        ``full_shape``, labels; before ``keep``) and the cluster count giving the (n_lab,)
        bool clusters that are the cell's geometry (reported in the notes, not returned)."""
        probs, off, zf, K = maps["probs"], maps["offsets"], maps["depth_filled"], maps["K"]
        C, h, w = probs.shape
        fg = probs[0] < 0.5
        if not fg.any():
            return [], []
        iy, ix = np.nonzero(fg)
        sx, sy = K.width / w, K.height / h  # output grid -> input pixels
        u = (ix + 0.5) * sx - 0.5
        v = (iy + 0.5) * sy - 0.5
        zg = cv2.resize(zf, (w, h), interpolation=cv2.INTER_NEAREST)[iy, ix].astype(np.float64)
        uc, vc = u + off[0, iy, ix], v + off[1, iy, ix]
        zc = np.maximum(zg + off[2, iy, ix], 0.05)
        pts = pixel_points(uc, vc, zc, K)  # the votes as camera points
        H, W = full_shape
        px_per_cell = (H / h) * (W / w)
        modes, lab = cluster_votes(pts, self.bandwidth_m, min_votes=max(3, int(np.ceil(self.min_pixels / px_per_cell / 2))))
        label_map = np.full((h, w), -1, np.int32)
        label_map[iy, ix] = lab
        # the nearest-neighbour upsampling (OpenCV's source row / column of each full-resolution
        # one) inside the labelled cells' box only; all labelled pixels once, in frame order
        ys, xs = _nearest_source(h, H), _nearest_source(w, W)
        n_lab = int(lab.max(initial=-1)) + 1
        if n_lab:
            cy_, cx_ = iy[lab >= 0], ix[lab >= 0]
            r0, r1 = np.searchsorted(ys, cy_.min()), np.searchsorted(ys, cy_.max(), side="right")
            c0, c1 = np.searchsorted(xs, cx_.min()), np.searchsorted(xs, cx_.max(), side="right")
        else:
            r0 = r1 = c0 = c1 = 0
        box = label_map[ys[r0:r1, None], xs[None, c0:c1]]
        bg = cv2.resize(np.ascontiguousarray(maps.get("bg_fine", probs[0])), (W, H), interpolation=cv2.INTER_LINEAR)
        box[bg[r0:r1, c0:c1] >= 0.5] = -1
        fv, fu = np.nonzero(box >= 0)
        flab = box[fv, fu]
        # camera of the full-resolution pixels (the network's hole-filled depth) for the reach test
        zsrc_v, zsrc_u = _nearest_source(zf.shape[0], H), _nearest_source(zf.shape[1], W)
        fz = zf[zsrc_v[fv + r0], zsrc_u[fu + c0]]
        fv += r0
        fu += c0
        fx, fy = K.fx * W / K.width, K.fy * H / K.height
        cx, cy = (K.cx + 0.5) * W / K.width - 0.5, (K.cy + 0.5) * H / K.height - 0.5
        diam, area = self._geometry if self._geometry is not None else (None, None)
        obj_probs = probs[1:]
        # each cluster's class distribution (from its votes) and so its reach, before its pixels
        cls: dict[int, tuple[np.ndarray, float, int, float]] = {}
        reach2 = np.full(max(n_lab, 1), np.inf)
        for k in range(n_lab):
            sel = lab == k
            if not sel.any():
                continue
            p = obj_probs[:, iy[sel], ix[sel]].mean(1)
            fg_p = float(1.0 - probs[0, iy[sel], ix[sel]].mean())
            p = p / max(float(p.sum()), 1e-12)
            best = float(p.max())  # the best class's probability before any restriction
            if self._allowed is not None:  # a library of some of the trained objects: only those
                q = np.where(self._allowed, p, 0.0)
                best = float(q.max())
                p = q / max(float(q.sum()), 1e-12)
            c = int(np.argmax(p))
            cls[k] = (p, fg_p, c, best)
            if diam is not None and self.sphere_factor > 0:
                reach2[k] = (self.sphere_factor * diam[c] + 0.003) ** 2
        # the reach test on every labelled pixel, then the cell test on those within reach only
        if diam is not None and self.sphere_factor > 0 and fv.size:
            z, m = fz, modes[flab]
            d2 = ((fu - cx) * z / fx - m[:, 0]) ** 2 + ((fv - cy) * z / fy - m[:, 1]) ** 2 + (z - m[:, 2]) ** 2
            ok = d2 <= reach2[flab]
            fv, fu, flab = fv[ok], fu[ok], flab[ok]
        on_cell = np.zeros(max(n_lab, 1), bool)
        if lies_on_cell is not None and fv.size:
            on_cell = lies_on_cell(fv, fu, flab, n_lab)
        if keep is not None:
            ok = keep(fv, fu)
            fv, fu, flab = fv[ok], fu[ok], flab[ok]
        order = np.argsort(flab.astype(np.int16 if n_lab < 2 ** 15 else np.int64), kind="stable")  # 16 bits: a radix sort
        fv, fu, flab = fv[order], fu[order], flab[order]
        starts = np.searchsorted(flab, np.arange(n_lab + 1))
        MH, MW = full_shape if mask_shape is None else mask_shape
        ou, ov = (0, 0) if mask_shape is None else origin  # the crop's pixel (0, 0) in the masks
        out: list[Instance] = []
        pixels: list[np.ndarray] = []
        for k in range(n_lab):
            if k not in cls:
                continue
            p, fg_p, c, best = cls[k]
            vs, us = fv[starts[k]:starts[k + 1]], fu[starts[k]:starts[k + 1]]
            n_px = int(vs.size)
            if n_px < self.min_pixels:
                continue
            u0, v0 = int(us.min()) + origin[0], int(vs.min()) + origin[1]  # in the frame's pixels, for notes
            u1, v1 = int(us.max()) + 1 + origin[0], int(vs.max()) + 1 + origin[1]
            if area is not None and self.min_area_frac > 0:
                expected = fx * fy * area[c] / max(float(modes[k][2]), 0.05) ** 2
                if n_px < self.min_area_frac * expected:
                    note = (f"region of {n_px} px at ({u0}, {v0})-({u1}, {v1}) is a fragment: {self.obj_names[c]} would show "
                            f"~{expected:.0f} px at {modes[k][2]:.2f} m; not reported")
                    self.last_notes.append(note)
                    log.info(note)
                    continue
            if on_cell[k]:
                note = (f"region of {n_px} px at ({u0}, {v0})-({u1}, {v1}) lies on the bin or table (the upper "
                        f"quartile of its clearance within {self.min_clearance_m * 1000:.1f} mm of the background's); "
                        "not reported")
                self.last_notes.append(note)
                log.info(note)
                continue
            if best < self.min_class_prob:
                note = (f"region of {n_px} px at ({u0}, {v0})-({u1}, {v1}) is explained by no library class "
                        f"(best {self.obj_names[c]} p={best:.2f} < {self.min_class_prob}); not reported")
                self.last_notes.append(note)
                log.info(note)
                continue
            mask = np.zeros((MH, MW), bool)
            idx = (vs + ov) * MW + (us + ou)
            mask.reshape(-1)[idx] = True
            pixels.append(idx)
            names, ps = rank_classes(p, self.obj_names, self.top_k, self.min_prob, self.cum_prob)
            out.append(Instance(mask=mask, obj_ids=names, obj_probs=ps, score=float(ps[0] * fg_p),
                                source=self.name, instance_id=len(out)))
        return out, pixels
