"""3D building blocks shared by the branches, the fusers and the decoders."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_norm_act(
    cin: int,
    cout: int,
    kernel: int = 3,
    *,
    dims: int = 3,
    stride: int = 1,
    dilation: int = 1,
    eps: float = 1e-5,
    momentum: float = 0.1,
) -> nn.Sequential:
    """Conv (no bias: BatchNorm follows) + BatchNorm + ReLU in 2D or 3D (``dims``), with
    the padding that keeps the size at stride 1. Its three layers are the Sequential's
    0, 1, 2 (unpack it, ``*conv_norm_act(...)``, to lay them into a larger one)."""
    conv, norm = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (nn.Conv3d, nn.BatchNorm3d)
    return nn.Sequential(
        conv(cin, cout, kernel, stride=stride, padding=dilation * (kernel // 2),
             dilation=dilation, bias=False),
        norm(cout, eps=eps, momentum=momentum),
        nn.ReLU(inplace=True),
    )  # fmt: skip


class ResBlock3d(nn.Module):
    """A 3D ResNet basic block: two 3³ conv-BN (stride on the first), a 1×1 conv-BN
    shortcut when the stride or width changes, ReLU after the sum."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm3d(cout)
        self.conv2 = nn.Conv3d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm3d(cout)
        self.skip = (
            nn.Sequential(nn.Conv3d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm3d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        out: torch.Tensor = F.relu(self.bn2(self.conv2(y)) + self.skip(x))
        return out
