"""The pixel-wise fusion network: pose estimation by pixel-level fusion of image and point-cloud features.

Structure (the pixel-wise fusion network's paper, section 3, Figs. 2-4):

- image branch ``PSPNet`` (ResNet-18 trunk + pyramid pooling + upsampling to the crop size):
  one feature vector per crop pixel; the features at the pixels of the sampled points are
  taken (``choose``).
- geometry branch ``PointNetGeometry``: per-point MLP levels + hierarchical FPS grouping.
- pixel-level fusion: image features are brought to the point-feature widths by 1x1 convs;
  *fusion feature 1* = [geometry level 1 | image level 1], *fusion feature 2* =
  [geometry level 2 (+ grouped local-shape features) | image level 2]; *fusion feature 3* =
  an MLP on fusion feature 2, average-pooled over the points (a global feature) and repeated
  per point. Their concatenation is the per-point fused feature ``emb``.
- heads: per-point rotation (quaternion), translation (offset from the point to the object
  origin) and confidence, one output group per object (DenseFusion style); the group of
  ``obj_idx`` is selected.

At inference the pose of the most confident point is the estimate (the pixel-wise fusion network's paper, after eq. 6).

Asymmetric parts (``coord_objects``): a per-point pose regressed from the crop converges very
slowly for them on full-SO(3) bin data (measured: the L bracket stayed at 0 % ADD@0.1d with
median rotation error 140 deg after 7 epochs, while the symmetric parts, scored by ADD-S,
reached 85-100 %). For those objects the network also predicts, per point, the point's
coordinates in the object frame (dense 3D-3D correspondences, as in seeds 000/003), and the
pose of every point is the confidence-weighted least-squares (Kabsch) fit of those
correspondences: still per-point pose + confidence at the output, so loss, inference and
the refiner are unchanged.
The I/O follows the crop-network contract (estimate/crops.py), shared with the other seeds.
"""
from __future__ import annotations

import copy
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError
from ..geometry.rotations import quat_to_matrix_torch
from ..nn.crop_net import PerPointPoseNet, check_crop_inputs, gather_pixels
from ..nn.heads import GroupedPoseHeads
from ..nn.pointnet import PointNetGeometry, shared_mlp1d
from ..nn.psp import PSPNet
from .crops import CropPoseEstimator, coord_object_mask, correspondence_poses


class PixelFusionNet(PerPointPoseNet, nn.Module):
    """The pixel-wise fusion crop network (see module doc); contract I/O.

    Args:
        num_objects: output groups (objects the network knows).
        num_points: N points per crop (used for checks only; the layers accept any N).
        crop_size: S.
        in_channels: 3 (RGB or the normal-angle image).
        trunk_widths, psp_bottleneck, up_widths, img_dim: image branch sizes.
        point_widths, sa_centres, sa_k, sa_widths: geometry branch sizes.
        global_widths: MLP producing fusion feature 3 (its last width is the global size).
        head_widths: hidden widths of each pose head.
        point_scale: points are multiplied by this before the geometry branch (m -> units of
            ~5 cm) and predicted offsets divided by it: the layers see O(1) coordinates, so
            the shape of a few-cm part is not drowned by the biases at initialisation.
    forward(img (B,C,S,S), points (B,N,3), choose (B,N), obj_idx (B,)) ->
        {"rot" (B,N,4) head quaternions, "R" (B,N,3,3) per-point rotations, "trans" (B,N,3),
         "conf" (B,N), "emb" (B,N,D), "img_emb" (B,N,img_dim)} + for networks with
        ``coord_objects``: "coords" (B,N,3) m, object-frame coordinates of each point, and
        "coord_rows" (B,) bool, the rows whose poses are their Kabsch fits.
        coord_objects: indices of the objects posed by correspondences (see module doc).
    """

    def __init__(self, num_objects: int, num_points: int, crop_size: int, in_channels: int = 3, *,
                 trunk_widths: Sequence[int] = (16, 32, 64, 64), psp_bottleneck: int = 64,
                 up_widths: Sequence[int] = (32, 16, 16), img_dim: int = 32,
                 point_widths: Sequence[int] = (32, 64), sa_centres: Sequence[int] = (64, 16),
                 sa_k: Sequence[int] = (16, 8), sa_widths: Sequence[int] = (64, 64),
                 global_widths: Sequence[int] = (96, 128), head_widths: Sequence[int] = (64, 32),
                 point_scale: float = 20.0, coord_objects: Sequence[int] = ()) -> None:
        super().__init__()
        self.point_scale = float(point_scale)
        if num_objects < 1:
            raise InputError(f"num_objects must be >= 1, got {num_objects}")
        self.num_objects, self.num_points = int(num_objects), int(num_points)
        self.crop_size, self.in_channels = int(crop_size), int(in_channels)
        self.cnn = PSPNet(crop_size, in_channels, trunk_widths, psp_bottleneck, up_widths, img_dim)
        self.geometry = PointNetGeometry(point_widths, sa_centres, sa_k, sa_widths)
        w1, w2 = int(point_widths[0]), int(point_widths[1])
        # Image features brought to the point-feature widths before concatenation.
        self.img_conv1 = shared_mlp1d((img_dim, w1))
        self.img_conv2 = shared_mlp1d((w1, w2))
        c_f1 = self.geometry.out1 + w1
        c_f2 = self.geometry.out2 + w2
        self.global_mlp = shared_mlp1d((c_f2, *global_widths))
        self.emb_dim = c_f1 + c_f2 + int(global_widths[-1])
        self.heads = GroupedPoseHeads(self.emb_dim, num_objects, head_widths)
        self.register_buffer("coord_mask", coord_object_mask(num_objects, coord_objects), persistent=False)
        self.coord_head = (nn.Sequential(shared_mlp1d((self.emb_dim, *head_widths)),
                                         nn.Conv1d(int(head_widths[-1]), 3 * num_objects, 1))
                           if len(coord_objects) else None)

    @staticmethod
    def tiny_kwargs() -> dict:
        """Very narrow sizes (~80 k parameters) for tests and smoke runs (``cellpose6d train --tiny``)."""
        return dict(trunk_widths=(8, 16, 16, 16), psp_bottleneck=16, up_widths=(16, 16), img_dim=16,
                    point_widths=(16, 32), sa_centres=(16, 4), sa_k=(8, 4), sa_widths=(32, 32),
                    global_widths=(64, 64), head_widths=(32, 32))

    def fused_for_inference(self) -> "PixelFusionNet":
        """A copy for CPU inference (eval mode, BatchNorm folded, channels-last image branch):
        same outputs to float rounding. Keep the original for training and checkpoints."""
        net = copy.deepcopy(self).eval()
        net.cnn.fuse_for_inference_()
        return net

    # The forward pass in three parts (the split contract of nn.crop_net): the index searches
    # of the geometry branch before the layers, the layers (what an ONNX graph holds), the
    # quaternion-to-matrix and least-squares pose fits after them.
    @property
    def graph_inputs(self) -> tuple[str, ...]:
        lv = [f"sa{i}_{x}" for i in range(len(self.geometry.sa)) for x in ("centres", "groups", "weights")]
        return ("img", "points", "choose", "obj_idx", *lv)

    @property
    def graph_outputs(self) -> tuple[str, ...]:
        return ("rot", "offset", "conf", "emb", "img_emb") + (("coords",) if self.coord_head is not None else ())

    def prepare(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """The graph's inputs: the contract's four and, per set-abstraction level, its FPS
        centres (B, m), kNN groups (B, m, k) and propagation weights (B, N, m)."""
        plan = self.geometry.plan(points * self.point_scale)
        lv = [t for level in plan for t in level]
        return dict(zip(self.graph_inputs, (img, points, choose, obj_idx, *lv)))

    def graph(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor,
              *plan: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The layers: tensors named by ``graph_outputs`` (emb, img_emb channels-first)."""
        img_emb = gather_pixels(self.cnn(img), choose)                # (B, img_dim, N)
        levels = [tuple(plan[3 * i:3 * i + 3]) for i in range(len(plan) // 3)]
        g1, g2 = self.geometry(points * self.point_scale, levels)
        i1 = self.img_conv1(img_emb)
        i2 = self.img_conv2(i1)
        fuse1 = torch.cat([g1, i1], dim=1)                             # fusion feature 1
        fuse2 = torch.cat([g2, i2], dim=1)                             # fusion feature 2
        glob = F.adaptive_avg_pool1d(self.global_mlp(fuse2), 1)        # fusion feature 3
        emb = torch.cat([fuse1, fuse2, glob.expand(-1, -1, points.shape[1])], dim=1)
        out = self.heads(emb, obj_idx)
        raw = (out["rot"], out["offset"], out["conf"], emb, img_emb)
        if self.coord_head is not None:
            raw += (GroupedPoseHeads.select(self.coord_head(emb), obj_idx, 3),)
        return raw

    def finish(self, raw: dict[str, torch.Tensor], points: torch.Tensor, obj_idx: torch.Tensor
               ) -> dict[str, torch.Tensor]:
        """The contract's outputs from the graph's."""
        res = {"rot": raw["rot"], "R": quat_to_matrix_torch(raw["rot"]),
               "trans": points + raw["offset"] / self.point_scale, "conf": raw["conf"],
               "emb": raw["emb"].transpose(1, 2), "img_emb": raw["img_emb"].transpose(1, 2)}
        if "coords" in raw:
            coords = raw["coords"] / self.point_scale                     # (B, N, 3) m
            correspondence_poses(res, coords, points, self.coord_mask[obj_idx])
        return res

    def forward(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        check_crop_inputs(img, points, choose, obj_idx, self.num_objects, self.crop_size, self.in_channels,
                          "PixelFusionNet")
        raw = self.graph(*self.prepare(img, points, choose, obj_idx).values())
        return self.finish(dict(zip(self.graph_outputs, raw)), points, obj_idx)


class PixelFusionEstimator(CropPoseEstimator):
    """Registry ``pixelfusion-rgbd`` / ``pixelfusion-depth``: :class:`PixelFusionNet` behind the
    generic crop estimator (cropping, batching, checkpoint checks, best-confidence pose)."""

    network_cls = PixelFusionNet
    arch_name = "pixelfusion"

    def __init__(self, *args, fuse: bool | None = None, **kw) -> None:
        """``fuse``: run a :meth:`PixelFusionNet.fused_for_inference` copy; None = fuse when
        the network comes from a weights file (a caller's ``net`` stays as it is, so that
        training updates remain visible)."""
        from_weights = kw.get("net") is None
        super().__init__(*args, **kw)
        if fuse or (fuse is None and from_weights):
            self.net = self.net.fused_for_inference().to(self.device)
        self.backend_net()  # an onnx backend exports (or loads) its graph now, not on the first frame
