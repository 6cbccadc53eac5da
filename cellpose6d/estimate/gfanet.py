"""GFA-Net: RGB-only dense 2D-3D correspondences + per-pixel weights + weighted PnP.

Paper parts (section 3) and what they are here, CPU-scaled::

    img (B,3,S,S) RGB crop [+ instance-mask channel + CoordConv x / y channels]
      --FeatureExtractor (3.2; HRNet in the paper, here the ResNet-18-structured trunk of
        cellpose6d.nn.resnet, stage outputs at strides 4/8/16/32 = HRNet's 4 branches)-->
        I_1..I_4 multi-scale maps
      --PointwiseFeatureAttention on each I_i (3.3, eqs. 1-5: 1D pooling along W and H,
        shared 1x1 conv F_r + BN + ReLU, split, F_h / F_w + sigmoid, O = I * f_h * f_w)-->
      --GeometryFeatureAggregation (3.4, GFAM: I_2..I_4 resampled to I_1's scale and
        concatenated, 1x1 fusion F_f -> F_in; query/key 1x1 convs (C -> C/2) give the
        pixel-pixel weights w_ij = softmax(Q K); SE channel attention G_i of each scale,
        concatenated to G_in; V = lambda(G_in * F_in); F_att = tau(V w^T); F_out = F_att + F_in)-->
      --CoordinateWeightHead (the "separation" of F_out into M_GC and W_GA): x2 upsampling
        with the stride-2 stem feature, sampled at the ``choose`` pixels, per-point MLP with
        per-object outputs --> object coordinates M_GC (B,N,3) m (object frame; the outputs
        are in units of the object's coordinate box: centre + half-extent * o) and weights
        W_GA = sigmoid(logit) (B,N) in (0, 1)
    select_poses: 2D crop pixels (choose % S, choose // S) + M_GC with the crop intrinsics
      K_crop --> cv2.solvePnPRansac (EPnP) --> weighted Gauss-Newton / LM on the inliers'
      reprojection error, each residual multiplied by its W_GA (EPro-PnP's weighting
      convention, 3.5.2) --> camera-frame pose --> centred frame (t - centroid).

RGB-only: the network reads the RGB crop only, and inference reads the frame's RGB image and
the instance mask only (:func:`rgb_crop`: the box from the mask, the N pixels spread over the
mask): a frame without depth works, a frame with depth gives the same poses. In training
(rendered frames), the sampled pixels are mask pixels with rendered depth, whose GT object
coordinates ``R_gt^T (p - t_gt)`` are the targets; ``points`` never enter a layer (tested).
The framework's modality name is ``rgbd`` (registry ``gfanet-rgbd``) for that reason only.

Deviation from the paper in idea (not only in scale): the paper trains through EPro-PnP, a
probabilistic PnP layer whose KL loss on the pose distribution trains coordinates and
weights end to end from the pose. Here nothing is differentiated through PnP: the
coordinates are trained by their L1 loss, the weights by an eq.-6-style confidence loss
(below), and the pose is RANSAC EPnP + a weighted Levenberg-Marquardt refinement at
inference. Substitutions of scale (CPU): HRNet -> narrow ResNet-18 trunk; the paper's "f_ij
up-sampled through stride-2 3x3 convolutions" is read as HRNet's low->high fusion: 1x1 conv
+ bilinear upsampling; softmax normalises w_ij (as in non-local blocks; the paper leaves the
normalisation unstated).

Inputs beyond the paper's RGB crop (``mask_input``, ``coord_input``, both on by default; off
= the RGB-only trunk input). A crop of a part in a bin holds its neighbours too, and the RGB
crop alone does not say which of them the pixels belong to: a fourth channel is the target
instance's mask, rasterised from the ``choose`` pixels (which inference spreads over the
instance mask and training samples from it) and closed by a 5 x 5 max-pool, so training and
inference build it the same way and no depth is read. The paper gets the same cue from its
zoomed-in detection crop. Two CoordConv channels (x, y of the pixel in the crop, in [-1, 1])
tell the fully convolutional trunk where a pixel lies, which dense coordinate regression
needs (a translation-equivariant trunk otherwise has to infer it from padding). The
coordinate head's outputs are normalised per object (``coord_boxes``: each object's [min,
max] of its model points, set by training from the library; GDR-Net / CDPN normalise their
coordinate maps the same way), so every part's targets span about [-1, 1] whatever its size.

Loss (``GFANet.training_loss``): the paper's L1 on M_GC (3.5.1), per pixel, divided by the
object diameter (so parts of all sizes weigh alike), plus the weight term
``mean(e_i c_i - w log c_i)`` with the per-pixel error e_i detached (DenseFusion eq. 6 form,
``w`` = TrainConfig.conf_weight): its optimum is ``c_i = min(1, w / e_i)``, a weight that
falls with the pixel's expected coordinate error, which is what the PnP weights should be.
Symmetric parts: their object coordinates are ambiguous; the coordinate loss of a sample is
the minimum over the object's symmetry transforms ``objs.sym_T`` (discrete ones, continuous
ones sampled in 36 steps) of the loss against ``S_k^-1 R_gt^T (p - t_gt)`` (the GT pose
``T_gt S_k`` is as valid as ``T_gt``); one k per sample, so the target is one rigid map.

Outputs "R" / "trans" (the per-point pose fields of the crop-network contract) are NaN:
the pose needs PnP with the crop intrinsics, which ``forward`` does not get, so it exists
only in :meth:`GFANet.select_poses` (used by the crop estimator's estimate(),
evaluation and refiner training). A caller that reads the per-point fields instead gets NaN,
never a plausible-looking pose.
"""
from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ConfigError, InputError, StageError
from ..nn.crop_net import check_crop_inputs
from ..nn.heads import PerObjectLinear
from ..nn.resnet import ResNet18Trunk
from ..types import Frame, Instance
from ..types import mask_box as pixel_box
from .crops import (Crop, CropConfig, CropPoseEstimator, box_affine, mask_box, normalise_image, sample_indices,
                    warp)

PNP_MIN_POINTS = 6


# ------------------------------------------------------------------------------ network parts

class FeatureExtractor(nn.Module):
    """Multi-scale features of an RGB crop (3.2; the paper's HRNet, here a narrow
    ResNet-18-structured trunk). (B, 3, S, S) -> stem (B, w0, S/2, S/2) and
    [I_1 .. I_4] at strides 4, 8, 16, 32 with ``widths`` channels."""

    def __init__(self, in_channels: int = 3, widths: Sequence[int] = (16, 32, 64, 128)) -> None:
        super().__init__()
        self.trunk = ResNet18Trunk(in_channels, widths, dilate_last=False, stem_pool=True)
        self.widths = [int(w) for w in widths]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        t = self.trunk
        s = t.stem[:3](x)            # conv-BN-ReLU, stride 2
        i1 = t.layer1(t.stem[3](s))  # max-pool: stride 4
        i2 = t.layer2(i1)
        i3 = t.layer3(i2)
        i4 = t.layer4(i3)
        return s, [i1, i2, i3, i4]


class PointwiseFeatureAttention(nn.Module):
    """PFA (3.3, eqs. 1-5): x_h = mean over W, x_w = mean over H (two 1D poolings instead of
    one 2D global pooling, so the position along each axis survives), concatenated along the
    spatial axis, shared 1x1 conv F_r to C/r + BN + ReLU (delta), split, 1x1 convs F_h, F_w
    back to C + sigmoid (gamma); O = I * f_h * f_w. (B, C, H, W) -> (B, C, H, W)."""

    def __init__(self, channels: int, reduction: int = 4, min_hidden: int = 8) -> None:
        super().__init__()
        hidden = max(int(min_hidden), int(channels) // int(reduction))
        self.f_r = nn.Sequential(nn.Conv2d(channels, hidden, 1, bias=False), nn.BatchNorm2d(hidden),
                                 nn.ReLU(inplace=True))
        self.f_h = nn.Conv2d(hidden, channels, 1)
        self.f_w = nn.Conv2d(hidden, channels, 1)

    def attention(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(f_h (B, C, H, 1), f_w (B, C, 1, W)) in (0, 1)."""
        H, W = x.shape[-2:]
        x_h = x.mean(dim=3, keepdim=True)                       # (B, C, H, 1)  eq. 1
        x_w = x.mean(dim=2, keepdim=True).transpose(2, 3)       # (B, C, W, 1)  eq. 2
        y = self.f_r(torch.cat([x_h, x_w], dim=2))              # (B, C/r, H+W, 1)  eq. 3
        y_h, y_w = torch.split(y, [H, W], dim=2)
        return torch.sigmoid(self.f_h(y_h)), torch.sigmoid(self.f_w(y_w.transpose(2, 3)))  # eqs. 4-5

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f_h, f_w = self.attention(x)
        return x * f_h * f_w


class SqueezeExcitation(nn.Module):
    """Channel attention of one scale (3.4, eqs. 10-11): G_i = sigmoid(W_1 ReLU(W_0 GAP(I_i))).
    (B, C_in, H, W) -> (B, C_out, 1, 1) in (0, 1)."""

    def __init__(self, c_in: int, c_out: int, reduction: int = 4) -> None:
        super().__init__()
        hidden = max(4, int(c_in) // int(reduction))
        self.w0 = nn.Linear(c_in, hidden)
        self.w1 = nn.Linear(hidden, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = x.mean(dim=(2, 3))
        return torch.sigmoid(self.w1(F.relu(self.w0(g))))[..., None, None]


class GeometryFeatureAggregation(nn.Module):
    """GFAM (3.4): multi-scale fusion + pixel-pixel attention + channel attention.

    ``in_widths``: channels of I_1..I_4; each scale is projected by a 1x1 conv (+ BN + ReLU)
    to ``scale_width`` and resampled to I_1's size (f_i1), the four are concatenated (I_c,
    4 * scale_width channels) and fused by the 1x1 conv F_f into F_in (C = ``channels``).
    Q = phi(F_in)^T, K = theta(F_in) (1x1 convs C -> C/2, flattened): w_ij = softmax_j(Q K /
    sqrt(C/2)) (HW x HW). G_in = concat_i SE_i(I_i) (each C/4 channels: C in all). V =
    lambda(G_in * F_in) (1x1, C -> C/2), F_att = tau(V w^T) (1x1, C/2 -> C), F_out = F_att + F_in.
    forward([I_1..I_4]) -> F_out (B, C, H_1, W_1); ``return_attention``: also w (B, HW, HW).
    ``attention=False``: F_out = F_in (no pixel-pixel or channel attention; w is None)."""

    def __init__(self, in_widths: Sequence[int], scale_width: int = 16, channels: int = 64,
                 attention: bool = True) -> None:
        super().__init__()
        if len(in_widths) != 4:
            raise InputError(f"GeometryFeatureAggregation: needs the 4 scales I_1..I_4, got {len(in_widths)} widths")
        if channels % 4 or channels < 8:
            raise InputError(f"GeometryFeatureAggregation: channels must be a multiple of 4 and >= 8, got {channels}")
        self.proj = nn.ModuleList(nn.Sequential(nn.Conv2d(int(c), scale_width, 1, bias=False),
                                                nn.BatchNorm2d(scale_width), nn.ReLU(inplace=True))
                                  for c in in_widths)
        self.f_f = nn.Sequential(nn.Conv2d(4 * scale_width, channels, 1, bias=False), nn.BatchNorm2d(channels),
                                 nn.ReLU(inplace=True))
        half = channels // 2
        self.attention = bool(attention)
        if self.attention:
            self.theta = nn.Conv2d(channels, half, 1)   # key
            self.phi = nn.Conv2d(channels, half, 1)     # query
            self.se = nn.ModuleList(SqueezeExcitation(int(c), channels // 4) for c in in_widths)
            self.lam = nn.Conv2d(channels, half, 1)     # value
            self.tau = nn.Conv2d(half, channels, 1)
        self.channels = int(channels)

    def forward(self, feats: list[torch.Tensor], return_attention: bool = False):
        size = feats[0].shape[-2:]
        scaled = [self.proj[0](feats[0])] + [
            F.interpolate(p(f), size=size, mode="bilinear", align_corners=False) for p, f in zip(self.proj[1:], feats[1:])]
        f_in = self.f_f(torch.cat(scaled, dim=1))                              # (B, C, H, W)
        if not self.attention:   # the ablation without GFAM's attention
            return (f_in, None) if return_attention else f_in
        B, C, H, W = f_in.shape
        q = self.phi(f_in).flatten(2).transpose(1, 2)                          # (B, HW, C/2)
        k = self.theta(f_in).flatten(2)                                        # (B, C/2, HW)
        w = torch.softmax(q @ k / math.sqrt(C // 2), dim=-1)                   # (B, HW, HW)
        g_in = torch.cat([se(f) for se, f in zip(self.se, feats)], dim=1)      # (B, C, 1, 1)
        v = self.lam(g_in * f_in).flatten(2)                                   # (B, C/2, HW)
        f_att = self.tau((v @ w.transpose(1, 2)).reshape(B, C // 2, H, W))     # sum_j w_ij v_j
        f_out = f_att + f_in
        return (f_out, w) if return_attention else f_out


class CoordinateWeightHead(nn.Module):
    """Separates F_out into the geometry coordinate map M_GC and the geometry attention
    weights W_GA at the sampled pixels. F_out (stride 4) is upsampled x2 and added to a 1x1
    projection of the stride-2 stem feature, a 3x3 conv + BN + ReLU gives the per-pixel
    feature, which is sampled bilinearly at the ``choose`` pixel centres (the point feature
    ``emb``); a per-point MLP with one output layer per object gives 3 coordinates (units of
    ``coord_scale`` m) and 1 weight logit.
    forward(f_out (B,C,S/4,S/4), stem (B,w0,S/2,S/2), choose (B,N), S, obj_idx (B,)) ->
        (coords (B,N,3) units, logit (B,N), emb (B,N,width))."""

    def __init__(self, num_objects: int, c_in: int, stem_width: int, width: int = 32, hidden: int = 64) -> None:
        super().__init__()
        self.skip = nn.Conv2d(stem_width, c_in, 1, bias=False)
        self.conv = nn.Sequential(nn.Conv2d(c_in, width, 3, padding=1, bias=False), nn.BatchNorm2d(width),
                                  nn.ReLU(inplace=True))
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(inplace=True))
        self.out = PerObjectLinear(num_objects, hidden, 4)
        self.width = int(width)

    def forward(self, f_out: torch.Tensor, stem: torch.Tensor, choose: torch.Tensor, S: int, obj_idx: torch.Tensor):
        emb = self.point_features(f_out, stem, choose, S)
        o = self.out(self.mlp(emb), obj_idx)
        return o[..., :3], o[..., 3], emb

    def point_features(self, f_out: torch.Tensor, stem: torch.Tensor, choose: torch.Tensor, S: int) -> torch.Tensor:
        """The per-pixel feature at the ``choose`` pixel centres, (B, N, width)."""
        x = F.interpolate(f_out, size=stem.shape[-2:], mode="bilinear", align_corners=False) + self.skip(stem)
        x = self.conv(x)
        u = (choose % S).to(x.dtype)
        v = torch.div(choose, S, rounding_mode="floor").to(x.dtype)
        # crop pixel centres in normalised coordinates (align_corners=False, like F.interpolate)
        grid = torch.stack([(u + 0.5) / S * 2 - 1, (v + 0.5) / S * 2 - 1], dim=-1).unsqueeze(1)
        emb = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return emb.squeeze(2).transpose(1, 2)                                  # (B, N, width)


class DenseCoordinateHead(CoordinateWeightHead):
    """The coordinate/weight head as a dense map (GDR-Net / CDPN style): the per-pixel
    feature of :class:`CoordinateWeightHead` upsampled bilinearly to the S x S crop, the same
    per-pixel MLP and per-object layer on every pixel (3 coordinates + 1 weight logit), plus
    a per-object visible-mask logit. The values at the ``choose`` pixels equal the sampled
    head's for the same weights (bilinear sampling at pixel centres = bilinear upsampling),
    so its layers warm-start from a sampled head's (only ``mask_out`` is new), and inference,
    which needs the ``choose`` pixels only, evaluates the MLP there only (the maps are for
    the training loss).
    maps(f_out, stem, S, obj_idx) -> (coords (B,3,S,S) units, logit (B,S,S), mask_logit
    (B,S,S), feat (B,width,S,S)); forward(..., maps=False) as the sampled head's, at the
    ``choose`` pixels, plus the mask logit there: (coords (B,N,3), logit (B,N), emb (B,N,width),
    mask_logit (B,N), the maps' first three when ``maps`` else None)."""

    def __init__(self, num_objects: int, c_in: int, stem_width: int, width: int = 32, hidden: int = 64) -> None:
        super().__init__(num_objects, c_in, stem_width, width, hidden)
        self.mask_out = PerObjectLinear(num_objects, hidden, 1)

    def maps(self, f_out: torch.Tensor, stem: torch.Tensor, S: int, obj_idx: torch.Tensor):
        x = F.interpolate(f_out, size=stem.shape[-2:], mode="bilinear", align_corners=False) + self.skip(stem)
        x = F.interpolate(self.conv(x), size=(S, S), mode="bilinear", align_corners=False)   # (B, width, S, S)
        B = x.shape[0]
        h = self.mlp(x.flatten(2).transpose(1, 2))                                        # (B, S*S, hidden)
        o = self.out(h, obj_idx).transpose(1, 2).reshape(B, 4, S, S)
        m = self.mask_out(h, obj_idx).reshape(B, S, S)
        return o[:, :3], o[:, 3], m, x

    def forward(self, f_out: torch.Tensor, stem: torch.Tensor, choose: torch.Tensor, S: int, obj_idx: torch.Tensor,
                maps: bool = False):
        if not maps:
            emb = self.point_features(f_out, stem, choose, S)
            h = self.mlp(emb)
            o = self.out(h, obj_idx)
            return o[..., :3], o[..., 3], emb, self.mask_out(h, obj_idx)[..., 0], None
        c, logit, m, x = self.maps(f_out, stem, S, obj_idx)
        idx = choose.unsqueeze(1)
        coords = c.flatten(2).gather(2, idx.expand(-1, 3, -1)).transpose(1, 2)             # (B, N, 3)
        emb = x.flatten(2).gather(2, idx.expand(-1, x.shape[1], -1)).transpose(1, 2)      # (B, N, width)
        return (coords, logit.flatten(1).gather(1, choose), emb, m.flatten(1).gather(1, choose),
                (c, logit, m))


# ------------------------------------------------------------------------------ weighted PnP

def _skew(a: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices."""
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], -1), np.stack([a[:, 2], z, -a[:, 0]], -1),
                     np.stack([-a[:, 1], a[:, 0], z], -1)], 1)


def reprojection_residuals(obj: np.ndarray, img: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
                           ) -> np.ndarray:
    """(n, 2) pixel residuals pi(K, R x + t) - u for object points obj (n, 3) m, pixels img
    (n, 2), K = (fx, fy, cx, cy); inf where a point lies at or behind the camera."""
    p = obj @ R.T + t
    z = p[:, 2]
    good = z > 1e-9
    zs = np.where(good, z, 1.0)
    r = np.stack([K[0] * p[:, 0] / zs + K[2], K[1] * p[:, 1] / zs + K[3]], -1) - img
    r[~good] = np.inf
    return r


def weighted_gauss_newton(obj: np.ndarray, img: np.ndarray, weights: np.ndarray, K: np.ndarray, R: np.ndarray,
                          t: np.ndarray, iters: int = 10, tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the weighted reprojection cost sum_i || w_i r_i ||^2 (px^2),
    each residual multiplied by its weight (EPro-PnP's convention). obj (n, 3) m object frame,
    img (n, 2) px, weights (n,) >= 0, K (fx, fy, cx, cy), initial R (3, 3), t (3,) m camera
    frame. Update: R <- exp([d_theta]x) R, t <- t + d_t (rad, m). Returns refined (R, t)."""
    obj, img = np.asarray(obj, np.float64), np.asarray(img, np.float64)
    w2 = np.asarray(weights, np.float64) ** 2
    R, t = np.array(R, np.float64), np.array(t, np.float64)

    def cost(R_, t_):
        r = reprojection_residuals(obj, img, K, R_, t_)
        return float(np.sum(w2[:, None] * r * r)) if np.isfinite(r).all() else np.inf

    c0, lam = cost(R, t), 1e-3
    for _ in range(int(iters)):
        a = obj @ R.T                        # R x
        p = a + t
        z = p[:, 2]
        if (z <= 1e-9).any():
            break
        r = np.stack([K[0] * p[:, 0] / z + K[2], K[1] * p[:, 1] / z + K[3]], -1) - img   # (n, 2)
        Dpi = np.zeros((len(p), 2, 3))
        Dpi[:, 0, 0] = K[0] / z
        Dpi[:, 0, 2] = -K[0] * p[:, 0] / z ** 2
        Dpi[:, 1, 1] = K[1] / z
        Dpi[:, 1, 2] = -K[1] * p[:, 1] / z ** 2
        J = np.concatenate([Dpi @ -_skew(a), Dpi], axis=2)          # (n, 2, 6): d r / d (theta, t)
        H = np.einsum("n,nki,nkj->ij", w2, J, J)
        g = np.einsum("n,nki,nk->i", w2, J, r)
        improved = False
        for _ in range(8):
            try:
                d = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            R1 = cv2.Rodrigues(d[:3].reshape(3, 1))[0] @ R
            t1 = t + d[3:]
            c1 = cost(R1, t1)
            if c1 < c0:
                R, t, improved = R1, t1, True
                lam = max(lam / 10, 1e-9)
                rel = (c0 - c1) / max(c0, 1e-300)
                c0 = c1
                break
            lam *= 10
        if not improved or rel < tol:
            break
    return R, t


def weighted_pnp(obj: np.ndarray, img: np.ndarray, weights: np.ndarray, K: np.ndarray, ransac_px: float = 2.0,
                 ransac_iters: int = 100, refine_iters: int = 10, min_points: int = PNP_MIN_POINTS,
                 ransac: bool = True, top_k: int = 0, refine_passes: int = 2
                 ) -> tuple[np.ndarray, np.ndarray, float, str]:
    """Pose from weighted 2D-3D correspondences.

    obj (n, 3) m object frame, img (n, 2) px, weights (n,) in [0, 1], K (fx, fy, cx, cy) px.
    ``cv2.solvePnPRansac`` (EPnP, threshold ``ransac_px``) on the correspondences with positive
    weight, then :func:`weighted_gauss_newton` on its inliers, then once more on the
    inliers of the refined pose. ``ransac=False``: EPnP on all of them, no inlier selection.
    ``top_k`` > 0: only the ``top_k`` correspondences of highest weight enter (fewer, better
    ones: RANSAC's cost grows with their number); ``refine_passes`` 1: the refinement on
    RANSAC's inliers only (no second inlier selection).
    Returns (R (3, 3), t (3,) m camera frame, score, reason): score = sum of the final
    inliers' weights / n (``top_k``: / the correspondences used; in [0, 1]); a failed solve
    gives (I, 0, 0.0, reason).
    """
    obj = np.asarray(obj, np.float64)
    img = np.asarray(img, np.float64)
    w = np.asarray(weights, np.float64)
    K = np.asarray(K, np.float64)
    n = len(obj)
    if obj.shape != (n, 3) or img.shape != (n, 2) or w.shape != (n,) or K.shape != (4,):
        raise InputError(f"weighted_pnp: expected obj (n, 3), img (n, 2), weights (n,), K (4,); got "
                         f"{obj.shape}, {img.shape}, {w.shape}, {K.shape}")
    fail = (np.eye(3), np.zeros(3), 0.0)
    ok = np.isfinite(obj).all(1) & np.isfinite(img).all(1) & np.isfinite(w) & (w > 0)
    n_pix = len(np.unique(np.round(img[ok], 3), axis=0)) if ok.any() else 0
    if n_pix < min_points:
        return (*fail, f"PnP needs {min_points} distinct weighted pixels, got {n_pix}")
    idx = np.nonzero(ok)[0]
    if 0 < top_k < len(idx):
        idx = np.sort(idx[np.argsort(-w[idx], kind="stable")[:int(top_k)]])
    Km = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    try:
        if ransac:
            good, rvec, tvec, inl = cv2.solvePnPRansac(obj[idx], img[idx], Km, None, iterationsCount=int(ransac_iters),
                                                       reprojectionError=float(ransac_px), confidence=0.999,
                                                       flags=cv2.SOLVEPNP_EPNP)
            inl = None if inl is None else idx[inl.ravel()]
        else:
            good, rvec, tvec = cv2.solvePnP(obj[idx], img[idx], Km, None, flags=cv2.SOLVEPNP_EPNP)
            inl = idx
    except cv2.error as e:
        return (*fail, f"PnP failed in OpenCV: {str(e).strip().splitlines()[-1]}")
    if not good or inl is None or len(inl) < min_points:
        return (*fail, f"PnP RANSAC found {0 if inl is None else len(inl)} inliers (< {min_points})")
    R, t = cv2.Rodrigues(rvec)[0], tvec.ravel().astype(np.float64)
    R, t = weighted_gauss_newton(obj[inl], img[inl], w[inl], K, R, t, refine_iters)
    if ransac and refine_passes > 1:
        res = np.linalg.norm(reprojection_residuals(obj[idx], img[idx], K, R, t), axis=1)
        inl2 = idx[res < ransac_px]
        if len(inl2) >= min_points:
            inl = inl2
            R, t = weighted_gauss_newton(obj[inl], img[inl], w[inl], K, R, t, refine_iters)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
        return (*fail, "PnP gave a pose behind the camera or non-finite")
    return R, t, float(w[inl].sum() / (len(idx) if top_k else n)), ""


# ------------------------------------------------------------------------------ network

class GFANet(nn.Module):
    """GFA-Net crop network (see module doc). RGB-only; crop-network contract I/O.

    Args:
        num_objects: objects with their own output layers.
        num_points: N points per crop used in training (checks only; any N works).
        crop_size: S (>= 32: the trunk's stride-32 stage needs >= 1 px).
        in_channels: 3 (RGB; the image channels of the contract's ``img``, without the added
            mask / CoordConv channels).
        trunk_widths: the 4 stage widths of the feature extractor.
        pfa_reduction: r of the PFA modules.
        scale_width, gfam_channels: GFAM's per-scale projection width and C.
        head_width, head_hidden: the coordinate/weight head's pixel-feature width (= emb
            width D) and MLP width.
        coord_scale: metres per output unit of the coordinate head where ``coord_boxes`` is None.
        mask_input: the instance-mask channel (rasterised from ``choose``, see the module doc).
        coord_input: the two CoordConv channels (crop x / y in [-1, 1]).
        coord_boxes: per object [[xmin, ymin, zmin], [xmax, ymax, zmax]] m, (num_objects, 2,
            3): the coordinate output o maps to centre + half-extent * o (None: coord_scale * o).
        pnp_ransac_px, pnp_ransac_iters, pnp_refine_iters: weighted-PnP settings (crop px).
        pfa: the PFA modules (False = the paper's ablation without PFA: I_1..I_4 go to GFAM as
            they are). gfam: GFAM's attention (False = the ablation without GFAM: F_out = F_in,
            the multi-scale fusion F_f alone, no pixel-pixel or channel attention).
    forward(img (B,3,S,S), points (B,N,3) [shape checks only], choose (B,N) int64, obj_idx (B,)
        int64) -> {"coords" (B,N,3) m object frame (M_GC), "conf" (B,N) in (0,1) (W_GA, the PnP
        weights), "emb" (B,N,D) per-point features, "R" (B,N,3,3) and "trans" (B,N,3) NaN
        (the pose comes from :meth:`select_poses`)}.
    """

    settings = {"pfa": "the point-wise feature attention on each scale (3.3)",
                "gfam": "GFAM's pixel-pixel and channel attention (3.4)",
                "mask_input": "the instance-mask input channel (not in the paper)",
                "coord_input": "the CoordConv x / y input channels (not in the paper)",
                "dense_head": "the dense coordinate-map head: coordinates, weight and visible-mask logit on every "
                              "crop pixel, trained on every mask pixel (GDR-Net / CDPN; not in the paper)",
                "pnp_points": "PnP on this many highest-weight correspondences (0: all N)",
                "pnp_refine_passes": "weighted refinements after RANSAC: 2 (again on the refined pose's inliers) or 1"}

    def __init__(self, num_objects: int, num_points: int, crop_size: int, in_channels: int = 3, *,
                 trunk_widths: Sequence[int] = (16, 32, 64, 128), pfa_reduction: int = 4, scale_width: int = 16,
                 gfam_channels: int = 64, head_width: int = 32, head_hidden: int = 64, coord_scale: float = 0.05,
                 pnp_ransac_px: float = 2.0, pnp_ransac_iters: int = 100, pnp_refine_iters: int = 10,
                 pfa: bool = True, gfam: bool = True, mask_input: bool = True, coord_input: bool = True,
                 coord_boxes: Sequence | None = None, dense_head: bool = False, pnp_points: int = 0,
                 pnp_refine_passes: int = 2, mask_loss_weight: float = 1.0) -> None:
        super().__init__()
        if num_objects < 1:
            raise InputError(f"GFANet: num_objects must be >= 1, got {num_objects}")
        if crop_size < 32:
            raise InputError(f"GFANet: crop_size must be >= 32 (stride-32 stage), got {crop_size}")
        self.num_objects, self.num_points = int(num_objects), int(num_points)
        self.crop_size, self.in_channels = int(crop_size), int(in_channels)
        self.coord_scale = float(coord_scale)
        self.mask_input, self.coord_input = bool(mask_input), bool(coord_input)
        # per-object box of the object coordinates: output o in about [-1, 1] -> centre + half * o (m)
        if coord_boxes is None:
            centre, half = torch.zeros(num_objects, 3), torch.full((num_objects, 3), float(coord_scale))
        else:
            b = torch.as_tensor(np.asarray(coord_boxes, dtype=np.float32))
            if tuple(b.shape) != (num_objects, 2, 3) or not bool((b[:, 1] > b[:, 0]).all()):
                raise InputError(f"GFANet: coord_boxes must be (num_objects={num_objects}, 2, 3) [min, max] per "
                                 f"object with max > min, got {tuple(b.shape)}")
            centre, half = (b[:, 0] + b[:, 1]) / 2, (b[:, 1] - b[:, 0]) / 2
        self.register_buffer("coord_centre", centre)
        self.register_buffer("coord_half", half)
        n_in = int(in_channels) + int(self.mask_input) + 2 * int(self.coord_input)
        if pnp_points < 0 or (0 < pnp_points < PNP_MIN_POINTS) or pnp_refine_passes not in (1, 2):
            raise InputError(f"GFANet: pnp_points must be 0 or >= {PNP_MIN_POINTS} and pnp_refine_passes 1 or 2, got "
                             f"{pnp_points}, {pnp_refine_passes}")
        self.pnp = dict(ransac_px=float(pnp_ransac_px), ransac_iters=int(pnp_ransac_iters),
                        refine_iters=int(pnp_refine_iters), top_k=int(pnp_points),
                        refine_passes=int(pnp_refine_passes))
        self.dense_head, self.mask_loss_weight = bool(dense_head), float(mask_loss_weight)
        self.features = FeatureExtractor(n_in, trunk_widths)
        self.pfa = (nn.ModuleList(PointwiseFeatureAttention(w, pfa_reduction) for w in self.features.widths)
                    if pfa else None)
        self.gfam = GeometryFeatureAggregation(self.features.widths, scale_width, gfam_channels, attention=gfam)
        head_cls = DenseCoordinateHead if self.dense_head else CoordinateWeightHead
        self.head = head_cls(num_objects, gfam_channels, self.features.widths[0], head_width, head_hidden)
        self.emb_dim = int(head_width)

    @staticmethod
    def tiny_kwargs() -> dict:
        """Very narrow sizes for tests and smoke runs (``cellpose6d train --tiny``)."""
        return dict(trunk_widths=(8, 16, 16, 32), pfa_reduction=4, scale_width=8, gfam_channels=32, head_width=16,
                    head_hidden=32)

    # The forward pass in three parts (the split contract of nn.crop_net): ``points`` never
    # enter the layers (RGB only), the layers are the whole graph, the NaN pose fields after it.
    graph_inputs = ("img", "choose", "obj_idx")
    graph_outputs = ("coords", "conf", "emb")

    def prepare(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """The graph's inputs: the contract's minus ``points``."""
        return dict(zip(self.graph_inputs, (img, choose, obj_idx)))

    def graph(self, img: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor, return_attention: bool = False
              ) -> tuple[torch.Tensor, ...]:
        """The layers: coords (B, N, 3) m, conf (B, N), emb (B, N, D) (+ GFAM's w last)."""
        r = self.layers(img, choose, obj_idx, return_attention)
        return (r["coords"], r["conf"], r["emb"]) + ((r["attention"],) if return_attention else ())

    def layers(self, img: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor, return_attention: bool = False,
               return_maps: bool = False) -> dict[str, torch.Tensor]:
        """The layers' outputs by name: coords (B, N, 3) m, conf (B, N) (the dense head: its
        weight times its visible-mask probability, so pixels it places off the part weigh
        little), emb (B, N, D), [attention]; ``return_maps`` (dense head): also coord_map
        (B, 3, S, S) m, conf_logit_map and mask_logit_map (B, S, S)."""
        stem, feats = self.features(self.network_input(img, choose))
        if self.pfa is not None:
            feats = [pfa(f) for pfa, f in zip(self.pfa, feats)]
        g = self.gfam(feats, return_attention=return_attention)
        f_out, att = g if return_attention else (g, None)
        h = self.head(f_out, stem, choose, self.crop_size, obj_idx, maps=return_maps) if self.dense_head else \
            self.head(f_out, stem, choose, self.crop_size, obj_idx)
        centre, half = self.coord_centre[obj_idx], self.coord_half[obj_idx]
        coords = centre.unsqueeze(1) + h[0] * half.unsqueeze(1)
        conf = torch.sigmoid(h[1]) * torch.sigmoid(h[3]) if self.dense_head else torch.sigmoid(h[1])
        r = {"coords": coords, "conf": conf, "emb": h[2]}
        if att is not None:
            r["attention"] = att
        if return_maps and self.dense_head:
            c, logit, m = h[4]
            r.update(coord_map=centre[..., None, None] + c * half[..., None, None], conf_logit_map=logit,
                     mask_logit_map=m)
        return r

    def network_input(self, img: torch.Tensor, choose: torch.Tensor) -> torch.Tensor:
        """The trunk's input (B, 3 [+1] [+2], S, S): the RGB crop, then (``mask_input``) the
        target instance's mask, rasterised from the ``choose`` pixels (all of them lie on the
        instance's mask) and closed by a 5 x 5 max-pool, so the network knows which of the
        parts in a bin crop it is to map, then (``coord_input``) CoordConv's x / y crop
        coordinates in [-1, 1]."""
        B, _, S, _ = img.shape
        parts = [img]
        if self.mask_input:
            m = torch.zeros(B, S * S, dtype=img.dtype, device=img.device).scatter(
                1, choose, torch.ones(choose.shape, dtype=img.dtype, device=img.device))
            parts.append(F.max_pool2d(m.view(B, 1, S, S), 5, stride=1, padding=2))
        if self.coord_input:
            r = (torch.arange(S, dtype=img.dtype, device=img.device) + 0.5) / S * 2 - 1
            parts += [r.view(1, 1, 1, S).expand(B, 1, S, S), r.view(1, 1, S, 1).expand(B, 1, S, S)]
        return torch.cat(parts, 1) if len(parts) > 1 else img

    def finish(self, raw: dict[str, torch.Tensor], points: torch.Tensor, obj_idx: torch.Tensor
               ) -> dict[str, torch.Tensor]:
        """The contract's outputs from the graph's: "R" / "trans" NaN (see the module doc)."""
        coords = raw["coords"]
        B, N = coords.shape[:2]
        nan = float("nan")
        out = {"coords": coords, "conf": raw["conf"], "emb": raw["emb"],
               "R": torch.full((B, N, 3, 3), nan, dtype=coords.dtype, device=coords.device),
               "trans": torch.full((B, N, 3), nan, dtype=coords.dtype, device=coords.device)}
        for k in ("attention", "coord_map", "conf_logit_map", "mask_logit_map"):
            if k in raw:
                out[k] = raw[k]
        return out

    def forward(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor,
                return_attention: bool = False) -> dict[str, torch.Tensor]:
        check_crop_inputs(img, points, choose, obj_idx, self.num_objects, self.crop_size, self.in_channels, "GFANet")
        raw = self.layers(*self.prepare(img, points, choose, obj_idx).values(), return_attention=return_attention,
                          return_maps=self.training)
        return self.finish(raw, points, obj_idx)

    # -- pose ------------------------------------------------------------------------------
    def select_poses(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Weighted PnP per crop (see :func:`weighted_pnp`): R (B,3,3), t (B,3) m in the centred
        frame (camera frame minus ``batch["centroid"]``), score (B,) in [0, 1]. Rows whose PnP
        fails get R = I, t = 0 (the crop centroid), score 0, and a reason in
        ``out["pose_notes"]`` (a list of B strings, "" where PnP worked)."""
        coords, conf = out["coords"], out["conf"]
        choose, K, cen = batch["choose"], batch.get("K_crop"), batch["centroid"]
        B = coords.shape[0]
        if K is None or tuple(K.shape) != (B, 4):
            raise InputError(f"GFANet.select_poses: batch needs K_crop (B={B}, 4) (fx, fy, cx, cy of the crop), got "
                             f"{None if K is None else tuple(K.shape)}")
        if coords.ndim != 3 or coords.shape[2] != 3 or tuple(conf.shape) != tuple(coords.shape[:2]) \
                or tuple(choose.shape) != tuple(coords.shape[:2]) or tuple(cen.shape) != (B, 3):
            raise InputError(f"GFANet.select_poses: expected coords (B, N, 3), conf/choose (B, N), centroid (B, 3); got "
                             f"{tuple(coords.shape)}, {tuple(conf.shape)}, {tuple(choose.shape)}, {tuple(cen.shape)}")
        S = self.crop_size
        X = coords.detach().cpu().double().numpy()
        W = conf.detach().cpu().double().numpy()
        ch = choose.detach().cpu().numpy()
        uv = np.stack([ch % S, ch // S], -1).astype(np.float64)
        Kn, Cn = K.detach().cpu().double().numpy(), cen.detach().cpu().double().numpy()
        Rs, ts, sc, notes = np.tile(np.eye(3), (B, 1, 1)), np.zeros((B, 3)), np.zeros(B), []
        for b in range(B):
            R, t, s, why = weighted_pnp(X[b], uv[b], W[b], Kn[b], **self.pnp)
            if s > 0:
                Rs[b], ts[b], sc[b] = R, t - Cn[b], s
            notes.append(why)
        out["pose_notes"] = notes
        dev, dt = coords.device, coords.dtype
        return (torch.as_tensor(Rs, dtype=dt, device=dev), torch.as_tensor(ts, dtype=dt, device=dev),
                torch.as_tensor(sc, dtype=dt, device=dev))

    # -- training --------------------------------------------------------------------------
    @staticmethod
    def coordinate_errors(coords: torch.Tensor, batch: dict[str, torch.Tensor], sym_T: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-pixel L1 coordinate error (B, N) m against the GT object coordinates
        ``S_k^-1 R_gt^T (p - t_gt)`` of the symmetry k (one per sample, (B,) returned) that
        minimises the sample's mean error. sym_T (B, K, 4, 4) the samples' symmetry transforms
        (identity first; padding identities are harmless)."""
        R_gt, t_gt, p = batch["R_gt"], batch["t_gt"], batch["points"]
        gt = torch.einsum("bji,bnj->bni", R_gt, p - t_gt.unsqueeze(1))               # R_gt^T (p - t_gt)
        Rk, tk = sym_T[..., :3, :3].to(gt), sym_T[..., :3, 3].to(gt)
        gt_k = torch.einsum("bkji,bknj->bkni", Rk, gt.unsqueeze(1) - tk.unsqueeze(2))  # S_k^-1 x
        e_k = (coords.unsqueeze(1) - gt_k).abs().sum(-1)                              # (B, K, N)
        k = e_k.detach().mean(-1).argmin(1)
        return e_k[torch.arange(len(k), device=k.device), k], k

    def training_loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], objs, model_pts: torch.Tensor,
                      conf_weight: float, discrete_sym_loss: str = "min-add"
                      ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Coordinate L1 / diameter + the weight term mean(e c - w log c) (e detached); see the
        module doc. Returns (loss, {"dis": (B, N) per-pixel L1 coordinate error in m (a proxy
        for the log; validation scores the PnP pose's ADD(-S)), "sym_k": (B,) symmetry used}).
        ``model_pts`` and ``discrete_sym_loss`` are unused (the loss is on coordinates, always
        the minimum over the symmetries)."""
        oi = batch["obj_idx"]
        if "coord_map" in out:
            return self.dense_loss(out, batch, objs, conf_weight)
        e, k = self.coordinate_errors(out["coords"], batch, objs.sym_T[oi.cpu()].to(out["coords"].device))
        d = objs.diameters[oi.cpu()].to(e).unsqueeze(1)
        e_rel = e / d
        c = out["conf"].clamp(1e-6, 1.0)
        loss = e_rel.mean() + (e_rel.detach() * c - float(conf_weight) * torch.log(c)).mean()
        return loss, {"dis": e.detach(), "sym_k": k}

    def dense_loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], objs, conf_weight: float
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The dense head's loss (GDR-Net / CDPN style), on the whole S x S crop map:
        L1 coordinate error / diameter averaged over every GT visible-mask pixel with depth,
        the weight term of :meth:`training_loss` on the same pixels, and ``mask_loss_weight``
        x BCE of the visible-mask logit on all pixels. Targets from the batch's
        ``depth_map`` (B, S, S) m and ``mask_map`` (B, S, S) bool (un-augmented, cut with the
        crop's box: :class:`cellpose6d.train.data.CropDataset` with ``dense_targets``), back-
        projected with ``K_crop``: ``R_gt^T (X_cam - t_cam)``; the symmetry k per sample is
        the one minimising the mean error at the ``choose`` pixels (chosen without gradient). Returns (loss, {"dis":
        (B, N) L1 error at the ``choose`` pixels in m, as the sampled loss logs, "sym_k"})."""
        if "depth_map" not in batch or "mask_map" not in batch:
            raise InputError("GFANet.dense_loss: the batch needs depth_map and mask_map (B, S, S) (a CropDataset with "
                             "dense_targets=True)")
        cmap = out["coord_map"]
        B, _, S, _ = cmap.shape
        z = batch["depth_map"].to(cmap).reshape(B, -1)                       # (B, S*S) m
        K = batch["K_crop"].to(cmap)
        r = torch.arange(S, dtype=cmap.dtype, device=cmap.device)
        u, v = r.repeat(S), r.repeat_interleave(S)                             # row-major crop pixels
        cam = torch.stack([(u - K[:, 2:3]) * z / K[:, 0:1], (v - K[:, 3:4]) * z / K[:, 1:2], z], -1)
        T = batch["T_cam_obj"].to(cmap)
        gt = torch.einsum("bji,bnj->bni", T[:, :3, :3], cam - T[:, None, :3, 3])   # (B, S*S, 3) object frame
        gm = batch["mask_map"].reshape(B, -1)
        valid = (gm & (z > 0)).to(cmap)
        n_valid = valid.sum(1).clamp_min(1.0)
        pred = cmap.flatten(2).transpose(1, 2)                                # (B, S*S, 3)
        oi = batch["obj_idx"].cpu()
        sym = objs.sym_T[oi].to(cmap)
        Rk, tk = sym[..., :3, :3], sym[..., :3, 3]
        with torch.no_grad():   # k from the N sampled pixels (all on the mask): 16x cheaper than the map
            ch = batch["choose"].unsqueeze(-1).expand(-1, -1, 3)
            gc, pc, vc = gt.gather(1, ch), pred.gather(1, ch), valid.gather(1, batch["choose"])
            gk = torch.einsum("bkji,bknj->bkni", Rk, gc.unsqueeze(1) - tk.unsqueeze(2))
            k = (((pc.unsqueeze(1) - gk).abs().sum(-1) * vc.unsqueeze(1)).sum(-1)).argmin(1)
        ar = torch.arange(B, device=cmap.device)
        g = torch.einsum("bji,bnj->bni", Rk[ar, k], gt - tk[ar, k].unsqueeze(1))
        d = objs.diameters[oi].to(cmap).unsqueeze(1)
        e_rel = (pred - g).abs().sum(-1) / d                                    # (B, S*S)
        c = torch.sigmoid(out["conf_logit_map"].reshape(B, -1)).clamp(1e-6, 1.0)
        coord = ((e_rel * valid).sum(1) / n_valid).mean()
        conf = (((e_rel.detach() * c - float(conf_weight) * torch.log(c)) * valid).sum(1) / n_valid).mean()
        mask = F.binary_cross_entropy_with_logits(out["mask_logit_map"].reshape(B, -1), gm.to(cmap))
        with torch.no_grad():
            dis = (pred - g).abs().sum(-1).gather(1, batch["choose"])
        return coord + conf + self.mask_loss_weight * mask, {"dis": dis, "sym_k": k}


def rgb_crop(rgb: np.ndarray, fx: float, fy: float, cx: float, cy: float, mask: np.ndarray, box: np.ndarray,
             cfg: CropConfig) -> Crop | str:
    """The RGB-only crop of one instance (inference), or a reason string when it cannot be made.

    rgb (H, W, 3) uint8 with intrinsics fx, fy, cx, cy (px); mask (H, W) bool; box (cu, cv,
    side) source px. The N pixels are spread evenly over the mask pixels inside the box
    (no depth is read); ``points`` are zeros (the network never reads them) and
    ``centroid`` is the camera origin, so the centred-frame pose is the camera-frame pose.
    """
    S, N = cfg.crop_size, cfg.num_points
    s, bu, bv = box_affine(box, S)
    cu, cv, side = box
    u0, v0, u1, v1 = pixel_box(mask)   # np.nonzero of the mask's bounding box only: ~20x faster
    vs, us = np.nonzero(mask[v0:v1, u0:u1])
    us, vs = us + u0, vs + v0
    inside = (us >= cu - side / 2) & (us < cu + side / 2) & (vs >= cv - side / 2) & (vs < cv + side / 2)
    us, vs = us[inside], vs[inside]
    n_valid = int(us.size)
    if n_valid < cfg.min_points:
        return f"only {n_valid} mask pixels (< {cfg.min_points} needed by the network)"
    sel = sample_indices(n_valid, N, None)
    us, vs = us[sel], vs[sel]
    xu = np.clip(np.floor(s * us + bu + 0.5), 0, S - 1).astype(np.int64)
    xv = np.clip(np.floor(s * vs + bv + 0.5), 0, S - 1).astype(np.int64)
    return Crop(img=normalise_image(warp(rgb, box, S)), points=np.zeros((N, 3), np.float32), centroid=np.zeros(3),
                choose=xv * S + xu, n_valid=n_valid, K_crop=np.array([fx * s, fy * s, s * cx + bu, s * cy + bv]))


class GFANetEstimator(CropPoseEstimator):
    """Registry ``gfanet-rgbd``: GFA-Net in the generic crop estimator, RGB only.

    Inference reads the frame's RGB image and the instance mask only (:func:`rgb_crop`):
    a frame without depth works, and a frame with depth gives the same poses (its depth is
    never read). The pose is weighted PnP (:meth:`GFANet.select_poses`); a crop whose PnP
    fails gets a score-0 hypothesis with the reason in its notes. The modality name "rgbd"
    is the crop framework's: in training, rendered depth gives the GT object coordinates of
    the sampled pixels (it is no network input). There is no depth-only variant.
    """

    network_cls = GFANet
    arch_name = "gfanet"

    def __init__(self, *args, **kw) -> None:
        modality = kw.get("modality", args[1] if len(args) > 1 else "rgbd")
        if modality != "rgbd":
            raise ConfigError(f"gfanet is RGB-only: modality must be 'rgbd' (RGB crop), got {modality!r}")
        super().__init__(*args, **kw)
        self.needs_depth = False
        self.needs_rgb = True

    def crop_instance(self, frame: Frame, inst: Instance) -> Crop | str:
        """The deterministic RGB-only crop of an instance (or a reason string)."""
        if frame.rgb is None:
            raise StageError(f"{self.name} needs RGB but the frame has none (GFA-Net reads an RGB crop)")
        u0, v0, u1, v1 = pixel_box(inst.mask)
        box = mask_box(inst.mask[v0:v1, u0:u1], self.crop_cfg.margin)
        if box is None:
            return "empty mask"
        box = box + np.array([u0, v0, 0.0])
        K = frame.intrinsics
        return rgb_crop(frame.rgb, K.fx, K.fy, K.cx, K.cy, inst.mask, box, self.crop_cfg)
