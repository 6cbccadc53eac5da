"""C/G-AF: colour/geometry features fused by graph attention (paper III-B to III-D).

Network (one object crop per batch element, the crop-network contract of estimate/crops.py)::

    img (B,C,S,S) --ColorEncoder (ResNet-18 encoder + 4 upsampling layers)--> (B,d_rgb,S,S)
                                              gather at `choose` --> colour (B,N,d_rgb)
    points (B,N,3) --EdgeConvGeometry (k=10 graph, MLP 3-64-64-64)--> geometry (B,N,64)
    pixel-wise = [colour || geometry]                      (Fig. 4b, the GAT's node features)
    attentional = GraphAttentionFusion(pixel-wise, same k-NN graph, 2 heads)     (Fig. 4c)
    global = GlobalFeature(attentional): per-point MLP + max-pool, repeated to N (Fig. 4d)
    fused = [pixel-wise || attentional || global]                                (Fig. 4e)
    PoseHeads(fused, obj_idx) -> per point rotation (unit quaternion), translation, confidence

The depth-only variant feeds the normal-angle image (DMG6D eq. 1) instead of colour into the
same ColorEncoder. ``CGAFEstimator`` wraps the network with the generic crop estimator.
"""
from __future__ import annotations

import copy
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError
from ..geometry.rotations import quat_to_matrix_torch
from ..nn.crop_net import PerPointPoseNet, check_crop_inputs
from ..nn.edgeconv import EdgeConvGeometry, knn_graph
from ..nn.gat import GraphAttentionLayer
from ..nn.heads import PoseHeads
from ..nn.resnet import ResNet18Trunk, fuse_trunk_
from .crops import FusedCropEstimator, coord_object_mask, correspondence_poses


class UpsampleBlock(nn.Module):
    """One decoder upsampling layer: 3x3 conv + ReLU at the current resolution, bilinear resize
    to the next (x2) resolution, plus a 1x1 projection of the encoder feature there (if any).
    (B, C_in, h, w) -> (B, C_out, H, W). Convolving before resizing keeps the convs at the
    lower resolution."""

    def __init__(self, in_channels: int, out_channels: int, skip_channels: int = 0):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        self.act = nn.ReLU(inplace=True)
        self.skip = nn.Conv2d(skip_channels, out_channels, 1, bias=False) if skip_channels else None

    def forward(self, x: torch.Tensor, size: tuple[int, int], skip: torch.Tensor | None = None) -> torch.Tensor:
        x = F.interpolate(self.act(self.conv(x)), size=size, mode="bilinear", align_corners=False)
        if self.skip is not None and skip is not None:
            x = x + self.skip(skip)
        return x


class ColorEncoder(nn.Module):
    """ResNet-18 encoder followed by 4 upsampling layers (paper IV-A): per-pixel features.

    Encoder: the ResNet-18-structured trunk of ``cellpose6d.nn.resnet`` with ResNet-18's
    strides (stem /2, max-pool /2, stages /1 /2 /2 /2: output stride 32). Decoder: four x2
    upsampling layers back to stride 2, each adding the encoder feature of its output
    resolution (stages 3, 2, 1 and the stem), so per-pixel features keep local detail; a final
    bilinear resize to the crop size and a 1x1 layer give ``out_channels`` per pixel.

    Args:
        in_channels: 3 (RGB or normal-angle image).
        trunk_widths: channels of the trunk's 4 stages (ResNet-18: 64-128-256-512; narrower is faster).
        out_channels: d_rgb, the per-pixel feature width.
        decoder_widths: output channels of the 4 upsampling layers.
        skips: add encoder features in the decoder.
    Forward: (B, in_channels, S, S) -> (B, out_channels, S, S).
    """

    def __init__(self, in_channels: int = 3, trunk_widths: Sequence[int] = (16, 32, 64, 128),
                 out_channels: int = 32, decoder_widths: Sequence[int] = (64, 48, 32, 32), skips: bool = True):
        super().__init__()
        if len(decoder_widths) != 4:
            raise InputError(f"ColorEncoder: the paper's decoder has 4 upsampling layers, "
                             f"got {len(decoder_widths)} widths")
        self.trunk = ResNet18Trunk(in_channels=in_channels, widths=trunk_widths, dilate_last=False)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)  # ResNet-18's stem pooling (the trunk omits it)
        tw = [int(w) for w in trunk_widths]
        # Skip for each upsampling layer's output: s16 <- stage 3, s8 <- stage 2, s4 <- stage 1,
        # s2 <- stem (which has stage 1's width).
        skip_ch = [tw[2], tw[1], tw[0], tw[0]] if skips else [0, 0, 0, 0]
        chans = [tw[3], *[int(w) for w in decoder_widths]]
        self.up = nn.ModuleList(UpsampleBlock(chans[i], chans[i + 1], skip_ch[i]) for i in range(4))
        self.head = nn.Conv2d(chans[-1], out_channels, 1)
        self.out_channels = int(out_channels)
        self.channels_last = False  # set by fuse_for_inference_(): oneDNN convs are ~2x faster on the CPU

    @torch.no_grad()
    def fuse_for_inference_(self) -> "ColorEncoder":
        """In place, for inference only: fold the trunk's BatchNorms into its convs and switch
        to channels-last memory. Outputs are unchanged (to float rounding); the state dict
        no longer matches the training layout, so call this on a copy after loading weights."""
        self.eval()
        fuse_trunk_(self.trunk)
        self.to(memory_format=torch.channels_last)
        self.channels_last = True
        return self

    def _decode(self, img: torch.Tensor) -> torch.Tensor:
        """Output of the 4th upsampling layer: (B, decoder_widths[-1], ~S/2, ~S/2)."""
        t = self.trunk
        if self.channels_last:
            img = img.contiguous(memory_format=torch.channels_last)
        s1 = t.stem(img)  # stride 2
        s2 = t.layer1(self.pool(s1))  # stride 4
        s3 = t.layer2(s2)  # stride 8
        s4 = t.layer3(s3)  # stride 16
        x = t.layer4(s4)  # stride 32
        for blk, skip in zip(self.up, (s4, s3, s2, s1)):
            x = blk(x, skip.shape[-2:], skip)
        return x

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """Dense per-pixel features (B, out_channels, S, S)."""
        x = F.interpolate(self._decode(img), size=img.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(x)

    def sample(self, img: torch.Tensor, choose: torch.Tensor) -> torch.Tensor:
        """Per-point features at flat pixel indices ``choose`` (B, N) -> (B, N, out_channels).

        Equal to ``nn.crop_net.gather_pixels(self(img), choose).transpose(1, 2)``, but the final bilinear resize (and the
        1x1 head, which commutes with it) is evaluated only at the chosen pixels instead of on
        all S*S pixels.
        """
        x = self._decode(img)
        S_h, S_w = img.shape[-2:]
        u = (choose % S_w).to(x.dtype)
        v = torch.div(choose, S_w, rounding_mode="floor").to(x.dtype)
        # Pixel centres in normalised [-1, 1] crop coordinates; with align_corners=False and
        # border padding grid_sample reproduces F.interpolate's sampling exactly.
        grid = torch.stack([(u + 0.5) / S_w * 2 - 1, (v + 0.5) / S_h * 2 - 1], dim=-1).unsqueeze(1)
        f = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)  # (B, C, 1, N)
        return F.linear(f.squeeze(2).transpose(1, 2), self.head.weight.flatten(1), self.head.bias)


class GraphAttentionFusion(nn.Module):
    """Multi-feature fusion (III-C): GAT over the concatenated colour+geometry node features.
    (B, N, F), (B, N, k) -> (B, N, heads * out_channels)."""

    def __init__(self, in_channels: int, out_channels: int = 32, heads: int = 2):
        super().__init__()
        self.gat = GraphAttentionLayer(in_channels, out_channels, heads=heads)
        self.out_channels = self.gat.out_width

    def forward(self, nodes: torch.Tensor, idx: torch.Tensor, return_attention: bool = False):
        return self.gat(nodes, idx, return_attention=return_attention)


class GlobalFeature(nn.Module):
    """Global feature (Fig. 4d): shared per-point layers on the attentional features, then a
    max-pool over points. (B, N, F) -> (B, out_channels)."""

    def __init__(self, in_channels: int, out_channels: int = 128):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(in_channels, out_channels), nn.ReLU(inplace=True),
                                 nn.Linear(out_channels, out_channels), nn.ReLU(inplace=True))
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x).amax(dim=1)


class CGAFNet(PerPointPoseNet, nn.Module):
    """C/G-AF pose network for object crops (C/G-AF), crop-network contract I/O.

    Args:
        num_objects: objects with their own output heads.
        num_points: N points per crop the network is trained with (inputs may use any N >= k).
        crop_size: S, the square crop side in pixels.
        in_channels: image channels (3: RGB or normal-angle image).
        trunk_widths: ResNet-18 stage widths (paper: 64-128-256-512); color_dim: d_rgb;
            decoder_widths: the 4 upsampling layers' widths.
        geo_widths: EdgeConv widths (paper: 64, 64, 64); k: graph neighbours (paper: 10).
        gat_dim: per-head GAT width; gat_heads: K (paper: 2). global_dim: global feature width.
        head_hidden: hidden widths of the pose heads.
        point_scale: points are multiplied by this inside the network (m -> dm by default) so the
            geometry branch sees O(1) coordinates; predicted offsets are divided by it.
        coord_objects: indices of the objects posed by dense correspondences + weighted
            least squares instead of the regressed rotation (parts without symmetry; see
            :func:`cellpose6d.estimate.crops.correspondence_poses`).
        graph_attention: the GAT fusion (False = the paper's ablation without graph
            attention: the global feature is pooled from the pixel-wise features and the
            embedding is [pixel-wise || global]).
    forward(img (B,C,S,S), points (B,N,3) m centred, choose (B,N) int64, obj_idx (B,) int64) ->
        {"rot": (B,N,4) unit quaternions (w,x,y,z) R_cam_obj, "R": (B,N,3,3) per-point rotations,
         "trans": (B,N,3) m (point + offset), "conf": (B,N) in (0,1), "emb": (B,N,D) fused
         feature} (+ "coords", "coord_rows" with ``coord_objects``).
    """

    settings = {"graph_attention": "the graph-attention fusion of colour and geometry features (III-C)"}

    def __init__(self, num_objects: int, num_points: int, crop_size: int, in_channels: int = 3, *,
                 trunk_widths: Sequence[int] = (16, 32, 64, 128), color_dim: int = 32,
                 decoder_widths: Sequence[int] = (64, 48, 32, 32),
                 geo_widths: Sequence[int] = (64, 64, 64), k: int = 10, gat_dim: int = 32, gat_heads: int = 2,
                 global_dim: int = 128, head_hidden: Sequence[int] = (128, 64), point_scale: float = 10.0,
                 coord_objects: Sequence[int] = (), graph_attention: bool = True):
        super().__init__()
        if num_objects < 1:
            raise InputError(f"CGAFNet: num_objects must be >= 1, got {num_objects}")
        if num_points < k:
            raise InputError(f"CGAFNet: num_points ({num_points}) must be >= k ({k}) neighbours")
        self.num_objects = int(num_objects)
        self.num_points = int(num_points)
        self.crop_size = int(crop_size)
        self.in_channels = int(in_channels)
        self.k = int(k)
        self.point_scale = float(point_scale)
        self.color = ColorEncoder(in_channels, trunk_widths, color_dim, decoder_widths)
        self.geometry = EdgeConvGeometry(3, geo_widths, k)
        node_dim = color_dim + self.geometry.out_channels
        self.fusion = GraphAttentionFusion(node_dim, gat_dim, gat_heads) if graph_attention else None
        att_dim = self.fusion.out_channels if graph_attention else 0
        self.global_feat = GlobalFeature(att_dim or node_dim, global_dim)
        self.emb_dim = node_dim + att_dim + global_dim
        self.heads = PoseHeads(num_objects, self.emb_dim, head_hidden, with_coords=len(coord_objects) > 0)
        self.register_buffer("coord_mask", coord_object_mask(num_objects, coord_objects), persistent=False)

    @staticmethod
    def tiny_kwargs() -> dict:
        """Very narrow sizes for tests and smoke runs (``cellpose6d train --tiny``)."""
        return dict(trunk_widths=(8, 16, 16, 32), color_dim=16, decoder_widths=(32, 16, 16, 16),
                    geo_widths=(32, 32, 32), gat_dim=16, global_dim=32, head_hidden=(64, 32))

    def fused_for_inference(self) -> "CGAFNet":
        """A copy for CPU inference (eval mode, BatchNorm folded, channels-last image branch):
        same outputs to float rounding, ~1.5x faster image branch. Keep the original for
        training and checkpoints."""
        net = copy.deepcopy(self).eval()
        net.color.fuse_for_inference_()
        return net

    # The forward pass in three parts (the split contract of nn.crop_net): the k-NN graph
    # search before the layers, the layers (what an ONNX graph holds), the
    # quaternion-to-matrix and least-squares pose fits after them.
    graph_inputs = ("img", "points", "choose", "obj_idx", "knn")

    @property
    def graph_outputs(self) -> tuple[str, ...]:
        return ("rot", "offset", "conf", "emb") + (("coords",) if self.heads.coords is not None else ())

    def prepare(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """The graph's inputs: the contract's four and the k-NN graph (B, N, k) of the points."""
        knn = knn_graph(points * self.point_scale, min(self.k, points.shape[1]))
        return dict(zip(self.graph_inputs, (img, points, choose, obj_idx, knn)))

    def graph(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor,
              knn: torch.Tensor, return_attention: bool = False) -> tuple[torch.Tensor, ...]:
        """The layers: tensors named by ``graph_outputs`` (+ the attention weights last)."""
        N = points.shape[1]
        colour = self.color.sample(img, choose)  # (B, N, d_rgb)
        p = points * self.point_scale
        geo, idx = self.geometry(p, knn)  # (B, N, 64), graph (B, N, k)
        pixelwise = torch.cat([colour, geo], dim=-1)
        if self.fusion is not None:
            attn_out = self.fusion(pixelwise, idx, return_attention=return_attention)
            attentional, att = attn_out if return_attention else (attn_out, None)
            glob = self.global_feat(attentional).unsqueeze(1).expand(-1, N, -1)
            emb = torch.cat([pixelwise, attentional, glob], dim=-1)
        else:  # the ablation without graph attention
            att = None
            emb = torch.cat([pixelwise, self.global_feat(pixelwise).unsqueeze(1).expand(-1, N, -1)], dim=-1)
        q, offset, conf, coords = self.heads(emb, obj_idx)
        raw = (q, offset, conf, emb) + (() if coords is None else (coords,))
        return raw + (() if att is None else (att,))

    def finish(self, raw: dict[str, torch.Tensor], points: torch.Tensor, obj_idx: torch.Tensor
               ) -> dict[str, torch.Tensor]:
        """The contract's outputs from the graph's."""
        q = raw["rot"]
        out = {"rot": q, "R": quat_to_matrix_torch(q), "trans": points + raw["offset"] / self.point_scale,
               "conf": raw["conf"], "emb": raw["emb"]}
        if "coords" in raw:
            correspondence_poses(out, raw["coords"] / self.point_scale, points, self.coord_mask[obj_idx])
        if "attention" in raw:
            out["attention"] = raw["attention"]
        return out

    def forward(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor,
                return_attention: bool = False) -> dict[str, torch.Tensor]:
        check_crop_inputs(img, points, choose, obj_idx, self.num_objects, self.crop_size, self.in_channels,
                          "CGAFNet", self.k, f" (k={self.k} neighbours)")
        raw = self.graph(*self.prepare(img, points, choose, obj_idx).values(), return_attention=return_attention)
        names = self.graph_outputs + (("attention",) if return_attention else ())
        return self.finish(dict(zip(names, raw)), points, obj_idx)


class CGAFEstimator(FusedCropEstimator):
    """Registry ``cgaf-rgbd`` / ``cgaf-depth``: the generic crop estimator with :class:`CGAFNet`
    (``fuse``: :meth:`CGAFNet.fused_for_inference`, BatchNorm folded and a channels-last image
    branch)."""

    network_cls = CGAFNet
    arch_name = "cgaf"

