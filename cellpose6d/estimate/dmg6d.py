"""DMG6D: depth-only pose by multi-flow global feature fusion + 3D keypoint voting.

Three feature streams from one depth image (paper III-A, Fig. 2), CPU-scaled:

- **depth image** (III-B): built inside the network from the crop's points
  (:func:`depth_image_from_points`): each point's centred depth ``z - z_centroid`` (x
  ``point_scale``) is scattered into its crop pixel and the holes are closed by a
  multiscale normalised-average fill (the paper fills depth holes at several scales, III-C).
  Three channels: filled depth, "filled" mask, "sampled" mask, so that the same image
  encoder can take it and the normal-angle image.
- **normal-vector-angle image** (III-B, eq. 1): the crop framework's ``img`` for modality
  ``"depth"`` (:func:`cellpose6d.estimate.crops.normal_angle_crop`).
- **point cloud** (III-C): the crop's N centred points (metres, x ``point_scale`` inside).

Encoder-decoder with fusion at every stage (III-B to III-D)::

    depth img, NV img --SharedImageEncoder (ResNet-18-structured, weights shared by both
        images, stage outputs at strides 2/4/8/16; the paper's Swin-T)-------------+
    points --PointEncoder (4 x local aggregation + 1/r subsampling; RandLA-Net's     |
        LocFE + random sampling)--------------------------------------------------+
    after each of the 4 encoder stages and each of the 3 decoder stages
        GlobalFeatureFusion (eqs. 2-6) exchanges depth, angle and spatial features
    UperDecoder (pyramid pooling + 3 x2 up-sampling stages with skips; UperNet) and
        PointDecoder (nearest-neighbour up-sampling + skip + MLP) -> per-point features
    emb = [depth feature || angle feature || point feature]  (B, N, D)
    KeypointDetectionHead (CBAM-style channel + point attention, III-E): per point
        offsets to the Kp model keypoints, offset to the centre, segmentation logit
    vote_keypoints: confidence-weighted mean of the votes p_i + o_ik, then a few
        mean-shift iterations (Gaussian kernel, bandwidth ``vote_bandwidth`` x the object's
        keypoint radius) -> Kp + 1 keypoints in the centred camera frame
    least squares (eq. 7, :func:`cellpose6d.geometry.kabsch.kabsch_torch`): model keypoints
        -> voted keypoints = R, t; broadcast to every point's "R" / "trans".

Deviations (CPU scale): a narrow ResNet-18-structured CNN stands in for Swin-T; the point
stream keeps the crop's N points (not 19 200) and subsamples by taking every r-th point (the
crop points are already a uniform random sample of the mask pixels, so this is RandLA-Net's
random sampling, made deterministic); pixel-to-point kNN (eq. 2) uses image-plane
distances (pixels and points of one depth image are aligned, paper III-D); the fusion
updates are residual (``x + MLP(...)``), which trains from scratch more reliably.

Deviations in idea (not only in scale):

- **crop-based, not scene-level.** The paper's network takes the whole depth image,
  segments it, votes for object centres and separates the instances by MeanShift, then
  votes keypoints per instance. Here the segmenter stage (``cellpose6d.segment``) has
  already separated the instances; the network sees one instance crop (its mask box and the
  N points sampled in its mask) and its object class, and votes that one object's keypoints.
- **the depth stream is re-scattered from the N sampled points**, not the hole-filled
  depth image of the crop: only the pixels of the N (default 256) crop points carry depth,
  the rest is the multiscale fill above. The network input is therefore the same N points
  for all three streams, at the cost of the depth image's full resolution.
- **per-crop binary segmentation, not multi-class scene segmentation.** The segmentation
  head scores each crop point "on this crop's object (within ``seg_tol`` x diameter of its
  GT surface) or not"; the class comes from the segmenter. Its probability is the vote
  weight.

Ablation switches (:attr:`DMG6DNet.settings`, ``cellpose6d train --net``): ``gff=false``
removes the 7 global feature fusions (the streams meet only in the per-point embedding);
``normal_angle=false`` removes the normal-angle stream (the encoder sees the depth image
only, eq. 6 and the angle part of eq. 3 and of the embedding are dropped).

Loss (:meth:`DMG6DNet.training_loss`, paper IV-C): L1 of the keypoint and centre offsets
on the points that lie on the object (as PVN3D), plus a focal loss on the segmentation
(point within 0.1 diameter of the GT model surface). **Symmetric parts**: the keypoint
target is ambiguous, so the keypoint loss is the minimum over the object's symmetry
transforms (``ObjectTensors.sym_T``: discrete ones, or 36 samples of a continuous one) of
the offset L1 against the keypoints of ``T_gt @ S``; the fitted pose then converges to one
of the equivalent GT poses. By default (``pose_weight=0``, as the paper) the voted pose is
not in the loss; ``pose_weight > 0`` adds its ADD(-S) (x point_scale), back-propagated
through the mean shift and the SVD of the fit (measured on the toy set: no better held-out
error at 20 epochs). "dis" for the log is the fitted pose's ADD(-S) in metres.
"""
from __future__ import annotations

import copy
import math
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError
from ..geometry.kabsch import kabsch_torch
from ..nn.crop_net import check_crop_inputs
from ..nn.heads import PerObjectLinear
from ..nn.pointnet import index_points, knn_indices, smallest_k
from ..nn.psp import PyramidPooling
from ..nn.resnet import ResNet18Trunk, bn_fuser, fuse_trunk_
from .crops import FusedCropEstimator


# ------------------------------------------------------------------------------ depth stream

def box_sum(x: torch.Tensor, k: int) -> torch.Tensor:
    """Sums (B, C, H, W) over the k x k window (k odd) centred on each pixel, zero outside the
    image: a prefix sum along each axis, O(1) per pixel whatever k (exact for integer
    counts; use float64 for other values)."""
    r = int(k) // 2
    c = F.pad(x, (r + 1, r, 0, 0)).cumsum(-1)
    x = c[..., k:] - c[..., :-k]
    c = F.pad(x, (0, 0, r + 1, r)).cumsum(-2)
    return c[..., k:, :] - c[..., :-k, :]


def depth_image_from_points(points: torch.Tensor, choose: torch.Tensor, S: int, point_scale: float = 10.0,
                            fill_sizes: Sequence[int] = (3, 5, 9, 17)) -> torch.Tensor:
    """The depth-image stream (B, 3, S, S) of a crop from its points.

    points (B, N, 3) centred camera-frame metres, choose (B, N) flat crop pixels. Channel 0:
    centred depth ``z`` (m) x ``point_scale``, averaged where several points share a pixel,
    holes filled by a multiscale normalised average: for each window size in ``fill_sizes``
    the still-empty pixels take the mean of the filled pixels in that window. Channel 1: 1
    where channel 0 is defined (sampled or filled), channel 2: 1 at sampled pixels. No
    gradient (an input transform)."""
    B, N, _ = points.shape
    with torch.no_grad():
        z = points[..., 2].float() * float(point_scale)
        val = torch.zeros(B, S * S, dtype=z.dtype, device=z.device).scatter_add_(1, choose, z)
        cnt = torch.zeros(B, S * S, dtype=z.dtype, device=z.device).scatter_add_(1, choose, torch.ones_like(z))
        sampled = (cnt > 0).to(z.dtype)
        val = (val / cnt.clamp_min(1.0)).view(B, 1, S, S)
        have = sampled.view(B, 1, S, S).clone()
        for k in fill_sizes:
            k = int(k) | 1
            # the window mean of the filled pixels: the ratio of two window sums
            nd = box_sum(torch.cat([val * have, have], dim=1).double(), k)
            num, den = nd[:, :1], nd[:, 1:]
            new = (den > 0.5) & (have == 0)
            val = torch.where(new, (num / den.clamp_min(1.0)).to(val.dtype), val)
            have = torch.where(new, torch.ones_like(have), have)
        return torch.cat([val * have, have, sampled.view(B, 1, S, S)], dim=1)


def point_grid(choose: torch.Tensor, S: int) -> torch.Tensor:
    """Normalised [-1, 1] image coordinates (B, N, 2) (x, y) of flat crop pixels (B, N): pixel
    centres, ``align_corners=False`` convention, valid for any feature-map resolution."""
    u = (choose % S).float()
    v = torch.div(choose, S, rounding_mode="floor").float()
    return torch.stack([(u + 0.5) / S * 2 - 1, (v + 0.5) / S * 2 - 1], dim=-1)


def pixel_knn(choose: torch.Tensor, S: int, h: int, w: int, k: int, use_numpy: bool | None = None) -> torch.Tensor:
    """(B, h * w, k) indices of the k points nearest each pixel centre of an h x w map
    (image-plane distance, nearest first, ties to the lower point index); the points are the
    crop pixels ``choose`` (B, n) of an S x S crop, all in the normalised coordinates of
    :func:`point_grid` / :func:`map_grid`.

    The same neighbours as sorting :func:`knn_indices`' distances (stable), computed on the
    integer lattice both grids lie on: a map pixel's x offset from a point is
    ``((2j + 1) S - (2u + 1) w) / (S w)``, so the squared distance in lattice units times n
    plus the point index is an exact integer key, unique per point, and the k smallest keys
    (k passes of a minimum, each taking the found key out) give the neighbours without a sort
    or top-k.
    ``use_numpy`` (None: for CPU tensors) runs the same integer steps in numpy on the calling
    thread: faster than torch's ops with one thread, and free of torch's 2-thread parallel
    regions, which wait for a core whenever other processes hold one. The integers, and so
    the result, are the same either way.
    Batch elements go in chunks of at most ~2^20 keys (4 MB of scratch memory)."""
    B, n = choose.shape
    chunk = max(1, (1 << 20) // max(1, int(h) * int(w) * n))
    if B > chunk:
        return torch.cat([pixel_knn(choose[i:i + chunk], S, h, w, k, use_numpy) for i in range(0, B, chunk)])
    k = min(int(k), n)
    S, h, w = int(S), int(h), int(w)
    gx, gy = math.gcd(S, w), math.gcd(S, h)
    # x offset = ax / (S w / gx), y offset = ay / (S h / gy) with integers ax, ay: the squared
    # distance times a common factor is ax^2 wx + ay^2 wy (wx = wy = 1 on a square map)
    cx, cy = S * h // gy, S * w // gx
    c = math.gcd(cx, cy)
    wx, wy = (cx // c) ** 2, (cy // c) ** 2
    bound = ((4 * S * w // gx) ** 2 * wx + (4 * S * h // gy) ** 2 * wy) * n + n
    if use_numpy is None:
        use_numpy = choose.device.type == "cpu"
    if use_numpy:
        dt = np.int32 if bound < 2 ** 30 else np.int64
        ch = choose.detach().numpy()
        u, v = (ch % S).astype(dt), (ch // S).astype(dt)
        ax = (2 * np.arange(w, dtype=dt)[None, :, None] + 1) * (S // gx) - (2 * u[:, None] + 1) * (w // gx)
        ay = (2 * np.arange(h, dtype=dt)[None, :, None] + 1) * (S // gy) - (2 * v[:, None] + 1) * (h // gy)
        key = ((ay * ay * (wy * n))[:, :, None] + (ax * ax * (wx * n) + np.arange(n, dtype=dt))[:, None])
        key = key.reshape(B * h * w, n)
        flat, base = key.reshape(-1), np.arange(B * h * w, dtype=np.int64) * n
        found = np.empty((B * h * w, k), dt)
        for i in range(k):
            m = key.min(1)
            found[:, i] = m
            if i + 1 < k:   # the key's own column (its index part) is taken out of the next passes
                flat[base + m % n] = np.iinfo(dt).max
        return torch.from_numpy((found % n).astype(np.int64).reshape(B, h * w, k))
    dtype = torch.int32 if bound < 2 ** 30 else torch.int64
    u = (choose % S).to(dtype)
    v = torch.div(choose, S, rounding_mode="floor").to(dtype)
    cols = torch.arange(w, device=choose.device, dtype=dtype).view(1, w, 1)
    rows = torch.arange(h, device=choose.device, dtype=dtype).view(1, h, 1)
    ax = (2 * cols + 1) * (S // gx) - (2 * u.unsqueeze(1) + 1) * (w // gx)          # (B, w, n)
    ay = (2 * rows + 1) * (S // gy) - (2 * v.unsqueeze(1) + 1) * (h // gy)          # (B, h, n)
    idx = torch.arange(n, device=choose.device, dtype=dtype)
    key = (ay.square() * (wy * n)).unsqueeze(2) + (ax.square() * (wx * n) + idx).unsqueeze(1)   # (B, h, w, n)
    key = key.view(B, h * w, n)
    out = torch.empty(B, h * w, k, dtype=dtype, device=choose.device)
    top = torch.iinfo(dtype).max
    for i in range(k):
        m = key.amin(-1, keepdim=True)
        out[..., i:i + 1] = m
        if i + 1 < k:   # the key's own column (its index part) is taken out of the next passes
            key.scatter_(-1, (m % n).long(), top)
    return (out % n).long()


def sample_map(feat: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a map (B, C, h, w) at normalised points (B, n, 2) -> (B, n, C)
    (``grid_sample``, border padding, ``align_corners=False``). In an ONNX export the same
    samples as a gather of the 4 neighbouring pixels: onnxruntime's GridSample takes about
    twice as long on the CPU, torch's grid_sample less than the gather."""
    if torch.onnx.is_in_onnx_export():
        C, h, w = feat.shape[1:]
        x = (((grid[..., 0] + 1) * w - 1) / 2).clamp(0, w - 1)          # border padding: clamp
        y = (((grid[..., 1] + 1) * h - 1) / 2).clamp(0, h - 1)
        x0, y0 = x.floor(), y.floor()
        wx, wy = (x - x0).to(feat.dtype), (y - y0).to(feat.dtype)
        x0, y0 = x0.long(), y0.long()
        x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
        idx = torch.cat([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1], dim=1)             # (B, 4n)
        wts = torch.cat([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], dim=1)
        f = feat.flatten(2).gather(2, idx.unsqueeze(1).expand(-1, C, -1)) * wts.unsqueeze(1)   # (B, C, 4n)
        return f.unflatten(2, (4, -1)).sum(2).transpose(1, 2)
    f = F.grid_sample(feat, grid.unsqueeze(1).to(feat.dtype), mode="bilinear", padding_mode="border",
                      align_corners=False)
    return f.squeeze(2).transpose(1, 2)


def map_grid(h: int, w: int, device: torch.device) -> torch.Tensor:
    """Normalised coordinates (h * w, 2) of the pixel centres of an h x w map (row-major)."""
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) / w * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)


def conv_bn_relu(c_in: int, c_out: int, k: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, padding=k // 2, bias=False), nn.BatchNorm2d(c_out),
                         nn.ReLU(inplace=True))


def mlp(widths: Sequence[int]) -> nn.Sequential:
    """Linear + ReLU stack on (..., C) features: widths = (c_in, c1, ...)."""
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(int(a), int(b)), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


# ------------------------------------------------------------------------------ image streams

class SharedImageEncoder(nn.Module):
    """Encoder of the depth image and the normal-angle image, weights shared by both (III-B).

    A ResNet-18-structured trunk (``cellpose6d.nn.resnet``; the paper's Swin-T) run stage by
    stage so that the fusion can act between stages: ``stage(i, x)`` maps the previous stage
    output (or the (2B, C, S, S) image pair for i = 0) to stage i's output, at strides 2, 4, 8,
    16 with ``widths[i]`` channels. Both images go through as one batch of 2B."""

    def __init__(self, in_channels: int = 3, widths: Sequence[int] = (16, 32, 48, 64)):
        super().__init__()
        self.trunk = ResNet18Trunk(in_channels, widths, dilate_last=False, stem_pool=False)
        self.widths = [int(w) for w in widths]

    def stage(self, i: int, x: torch.Tensor) -> torch.Tensor:
        t = self.trunk
        if i == 0:
            return t.layer1(t.stem(x))
        return (t.layer2, t.layer3, t.layer4)[i - 1](x)

    @staticmethod
    def stage_sizes(S: int) -> list[int]:
        """Side (px) of each stage's output for an S x S input: every stage halves it (3x3
        convolutions of stride 2, padding 1: ceil(n / 2))."""
        sizes, n = [], int(S)
        for _ in range(4):
            n = -(-n // 2)
            sizes.append(n)
        return sizes


class UperDecoder(nn.Module):
    """UperNet-style decoder (III-B): pyramid pooling on the last encoder stage, then 3 x2
    up-sampling stages, each concatenating the encoder feature of its resolution and
    applying a 3x3 conv-BN-ReLU. ``start(e4)`` -> (2B, widths[0], S/16, S/16);
    ``up(i, x, skip)`` -> (2B, widths[i + 1], skip's size)."""

    def __init__(self, enc_widths: Sequence[int], widths: Sequence[int] = (48, 32, 32, 32),
                 bins: Sequence[int] = (1, 2, 4)):
        super().__init__()
        if len(widths) != 4:
            raise InputError(f"UperDecoder: widths needs 4 entries (PPM + 3 up-sampling stages), got {widths}")
        ew = [int(w) for w in enc_widths]
        self.ppm = PyramidPooling(ew[3], bins)
        self.ppm_out = conv_bn_relu(self.ppm.out_channels, int(widths[0]), 3)
        self.ups = nn.ModuleList(conv_bn_relu(int(widths[i]) + ew[2 - i], int(widths[i + 1]), 3) for i in range(3))
        self.widths = [int(w) for w in widths]

    def start(self, e4: torch.Tensor) -> torch.Tensor:
        return self.ppm_out(self.ppm(e4))

    def up(self, i: int, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.ups[i](torch.cat([x, skip], dim=1))


# ------------------------------------------------------------------------------ point stream

class PointDown(nn.Module):
    """RandLA-Net-style encoder layer (III-C): keep every ``ratio``-th point, aggregate each
    kept point's k nearest neighbours among the previous points (relative xyz + features,
    shared MLP, max-pool). xyz (B, n, 3), feats (B, n, C_in), idx (B, n / r, k) from
    :meth:`neighbours` -> (xyz (B, n / r, 3), feats (B, n / r, C_out))."""

    def __init__(self, c_in: int, c_out: int, k: int = 8, ratio: int = 2):
        super().__init__()
        self.k, self.ratio = int(k), max(1, int(ratio))
        self.mlp = mlp((c_in + 3, c_out, c_out))

    def neighbours(self, xyz: torch.Tensor) -> torch.Tensor:
        """(B, n / r, k) indices of the kept points' k nearest points of xyz (B, n, 3)."""
        return knn_indices(xyz[:, ::self.ratio], xyz, self.k)[1]

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        centres = xyz[:, ::self.ratio]
        rel = index_points(xyz, idx) - centres.unsqueeze(2)              # (B, m, k, 3)
        g = torch.cat([rel, index_points(feats, idx)], dim=-1)
        return centres, self.mlp(g).amax(dim=2)


class PointUp(nn.Module):
    """RandLA-Net-style decoder layer: each finer point takes the features of its nearest
    coarser point, concatenated with its own encoder features, shared MLP.
    (coarse (B, m, C_c), skip (B, n, C_s), idx (B, n) from :meth:`nearest`) -> (B, n, C_out)."""

    def __init__(self, c_coarse: int, c_skip: int, c_out: int):
        super().__init__()
        self.mlp = mlp((c_coarse + c_skip, c_out))

    @staticmethod
    def nearest(xyz: torch.Tensor, coarse_xyz: torch.Tensor) -> torch.Tensor:
        """(B, n) index of each fine point's (B, n, 3) nearest coarse point (B, m, 3) (the
        first of equally near ones)."""
        with torch.no_grad():
            return torch.cdist(xyz, coarse_xyz, compute_mode="donot_use_mm_for_euclid_dist").argmin(-1)

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([index_points(coarse, idx), skip], dim=-1))


# ------------------------------------------------------------------------------ fusion

class GlobalFeatureFusion(nn.Module):
    """Global feature - pointwise fusion of the three streams at one stage (III-D, eqs. 2-6).

    eq. 2  F_p2g: for every map pixel, its k nearest points (image-plane distance): their
           features + their offset from the pixel, shared MLP, max over the k.
    eq. 3  F_global = MLP(F_p2g || F_dpt || F_nv)                          (per pixel)
    eq. 4  F_fp = MLP(Pool(F_global) || F_pts): F_global sampled at the points' pixels
    eq. 5  F_fd = MLP(F_global || F_dpt);   eq. 6  F_fn = MLP(F_global || F_nv)
    The fused features replace the streams as residual updates (x + MLP(...)).

    forward(dpt (B, C_img, h, w), nv (B, C_img, h, w), pts (B, n, C_pts), grid (B, n, 2)
    normalised point pixels, idx (B, hw, k) from :meth:`neighbours`) -> (dpt', nv', pts') with
    unchanged shapes. ``normal_angle=False``
    (the ablation without the normal-angle stream): ``nv`` is None, eq. 6 is dropped and
    eq. 3 fuses F_p2g with F_dpt only.
    """

    def __init__(self, c_img: int, c_pts: int, c_global: int, k: int = 4, normal_angle: bool = True):
        super().__init__()
        self.k = int(k)
        self.p2g_feat = nn.Linear(c_pts, c_global)           # eq. 2, the neighbour-feature part
        self.p2g_rel = nn.Linear(2, c_global, bias=False)    # eq. 2, the pixel-to-point offset part
        self.fuse_global = conv_bn_relu(c_global + (2 if normal_angle else 1) * c_img, c_global)
        self.fuse_pts = mlp((c_global + c_pts, c_pts))
        self.fuse_dpt = conv_bn_relu(c_global + c_img, c_img)
        self.fuse_nv = conv_bn_relu(c_global + c_img, c_img) if normal_angle else None

    def neighbours(self, choose: torch.Tensor, S: int, h: int, w: int) -> torch.Tensor:
        """(B, hw, k) indices of the k points (crop pixels ``choose`` (B, n) of an S x S crop)
        nearest each pixel of an h x w map (image-plane distance, :func:`pixel_knn`)."""
        return pixel_knn(choose, S, h, w, self.k)

    def forward(self, dpt: torch.Tensor, nv: torch.Tensor | None, pts: torch.Tensor, grid: torch.Tensor,
                idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        h, w = dpt.shape[-2:]
        scale = torch.tensor([w / 2, h / 2], device=dpt.device)
        # eq. 2 is one linear layer + ReLU, max over the k neighbours j of pixel p:
        # W_f f_j + W_r (g_j - p) = (W_f f_j + W_r g_j) - W_r p, and the ReLU commutes with the
        # max, so the max is taken over per-point rows (B, n, C_g) gathered once
        a = self.p2g_feat(pts) + self.p2g_rel(grid * scale)                       # (B, n, C_g)
        b = self.p2g_rel(map_grid(h, w, dpt.device) * scale)                      # (hw, C_g)
        p2g = F.relu(index_points(a, idx).amax(dim=2) - b).transpose(1, 2).unflatten(2, (h, w))   # eq. 2
        glob = self.fuse_global(torch.cat([p2g, dpt] + ([nv] if nv is not None else []), dim=1))   # eq. 3
        pts = pts + self.fuse_pts(torch.cat([sample_map(glob, grid), pts], dim=-1))   # eq. 4
        dpt = dpt + self.fuse_dpt(torch.cat([glob, dpt], dim=1))                  # eq. 5
        if nv is not None:
            nv = nv + self.fuse_nv(torch.cat([glob, nv], dim=1))                  # eq. 6
        return dpt, nv, pts


# ------------------------------------------------------------------------------ heads

class PointCBAM(nn.Module):
    """CBAM-style attention on per-point features (III-E): channel attention (shared MLP on
    the average- and max-pooled features over the points) then point ("spatial") attention
    (a linear map of each point's channel mean and max). (B, N, C) -> (B, N, C)."""

    def __init__(self, c: int, reduction: int = 4):
        super().__init__()
        r = max(1, int(c) // int(reduction))
        self.channel = nn.Sequential(nn.Linear(c, r), nn.ReLU(inplace=True), nn.Linear(r, c))
        self.spatial = nn.Linear(2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = torch.sigmoid(self.channel(x.mean(1)) + self.channel(x.amax(1))).unsqueeze(1)
        x = x * a
        s = torch.sigmoid(self.spatial(torch.stack([x.mean(-1), x.amax(-1)], dim=-1)))
        return x * s


class KeypointDetectionHead(nn.Module):
    """One task head (III-E): CBAM attention, shared MLP, per-object output layer.
    (B, N, C), (B,) -> (B, N, out_channels)."""

    def __init__(self, num_objects: int, c_in: int, hidden: Sequence[int], out_channels: int):
        super().__init__()
        self.att = PointCBAM(c_in)
        self.mlp = mlp((c_in, *hidden))
        self.out = PerObjectLinear(num_objects, int(hidden[-1]) if len(hidden) else c_in, out_channels)

    def forward(self, x: torch.Tensor, obj_idx: torch.Tensor) -> torch.Tensor:
        return self.out(self.mlp(self.att(x)), obj_idx)


# ------------------------------------------------------------------------------ voting + least squares

def vote_keypoints(votes: torch.Tensor, conf: torch.Tensor, bandwidth: torch.Tensor, iters: int = 3
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust keypoints from per-point votes.

    votes (B, N, K, 3) m: point i's vote for keypoint k (point + predicted offset); conf (B, N)
    in [0, 1]; bandwidth (B,) m. Start: the conf-weighted mean of the votes; then ``iters``
    mean-shift steps with weights ``conf_i * exp(-|v_ik - m_k|^2 / (2 bandwidth^2))``
    (normalised in the log domain, so far-off starts do not underflow). Returns keypoints
    (B, K, 3) m and each keypoint's agreement (B, K) in [0, 1]: the conf-weighted share of
    kernel mass ``sum_i c_i exp(...) / sum_i c_i`` around the result."""
    c = conf.clamp_min(1e-6)
    w = c / c.sum(1, keepdim=True)
    m = torch.einsum("bn,bnkd->bkd", w, votes)
    s2 = (2.0 * bandwidth.to(votes.dtype) ** 2).view(-1, 1, 1)
    logc = torch.log(c).unsqueeze(-1)
    for _ in range(int(iters)):
        d2 = (votes - m.unsqueeze(1)).pow(2).sum(-1)                     # (B, N, K)
        wk = torch.softmax(logc - d2 / s2, dim=1)
        m = torch.einsum("bnk,bnkd->bkd", wk, votes)
    d2 = (votes - m.unsqueeze(1)).pow(2).sum(-1)
    agree = (c.unsqueeze(-1) * torch.exp(-d2 / s2)).sum(1) / c.sum(1, keepdim=True)
    return m, agree


def fit_pose(model_kps: torch.Tensor, voted_kps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares rigid fit (eq. 7) of model keypoints (B, K, 3) m (object frame) onto
    voted keypoints (B, K, 3) m (centred camera frame): R (B, 3, 3), t (B, 3) with
    ``voted ~ R model + t``, i.e. T_cam_obj in the centred frame. Computed in float64."""
    R, t = kabsch_torch(model_kps.double(), voted_kps.double())
    return R.to(voted_kps.dtype), t.to(voted_kps.dtype)


def focal_loss(logit: torch.Tensor, target: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Binary focal loss (Lin et al.) of logits vs {0, 1} targets, mean over elements."""
    p = torch.sigmoid(logit)
    ce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    return ((1 - p_t) ** gamma * ce).mean()


# ------------------------------------------------------------------------------ network

class DMG6DNet(nn.Module):
    """DMG6D crop network (DMG6D), crop-network contract I/O (see module doc).

    Args:
        num_objects: objects with their own output layers.
        num_points: N points per crop the network is trained with (checks only).
        crop_size: S.
        in_channels: channels of ``img``, the normal-angle image (3).
        keypoints: per object a (Kp, 3) list of model keypoints (m, object frame); objects
            with fewer are padded by repeating their last keypoint. Required: the least-squares
            fit needs them (``train.run.default_net_kwargs`` passes the library's).
        keypoint_centres: per object the (3,) centre keypoint (m); None = the keypoint mean.
        img_widths: the shared image encoder's 4 stage widths; dec_widths: the decoder's PPM
            + 3 up-sampling widths; img_dim: per-point width of each image stream at the end.
        point_widths: point stream widths (input MLP, then the 4 encoder layers);
            point_dec_widths: the 3 decoder layers + the final up-sampling to all N points.
        point_k: neighbours of the point layers; point_ratio: subsampling per encoder layer.
        global_widths: width of F_global at each of the 7 fusions (4 encoder, 3 decoder);
            fusion_k: points per pixel in eq. 2.
        head_hidden: hidden widths of each detection head.
        point_scale: points x this inside the network (m -> dm); offsets are predicted in
            these units and divided by it.
        vote_bandwidth: mean-shift kernel width as a fraction of the object's keypoint
            radius (max keypoint distance from the centre); vote_iters: mean-shift steps.
        seg_weight: weight of the segmentation focal loss; seg_tol: a point is "on the
            object" when within seg_tol x diameter of the GT model surface.
        pose_weight: weight of the fitted pose's ADD(-S) in the loss (0 = the paper's loss).
        gff: the global feature fusion modules (False = the paper's ablation "w/o GFF": the
            three streams run separately and meet only in the per-point embedding).
        normal_angle: the normal-angle image stream (False = the paper's ablation without it:
            the image encoder sees the depth image only and the embedding has no angle part).
    forward(img (B,C,S,S), points (B,N,3) m centred, choose (B,N) int64, obj_idx (B,) int64) ->
        {"R" (B,N,3,3) and "trans" (B,N,3) m: the fitted pose at every point, "conf" (B,N)
         segmentation probability (the vote weights), "emb" (B,N,D), "kp_offsets" (B,N,Kp,3) m,
         "ctr_offsets" (B,N,3) m, "seg_logit" (B,N), "keypoints" (B,Kp+1,3) m voted (centre
         last), "agreement" (B,Kp+1), "pose_score" (B,) in (0,1)}.
    """

    settings = {"gff": "global feature fusion (III-D) after every encoder and decoder stage",
                "normal_angle": "the normal-vector-angle image stream (III-B)"}

    def __init__(self, num_objects: int, num_points: int, crop_size: int, in_channels: int = 3, *,
                 keypoints: Sequence | None = None, keypoint_centres: Sequence | None = None,
                 img_widths: Sequence[int] = (16, 32, 48, 64), dec_widths: Sequence[int] = (48, 32, 32, 32),
                 img_dim: int = 32, point_widths: Sequence[int] = (16, 32, 48, 64, 64),
                 point_dec_widths: Sequence[int] = (64, 48, 32, 32), point_k: int = 8, point_ratio: int = 2,
                 global_widths: Sequence[int] = (32, 32, 48, 48, 48, 32, 32), fusion_k: int = 4,
                 head_hidden: Sequence[int] = (64, 32), point_scale: float = 10.0, vote_bandwidth: float = 0.15,
                 vote_iters: int = 3, seg_weight: float = 1.0, seg_tol: float = 0.1, pose_weight: float = 0.0,
                 gff: bool = True, normal_angle: bool = True):
        super().__init__()
        if num_objects < 1:
            raise InputError(f"DMG6DNet: num_objects must be >= 1, got {num_objects}")
        if len(img_widths) != 4 or len(point_widths) != 5 or len(point_dec_widths) != 4 or len(global_widths) != 7:
            raise InputError("DMG6DNet: need 4 img_widths, 5 point_widths (input + 4 layers), 4 point_dec_widths "
                             f"and 7 global_widths, got {len(img_widths)}, {len(point_widths)}, "
                             f"{len(point_dec_widths)}, {len(global_widths)}")
        self.num_objects, self.num_points = int(num_objects), int(num_points)
        self.crop_size, self.in_channels = int(crop_size), int(in_channels)
        self.point_scale, self.vote_iters = float(point_scale), int(vote_iters)
        self.vote_bandwidth, self.seg_weight, self.seg_tol = float(vote_bandwidth), float(seg_weight), float(seg_tol)
        self.pose_weight = float(pose_weight)
        self.gff, self.normal_angle = bool(gff), bool(normal_angle)
        self.fill_sizes = (3, 5, 9, 17)
        self.channels_last = False   # set by fused_for_inference(): oneDNN convolutions are faster so
        kp, ctr = self._keypoint_tensors(keypoints, keypoint_centres, num_objects)
        self.register_buffer("model_keypoints", kp, persistent=False)        # (K_obj, Kp, 3) m
        self.register_buffer("model_centres", ctr, persistent=False)         # (K_obj, 3) m
        self.num_keypoints = kp.shape[1]
        iw, dw = [int(w) for w in img_widths], [int(w) for w in dec_widths]
        pw, pdw, gw = [int(w) for w in point_widths], [int(w) for w in point_dec_widths], [int(w) for w in global_widths]
        self.image = SharedImageEncoder(in_channels, iw)
        self.decoder = UperDecoder(iw, dw)
        self.point_in = mlp((3, pw[0]))
        self.point_down = nn.ModuleList(PointDown(pw[i], pw[i + 1], point_k, point_ratio) for i in range(4))
        # decoder point layers: level 4 -> 3 -> 2 -> 1 (skips at levels 3, 2, 1), then -> 0 (all N points)
        self.point_up = nn.ModuleList([PointUp(pw[4], pw[3], pdw[0]), PointUp(pdw[0], pw[2], pdw[1]),
                                       PointUp(pdw[1], pw[1], pdw[2])])
        self.point_final = PointUp(pdw[2], pw[0], pdw[3])
        if self.gff:
            enc = [GlobalFeatureFusion(iw[i], pw[i + 1], gw[i], fusion_k, self.normal_angle) for i in range(4)]
            dec = [GlobalFeatureFusion(dw[i + 1], pdw[i], gw[4 + i], fusion_k, self.normal_angle) for i in range(3)]
            self.fusion = nn.ModuleList(enc + dec)
        else:
            self.fusion = None
        self.img_head = nn.Linear(dw[3], img_dim)
        self.emb_dim = (2 if self.normal_angle else 1) * int(img_dim) + pdw[3]
        K = self.num_keypoints
        self.kp_head = KeypointDetectionHead(num_objects, self.emb_dim, head_hidden, 3 * K)
        self.ctr_head = KeypointDetectionHead(num_objects, self.emb_dim, head_hidden, 3)
        self.seg_head = KeypointDetectionHead(num_objects, self.emb_dim, head_hidden, 1)
        with torch.no_grad():  # start confident that the crop's points are on the object
            self.seg_head.out.bias.fill_(2.0)

    @staticmethod
    def _keypoint_tensors(keypoints, centres, num_objects: int) -> tuple[torch.Tensor, torch.Tensor]:
        if keypoints is None:
            raise InputError("DMG6DNet: keypoints (per object a (Kp, 3) list, metres) are required; "
                             "train.run.default_net_kwargs gives the library's")
        kps = [torch.as_tensor(k, dtype=torch.float32).reshape(-1, 3) for k in keypoints]
        if len(kps) != num_objects or any(len(k) < 3 for k in kps):
            raise InputError(f"DMG6DNet: need one keypoint list of >= 3 keypoints per object ({num_objects}), "
                             f"got {[len(k) for k in kps]}")
        n = max(len(k) for k in kps)
        kp = torch.stack([k[torch.clamp(torch.arange(n), max=len(k) - 1)] for k in kps])
        if centres is None:
            ctr = torch.stack([k.mean(0) for k in kps])
        else:
            ctr = torch.as_tensor(centres, dtype=torch.float32).reshape(-1, 3)
            if len(ctr) != num_objects:
                raise InputError(f"DMG6DNet: need one keypoint centre per object ({num_objects}), got {len(ctr)}")
        return kp, ctr

    def fused_for_inference(self) -> "DMG6DNet":
        """A copy for CPU inference (eval mode, every BatchNorm folded into its convolution,
        channels-last image maps): the same outputs to float rounding. Keep the original for
        training and checkpoints (the copy's state dict has the folded layout)."""
        fuse = bn_fuser()
        net = copy.deepcopy(self).eval()
        with torch.no_grad():
            fuse_trunk_(net.image.trunk)
            net.decoder.ppm_out = fuse(net.decoder.ppm_out)
            net.decoder.ups = nn.ModuleList(fuse(m) for m in net.decoder.ups)
            for f in net.fusion or ():
                f.fuse_global, f.fuse_dpt = fuse(f.fuse_global), fuse(f.fuse_dpt)
                if f.fuse_nv is not None:
                    f.fuse_nv = fuse(f.fuse_nv)
        net.to(memory_format=torch.channels_last)
        net.channels_last = True
        return net

    @staticmethod
    def tiny_kwargs() -> dict:
        """Very narrow sizes for tests and smoke runs (``cellpose6d train --tiny``)."""
        return dict(img_widths=(8, 16, 16, 16), dec_widths=(16, 16, 16, 16), img_dim=16,
                    point_widths=(16, 16, 32, 32, 32), point_dec_widths=(32, 32, 32, 32),
                    global_widths=(16, 16, 16, 16, 16, 16, 16), head_hidden=(32,))

    # -- voting + least squares ----------------------------------------------------------------
    def object_keypoints(self, obj_idx: torch.Tensor) -> torch.Tensor:
        """(B, Kp + 1, 3) model keypoints (m, object frame) of each crop's object, centre last."""
        return torch.cat([self.model_keypoints[obj_idx], self.model_centres[obj_idx].unsqueeze(1)], dim=1)

    def vote(self, points: torch.Tensor, kp_offsets: torch.Tensor, ctr_offsets: torch.Tensor, conf: torch.Tensor,
             obj_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Keypoint voting: points (B, N, 3) m, kp_offsets (B, N, Kp, 3) m, ctr_offsets (B, N, 3)
        m, conf (B, N) -> (keypoints (B, Kp+1, 3) m voted, centre last; agreement (B, Kp+1);
        pose score (B,) in (0, 1))."""
        votes = points.unsqueeze(2) + torch.cat([kp_offsets, ctr_offsets.unsqueeze(2)], dim=2)
        model = self.object_keypoints(obj_idx)
        radius = (model - model[:, -1:]).norm(dim=-1).amax(-1).clamp_min(1e-3)
        kps, agree = vote_keypoints(votes, conf, self.vote_bandwidth * radius, self.vote_iters)
        return kps, agree, (agree.mean(-1) * conf.mean(-1)).clamp(1e-6, 1 - 1e-6)

    def vote_and_fit(self, points: torch.Tensor, kp_offsets: torch.Tensor, ctr_offsets: torch.Tensor,
                     conf: torch.Tensor, obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """Keypoint voting (:meth:`vote`) + least squares (:func:`fit_pose`): {"R" (B,3,3), "t"
        (B,3) centred frame, "keypoints" (B,Kp+1,3) m, "agreement" (B,Kp+1), "score" (B,)}."""
        kps, agree, score = self.vote(points, kp_offsets, ctr_offsets, conf, obj_idx)
        R, t = fit_pose(self.object_keypoints(obj_idx), kps)
        return {"R": R, "t": t, "keypoints": kps, "agreement": agree, "score": score}

    def select_poses(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor] | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The voted + fitted pose of each crop: (R (B, 3, 3), t (B, 3) centred frame, score (B,))."""
        return out["R"][:, 0], out["trans"][:, 0], out["pose_score"]

    # -- forward -------------------------------------------------------------------------------
    # In three parts (the split contract of nn.crop_net): the k-NN searches of the point
    # layers and of the fusions (they depend on the points and their pixels only), the layers
    # with the voting (what an ONNX graph holds), the least-squares fit (SVD) after them.
    graph_outputs = ("conf", "emb", "kp_offsets", "ctr_offsets", "seg_logit", "keypoints", "agreement",
                     "pose_score")
    min_points = 3   # fewest points per crop

    @property
    def graph_inputs(self) -> tuple[str, ...]:
        fuse = tuple(f"knn_fuse{i}" for i in range(7)) if self.fusion is not None else ()
        return (("img", "points", "choose", "obj_idx") + tuple(f"knn_down{i}" for i in range(4))
                + tuple(f"knn_up{i}" for i in range(4)) + fuse)

    def point_levels(self, points: torch.Tensor, choose: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """xyz (x point_scale) and normalised pixel positions (B, n_l, 2) of the 5 point levels."""
        xyz, grids = [points * self.point_scale], [point_grid(choose, self.crop_size)]
        for layer in self.point_down:
            xyz.append(xyz[-1][:, ::layer.ratio])
            grids.append(grids[-1][:, ::layer.ratio])
        return xyz, grids

    def prepare(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """The graph's inputs: the contract's four, each encoder layer's k-NN (B, n_l+1, k) among
        the previous level, each decoder layer's nearest coarser point (B, n_l) (levels 3, 2,
        1, 0) and each fusion's k points nearest every map pixel (B, hw, k)."""
        xyz, _ = self.point_levels(points, choose)
        down, up = [], []
        with torch.no_grad():
            for i, layer in enumerate(self.point_down):
                # one distance matrix per level pair: the kept points' k nearest previous points
                # (PointDown.neighbours) and, down its columns, each previous point's nearest kept
                # point (PointUp.nearest; exact differences, so the same values either way round)
                d = torch.cdist(xyz[i + 1], xyz[i], compute_mode="donot_use_mm_for_euclid_dist")
                down.append(smallest_k(d, layer.k))
                # the first of equally near ones in both; numpy's is several times faster on the
                # CPU (a reduction over the middle axis, no parallel region)
                up.append(torch.from_numpy(d.numpy().argmin(1)) if d.device.type == "cpu" else d.argmin(1))
        knn = down + [up[lvl] for lvl in (3, 2, 1, 0)]
        if self.fusion is not None:
            S, sizes = self.crop_size, self.image.stage_sizes(self.crop_size)
            # encoder fusion i: stage i's map and point level i + 1; decoder fusion 4 + i: stage
            # 2 - i's map size and level 3 - i, the same pairs as encoder fusions 2, 1, 0
            levels = [choose]
            for layer in self.point_down:
                levels.append(levels[-1][:, ::layer.ratio])
            enc = [f.neighbours(levels[i + 1], S, sizes[i], sizes[i]) for i, f in enumerate(self.fusion[:4])]
            knn += enc + [enc[2 - i] if self.fusion[4 + i].k == self.fusion[2 - i].k else
                          self.fusion[4 + i].neighbours(levels[3 - i], S, sizes[2 - i], sizes[2 - i])
                          for i in range(3)]
        return dict(zip(self.graph_inputs, (img, points, choose, obj_idx, *knn)))

    def graph(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor,
              *knn: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The layers and the voting: tensors named by ``graph_outputs``; ``knn`` from :meth:`prepare`."""
        B, N, _ = points.shape
        S = self.crop_size
        down, up, fuse = knn[:4], knn[4:8], knn[8:]
        dimg = depth_image_from_points(points, choose, S, self.point_scale, self.fill_sizes).to(img.dtype)
        xyz, grids = self.point_levels(points, choose)
        feats = [self.point_in(xyz[0])]
        n_img = 2 if self.normal_angle else 1
        x = torch.cat([dimg, img], dim=0) if self.normal_angle else dimg     # depth | angle, shared encoder
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        skips = []
        for i in range(4):
            x = self.image.stage(i, x)
            _, nf = self.point_down[i](xyz[i], feats[-1], down[i])
            x, nf = self._fuse(i, x, nf, grids[i + 1], fuse)
            feats.append(nf)
            skips.append(x)
        y = self.decoder.start(skips[3])
        pf = feats[4]
        for i in range(3):
            lvl = 3 - i                                                       # point level 3, 2, 1
            y = self.decoder.up(i, y, skips[2 - i])
            pf = self.point_up[i](pf, feats[lvl], up[i])
            y, pf = self._fuse(4 + i, y, pf, grids[lvl], fuse)
        pf = self.point_final(pf, feats[0], up[3])                            # (B, N, C)
        f_img = self.img_head(sample_map(y, torch.cat([grids[0]] * n_img, dim=0)))  # last bilinear up-sampling
        emb = torch.cat([*f_img.unflatten(0, (n_img, -1)).unbind(0), pf], dim=-1)   # (B, N, D)
        K = self.num_keypoints
        kp_off = self.kp_head(emb, obj_idx).view(B, N, K, 3) / self.point_scale
        ctr_off = self.ctr_head(emb, obj_idx) / self.point_scale
        seg_logit = self.seg_head(emb, obj_idx).squeeze(-1)
        conf = torch.sigmoid(seg_logit)
        kps, agree, score = self.vote(points, kp_off, ctr_off, conf, obj_idx)
        return conf, emb, kp_off, ctr_off, seg_logit, kps, agree, score

    def finish(self, raw: dict[str, torch.Tensor], points: torch.Tensor, obj_idx: torch.Tensor
               ) -> dict[str, torch.Tensor]:
        """The contract's outputs from the graph's: the least-squares fit of the voted keypoints
        becomes every point's "R" / "trans"."""
        B, N, _ = points.shape
        R, t = fit_pose(self.object_keypoints(obj_idx), raw["keypoints"])
        return {"R": R[:, None].expand(B, N, 3, 3), "trans": t[:, None].expand(B, N, 3), "conf": raw["conf"],
                "emb": raw["emb"], "kp_offsets": raw["kp_offsets"], "ctr_offsets": raw["ctr_offsets"],
                "seg_logit": raw["seg_logit"], "keypoints": raw["keypoints"], "agreement": raw["agreement"],
                "pose_score": raw["pose_score"]}

    def forward(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        check_crop_inputs(img, points, choose, obj_idx, self.num_objects, self.crop_size, self.in_channels,
                          "DMG6DNet", self.min_points)
        raw = self.graph(*self.prepare(img, points, choose, obj_idx).values())
        return self.finish(dict(zip(self.graph_outputs, raw)), points, obj_idx)

    def _fuse(self, i: int, x: torch.Tensor, pf: torch.Tensor, grid: torch.Tensor, knn: Sequence[torch.Tensor]
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """Fusion ``i`` (0-3 encoder, 4-6 decoder) of the image batch x ((n_img B, C, h, w):
        depth, then angle) with the point features pf (B, n, C_p), ``knn[i]`` its pixels' nearest
        points; identity without GFF."""
        if self.fusion is None:
            return x, pf
        # depth | angle halves of the batch, without the batch size as a constant (ONNX)
        xs = x.unflatten(0, (2 if self.normal_angle else 1, -1))
        dpt, nv, pf = self.fusion[i](xs[0], xs[1] if self.normal_angle else None, pf, grid, knn[i])
        return (torch.cat([dpt, nv], dim=0) if nv is not None else dpt), pf

    # -- loss ----------------------------------------------------------------------------------
    def training_loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], objs,
                      model_pts: torch.Tensor, conf_weight: float = 0.0, discrete_sym_loss: str = "min-add"
                      ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Keypoint/centre offset L1 (min over symmetries) + seg_weight x focal segmentation loss.

        out: this network's forward; batch: points (B,N,3), obj_idx (B,), R_gt (B,3,3), t_gt (B,3)
        (centred frame); objs: ``train.loop.ObjectTensors`` (sym_T, points, diameters,
        symmetric); model_pts (B,M,3) m for the logged ADD(-S). ``conf_weight`` (eq. 6 of the
        per-point-pose networks) is not used. Offsets are compared in network units (x
        point_scale). ``discrete_sym_loss`` is not used either (the keypoint loss is always the
        minimum over the symmetries). Returns (loss, {"dis": (B,) ADD(-S) m of the fitted pose,
        "kp": (B,) offset L1, "seg": () focal loss}); + pose_weight x point_scale x ADD(-S) when set."""
        from ..nn.losses import add_distances, transform

        pts, oi = batch["points"], batch["obj_idx"]
        R_gt, t_gt = batch["R_gt"], batch["t_gt"]
        B, N, _ = pts.shape
        oic = oi.cpu()
        # segmentation target: the point lies within seg_tol * diameter of the GT model surface
        with torch.no_grad():
            p_obj = torch.einsum("bji,bnj->bni", R_gt, pts - t_gt.unsqueeze(1))      # R_gt^T (p - t)
            d = torch.cdist(p_obj, objs.points[oic].to(pts.device)).amin(-1)          # (B, N)
            on = (d < self.seg_tol * objs.diameters[oic].to(pts.device).unsqueeze(1)).to(pts.dtype)
        # keypoint targets under every symmetry S of the object: keypoints of T_gt @ S
        Sym = objs.sym_T[oic].to(pts.device)                                          # (B, S, 4, 4)
        model = self.object_keypoints(oi)                                             # (B, K, 3)
        kp_s = torch.einsum("bsij,bkj->bski", Sym[..., :3, :3], model) + Sym[:, :, None, :3, 3]
        kp_cam = torch.einsum("bij,bskj->bski", R_gt, kp_s) + t_gt[:, None, None]      # (B, S, K, 3)
        target = (kp_cam.unsqueeze(2) - pts[:, None, :, None]) * self.point_scale    # (B, S, N, K, 3)
        pred = torch.cat([out["kp_offsets"], out["ctr_offsets"].unsqueeze(2)], dim=2) * self.point_scale
        w = on + 1e-3
        w = w / w.sum(1, keepdim=True)
        l1 = ((pred.unsqueeze(1) - target).abs().sum(-1).mean(-1) * w.unsqueeze(1)).sum(-1)   # (B, S)
        kp_loss = l1.amin(1)
        seg = focal_loss(out["seg_logit"], on)
        loss = kp_loss.mean() + self.seg_weight * seg
        pred_pts = transform(out["R"][:, 0].float(), out["trans"][:, 0].float(), model_pts)
        dis = add_distances(pred_pts, transform(R_gt, t_gt, model_pts), objs.symmetric[oic].to(pts.device))
        if self.pose_weight > 0:   # through the voting and the SVD of the least-squares fit
            loss = loss + self.pose_weight * self.point_scale * dis.mean()
        return loss, {"dis": dis.detach(), "kp": kp_loss.detach(), "seg": seg.detach()}


class DMG6DEstimator(FusedCropEstimator):
    """Registry ``dmg6d-depth``: :class:`DMG6DNet` behind the generic crop estimator (the pose
    is the network's voted + least-squares keypoint fit, see :meth:`DMG6DNet.select_poses`).
    Depth-only by design: use the ``.depth`` factory. ``fuse``: :meth:`DMG6DNet.fused_for_inference`.
    """

    network_cls = DMG6DNet
    arch_name = "dmg6d"

