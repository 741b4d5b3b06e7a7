"""Occupancy decoder: a 3D encoder-decoder (residual blocks, two scales, FPN-style merge)
on the fused grid and an occupancy head with cascade refinement to the GT grid."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ResBlock3d(nn.Module):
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


class OccupancyDecoder(nn.Module):
    def __init__(self, channels: int, num_classes: int, cascade_ratio: int) -> None:
        super().__init__()
        self.cascade_ratio = cascade_ratio
        self.stage1 = ResBlock3d(channels, channels)
        self.stage2 = ResBlock3d(channels, 2 * channels, stride=2)
        self.lateral = nn.Conv3d(2 * channels, channels, 1)
        self.merge = ResBlock3d(channels, channels)
        self.coarse_head = nn.Conv3d(channels, num_classes, 1)
        self.refine = nn.Sequential(
            nn.Conv3d(channels + num_classes, channels, 3, padding=1, bias=False),
            nn.BatchNorm3d(channels),
            nn.ReLU(inplace=True),
            nn.Conv3d(channels, num_classes, 1),
        )

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, C, X', Y', Z') fused volume → logits at the fused grid ("coarse") and at the
        GT grid (X'·r, Y'·r, Z'·r) ("logits")."""
        s1 = self.stage1(x)
        s2 = self.stage2(s1)
        up = F.interpolate(
            self.lateral(s2), size=s1.shape[-3:], mode="trilinear", align_corners=False
        )
        feat = self.merge(s1 + up)
        coarse = self.coarse_head(feat)
        size = tuple(d * self.cascade_ratio for d in feat.shape[-3:])
        fine_in = torch.cat(
            [
                F.interpolate(feat, size=size, mode="trilinear", align_corners=False),
                F.interpolate(coarse, size=size, mode="trilinear", align_corners=False),
            ],
            dim=1,
        )
        return {"coarse": coarse, "logits": self.refine(fine_in), "features": feat}
