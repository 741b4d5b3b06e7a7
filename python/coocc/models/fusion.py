"""Fusion of the camera volume F_I and the LiDAR volume F_L on the fused grid.

- :class:`GSFusion` (the paper's): for every non-empty LiDAR voxel, the k nearest
  non-empty camera voxels within radius r (exact radius KNN on voxel coordinates, never
  across batch elements) → gate ω = act(Linear([neighbour features, neighbour mask]))
  → F_IL = reduce(concat(F_I, F_L, F_L·ω)). A missing neighbour contributes zeros and a 0
  in the mask; a LiDAR voxel with no neighbour at all gets ω = 0 exactly. Optionally
  two-way: the same from camera voxels to LiDAR neighbours, F_I·ω′ joins the concat.
- :class:`ConcatFusion`: reduce(concat(F_I, F_L)).
- :class:`WeightedFusion` (OpenOccupancy M-CONet style): w = σ(conv(concat)),
  F = w·F_I + (1 − w)·F_L.

All take (B, C, X, Y, Z) volumes and return (B, C, X, Y, Z).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from coocc.ops import knn_radius


def occupied(volume: torch.Tensor) -> torch.Tensor:
    """(B, C, X, Y, Z) → (B, X, Y, Z) bool: voxels with any non-zero feature."""
    return volume.detach().abs().sum(dim=1) > 0


class NeighbourGate(nn.Module):
    """ω for every query voxel from its k nearest non-empty source voxels."""

    def __init__(
        self, channels: int, k: int, radius: float, activation: Literal["relu", "sigmoid"]
    ) -> None:
        super().__init__()
        self.k, self.radius = k, radius
        self.linear = nn.Linear(k * channels + k, channels)
        self.act: nn.Module = nn.ReLU() if activation == "relu" else nn.Sigmoid()

    def neighbours(self, query_idx: torch.Tensor, source_idx: torch.Tensor) -> torch.Tensor:
        """(Q, 4) and (S, 4) (b, x, y, z) indices → (Q, k) rows of ``source_idx`` (−1: none)."""
        q = query_idx[:, 1:].to(torch.float32).contiguous()
        s = source_idx[:, 1:].to(torch.float32).contiguous()
        res = knn_radius(
            q,
            s,
            self.k,
            self.radius,
            query_batch=query_idx[:, 0].contiguous(),
            ref_batch=source_idx[:, 0].contiguous(),
        )
        idx: torch.Tensor = res.indices
        return idx

    def forward(
        self, source: torch.Tensor, query_idx: torch.Tensor, source_idx: torch.Tensor
    ) -> torch.Tensor:
        """source (B, C, X, Y, Z) → ω (Q, C) for the query voxels."""
        nb = self.neighbours(query_idx, source_idx)
        feats = source.movedim(1, -1)[tuple(source_idx.T)]  # (S, C)
        have = nb >= 0  # (Q, k)
        gathered = feats[nb.clamp(min=0)] * have[..., None].to(feats.dtype)  # (Q, k, C)
        gate_in = torch.cat([gathered.flatten(1), have.to(feats.dtype)], dim=1)
        omega: torch.Tensor = self.act(self.linear(gate_in))
        return omega * have.any(dim=1, keepdim=True).to(omega.dtype)


def _scatter(values: torch.Tensor, idx: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(Q, C) values at (Q, 4) voxel indices → a (B, C, X, Y, Z) volume, zeros elsewhere."""
    vol = torch.zeros_like(like.movedim(1, -1))
    vol = vol.index_put(tuple(idx.T), values)
    return vol.movedim(-1, 1)


class GSFusion(nn.Module):
    def __init__(
        self,
        channels: int,
        k: int = 2,
        radius: float = 2.0,
        activation: Literal["relu", "sigmoid"] = "relu",
        two_way: bool = False,
    ) -> None:
        super().__init__()
        self.two_way = two_way
        self.lidar_gate = NeighbourGate(channels, k, radius, activation)
        if two_way:
            self.camera_gate = NeighbourGate(channels, k, radius, activation)
            self.reduce = nn.Sequential(
                nn.Conv3d(4 * channels, 2 * channels, 1),
                nn.ReLU(inplace=True),
                nn.Conv3d(2 * channels, channels, 1),
            )
        else:
            self.reduce = nn.Sequential(nn.Conv3d(3 * channels, channels, 1))

    def forward(
        self,
        camera: torch.Tensor,
        lidar: torch.Tensor,
        camera_mask: torch.Tensor | None = None,
        lidar_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        cam_idx = torch.nonzero(occupied(camera) if camera_mask is None else camera_mask)
        lid_idx = torch.nonzero(occupied(lidar) if lidar_mask is None else lidar_mask)
        omega = _scatter(self.lidar_gate(camera, lid_idx, cam_idx), lid_idx, lidar)
        parts = [camera, lidar, lidar * omega]
        if self.two_way:
            omega_c = _scatter(self.camera_gate(lidar, cam_idx, lid_idx), cam_idx, camera)
            parts.append(camera * omega_c)
        out: torch.Tensor = self.reduce(torch.cat(parts, dim=1))
        return out


class ConcatFusion(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.reduce = nn.Conv3d(2 * channels, channels, 1)

    def forward(self, camera: torch.Tensor, lidar: torch.Tensor, *_: object) -> torch.Tensor:
        out: torch.Tensor = self.reduce(torch.cat([camera, lidar], dim=1))
        return out


class WeightedFusion(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.weight = nn.Conv3d(2 * channels, 1, 3, padding=1)
        self.out = nn.Conv3d(channels, channels, 1)

    def forward(self, camera: torch.Tensor, lidar: torch.Tensor, *_: object) -> torch.Tensor:
        w = torch.sigmoid(self.weight(torch.cat([camera, lidar], dim=1)))
        out: torch.Tensor = self.out(w * camera + (1 - w) * lidar)
        return out


def make_fusion(
    kind: str,
    channels: int,
    *,
    k: int = 2,
    radius: float = 2.0,
    activation: Literal["relu", "sigmoid"] = "relu",
    two_way: bool = False,
) -> nn.Module:
    if kind == "gsfusion":
        return GSFusion(channels, k, radius, activation, two_way)
    if kind == "concat":
        return ConcatFusion(channels)
    if kind == "weighted":
        return WeightedFusion(channels)
    raise ValueError(f"argument 'kind': unknown fusion {kind!r}; choose gsfusion, concat, weighted")
