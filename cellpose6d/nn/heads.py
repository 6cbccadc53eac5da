"""Pose output heads with per-object outputs, shared by the learned crop networks.

- :class:`PerObjectLinear`: a last layer with one weight set per object.
- :class:`PoseHead` / :class:`PoseHeads`: per-point MLPs on (B, N, D) features ending in a
  :class:`PerObjectLinear` (C/G-AF, GFA-Net, DMG6D).
- :class:`GroupedPoseHeads`: 1x1 convolutions on (B, D, N) features whose last layer has one
  output group per object (the pixel-wise fusion network).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError
from .pointnet import shared_mlp1d


class PerObjectLinear(nn.Module):
    """Last layer of a head with one weight set per object (DenseFusion-style per-object
    outputs); only the selected object's weights are applied. (B, N, C), (B,) -> (B, N, out)."""

    def __init__(self, num_objects: int, in_channels: int, out_channels: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_objects, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(num_objects, out_channels))
        bound = in_channels ** -0.5
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: torch.Tensor, obj_idx: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias[obj_idx].unsqueeze(1), x, self.weight[obj_idx])


class PoseHead(nn.Module):
    """Shared per-point MLP followed by a per-object output layer."""

    def __init__(self, num_objects: int, in_channels: int, hidden: Sequence[int], out_channels: int):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for h in hidden:
            layers += [nn.Linear(c, h), nn.ReLU(inplace=True)]
            c = h
        self.mlp = nn.Sequential(*layers)
        self.out = PerObjectLinear(num_objects, c, out_channels)

    def forward(self, x: torch.Tensor, obj_idx: torch.Tensor) -> torch.Tensor:
        return self.out(self.mlp(x), obj_idx)


class PoseHeads(nn.Module):
    """Per-pixel pose and confidence (III-D): an MLP on each fused point feature predicts the
    rotation (unit quaternion w,x,y,z), the translation offset and the confidence, with
    per-object output layers. The first layer is shared by the three outputs (a third of
    the cost of three separate first layers); each output then has its own layers.
    (B, N, D), (B,) -> q (B, N, 4), offset (B, N, 3), conf (B, N)."""

    def __init__(self, num_objects: int, in_channels: int, hidden: Sequence[int] = (128, 64),
                 with_coords: bool = False):
        super().__init__()
        if len(hidden) < 1:
            raise InputError("PoseHeads: hidden needs at least one width (the shared layer)")
        self.shared = nn.Sequential(nn.Linear(in_channels, int(hidden[0])), nn.ReLU(inplace=True))
        rest = [int(h) for h in hidden[1:]]
        self.rot = PoseHead(num_objects, int(hidden[0]), rest, 4)
        self.trans = PoseHead(num_objects, int(hidden[0]), rest, 3)
        self.conf = PoseHead(num_objects, int(hidden[0]), rest, 1)
        # object-frame coordinates of each point (correspondence-posed objects; see crops.correspondence_poses)
        self.coords = PoseHead(num_objects, int(hidden[0]), rest, 3) if with_coords else None
        with torch.no_grad():  # start near the identity rotation so normalisation is well conditioned
            self.rot.out.bias[:, 0] = 1.0

    def forward(self, x: torch.Tensor, obj_idx: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        h = self.shared(x)
        q = F.normalize(self.rot(h, obj_idx), dim=-1, eps=1e-8)
        offset = self.trans(h, obj_idx)
        conf = torch.sigmoid(self.conf(h, obj_idx).squeeze(-1))
        return q, offset, conf, None if self.coords is None else self.coords(h, obj_idx)


class GroupedPoseHeads(nn.Module):
    """Per-point rotation / translation / confidence heads (the pixel-wise fusion network's):
    shared 1x1 convolutions whose last layer has one output group per object; the crop's
    object picks its group. (B, D, N), (B,) -> rot (B, N, 4) unit quaternions, offset (B, N, 3),
    conf (B, N)."""

    def __init__(self, c_in: int, num_objects: int, widths: Sequence[int] = (64, 32), with_conf: bool = True) -> None:
        super().__init__()
        self.num_objects = int(num_objects)
        self.rot = nn.Sequential(shared_mlp1d((c_in, *widths)), nn.Conv1d(int(widths[-1]), 4 * num_objects, 1))
        self.trans = nn.Sequential(shared_mlp1d((c_in, *widths)), nn.Conv1d(int(widths[-1]), 3 * num_objects, 1))
        self.conf = (nn.Sequential(shared_mlp1d((c_in, *widths)), nn.Conv1d(int(widths[-1]), num_objects, 1))
                     if with_conf else None)

    @staticmethod
    def select(x: torch.Tensor, obj_idx: torch.Tensor, k: int) -> torch.Tensor:
        B, _, N = x.shape
        x = x.reshape(B, -1, k, N)
        return x[torch.arange(B, device=x.device), obj_idx].transpose(1, 2)   # (B, N, k)

    def forward(self, f: torch.Tensor, obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        q = self.select(self.rot(f), obj_idx, 4)
        out = {"rot": q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8),
               "offset": self.select(self.trans(f), obj_idx, 3)}
        if self.conf is not None:
            out["conf"] = torch.sigmoid(self.select(self.conf(f), obj_idx, 1)[..., 0])
        return out
