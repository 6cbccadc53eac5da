"""A ResNet-18-structured trunk with configurable width, for small object crops.

The pixel-wise fusion network (3.1) runs PSPNet on a ResNet-18 base. The structure here is ResNet-18's: a stem,
then four stages of two BasicBlocks each (``blocks=(2, 2, 2, 2)``), channel widths doubling
per stage. Two changes for 64-80 px crops on a CPU: the widths are narrow (default
16-32-64-64 instead of 64-128-256-512) and, as in PSPNet/DenseFusion, the last two stages
are dilated instead of strided, so the output stride is 8 (a 64 px crop gives an 8 x 8 map).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from ..errors import InputError


class BasicBlock(nn.Module):
    """ResNet BasicBlock: two 3x3 conv-BN layers plus an identity (or 1x1 projection) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + self.shortcut(x))


class ResNet18Trunk(nn.Module):
    """ResNet-18 trunk: stem + 4 stages of ``blocks`` BasicBlocks.

    Args:
        in_channels: image channels (3 for RGB and for the normal-angle image).
        widths: channels of the four stages.
        blocks: BasicBlocks per stage (ResNet-18: 2, 2, 2, 2).
        dilate_last: PSPNet variant: stem conv (stride 2) + max-pool (stride 2), stage 2
            strided, stages 3 and 4 dilated (rates 2, 4): output stride 8. Without it: stem
            conv (stride 2), stages 2-4 strided: output stride 16 (stage outputs at strides
            2, 4, 8, 16, for decoders with skip connections).
        stem_pool: override whether the stem has the max-pool (default: = dilate_last).
    Input (B, C, S, S) float32; output (B, widths[-1], S/stride, S/stride).
    """

    def __init__(self, in_channels: int = 3, widths: Sequence[int] = (16, 32, 64, 64),
                 blocks: Sequence[int] = (2, 2, 2, 2), dilate_last: bool = True,
                 stem_pool: bool | None = None) -> None:
        super().__init__()
        if len(widths) != 4 or len(blocks) != 4:
            raise InputError(f"ResNet18Trunk: widths and blocks need 4 entries each, got {widths}, {blocks}")
        w0 = int(widths[0])
        pool = dilate_last if stem_pool is None else bool(stem_pool)
        # Stem: strided conv (+ max-pool) as in ResNet; a 3x3 conv instead of 7x7: crops are small.
        stem: list[nn.Module] = [nn.Conv2d(in_channels, w0, 3, stride=2, padding=1, bias=False),
                                 nn.BatchNorm2d(w0), nn.ReLU(inplace=True)]
        if pool:
            stem.append(nn.MaxPool2d(3, stride=2, padding=1))
        self.stem = nn.Sequential(*stem)
        strides = (1, 2, 1, 1) if dilate_last else (1, 2, 2, 2)
        dilations = (1, 1, 2, 4) if dilate_last else (1, 1, 1, 1)
        stages = []
        c = w0
        for w, n, s, d in zip(widths, blocks, strides, dilations):
            layers = [BasicBlock(c, int(w), stride=s, dilation=d)]
            layers += [BasicBlock(int(w), int(w), dilation=d) for _ in range(int(n) - 1)]
            stages.append(nn.Sequential(*layers))
            c = int(w)
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.out_channels = c
        self.output_stride = (2 * (2 if pool else 1) * int(np.prod(strides)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)
        x = self.layer1(x)
        x = self.layer2(x)
        x = self.layer3(x)
        return self.layer4(x)


def bn_fuser():
    """torch.fx's Conv+BatchNorm folding function (its import trips deprecation warnings)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from torch.fx.experimental.optimization import fuse
    return fuse


def fuse_trunk_(trunk: "ResNet18Trunk") -> None:
    """In place, inference only: fold the trunk's BatchNorms into its convs."""
    fuse = bn_fuser()
    trunk.eval()
    for name in ("stem", "layer1", "layer2", "layer3", "layer4"):
        setattr(trunk, name, fuse(getattr(trunk, name)))
