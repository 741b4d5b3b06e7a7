"""Lift-splat view transform (LSS): camera features and depth distributions → a
(B, C, X, Y, Z) volume in the LiDAR frame.

For every feature-map pixel (stride s) and depth bin d, the frustum point is the pixel
centre lifted to camera depth d through ``(post · K)⁻¹`` and moved to the LiDAR frame by
``cam_to_lidar``; its feature is depth_prob(d) × context. Points are pooled (summed) into
the voxels they fall in with one ``index_add`` — no Python loop over points.
"""

from __future__ import annotations

import torch
from torch import nn

from coocc.config import depth_bin_count
from coocc.ops.voxelize import grid_shape


def depth_values(depth_bins: tuple[float, float, float], device: torch.device) -> torch.Tensor:
    """(D,) bin centres of [min, max) in steps: min + (i + 0.5)·step."""
    lo, _, step = depth_bins
    n = depth_bin_count(depth_bins)
    return lo + (torch.arange(n, device=device, dtype=torch.float32) + 0.5) * step


def frustum_points(
    intrinsics: torch.Tensor,
    post_transform: torch.Tensor,
    cam_to_lidar: torch.Tensor,
    feature_hw: tuple[int, int],
    stride: int,
    depths: torch.Tensor,
) -> torch.Tensor:
    """(B, N, 3, 3), (B, N, 3, 3), (B, N, 4, 4) → (B, N, D, Hf, Wf, 3) LiDAR-frame points of
    the feature pixels' centres (full-resolution u = j·s + (s−1)/2) at each depth."""
    dev = intrinsics.device
    hf, wf = feature_hw
    v = torch.arange(hf, device=dev, dtype=torch.float64) * stride + (stride - 1) / 2
    u = torch.arange(wf, device=dev, dtype=torch.float64) * stride + (stride - 1) / 2
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (Hf, Wf, 3)
    proj = post_transform.to(torch.float64) @ intrinsics.to(torch.float64)
    rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(proj), pix)
    rays = rays / rays[..., 2:3]  # camera z = 1
    cam = rays[:, :, None] * depths.to(torch.float64)[None, None, :, None, None, None]
    t = cam_to_lidar.to(torch.float64)
    pts = (
        torch.einsum("bnij,bndhwj->bndhwi", t[..., :3, :3], cam) + t[:, :, None, None, None, :3, 3]
    )
    return pts.to(torch.float32)


def splat(
    features: torch.Tensor, points: torch.Tensor, voxel_size: float, pc_range: tuple[float, ...]
) -> torch.Tensor:
    """Sum-pool (B, N, D, Hf, Wf, C) point features at (B, N, D, Hf, Wf, 3) points into a
    (B, C, X, Y, Z) volume; points outside the range are dropped."""
    b = features.shape[0]
    c = features.shape[-1]
    dims = grid_shape([voxel_size] * 3, pc_range)
    lo = torch.tensor(pc_range[:3], device=points.device, dtype=torch.float32)
    idx = torch.floor((points - lo) / voxel_size).to(torch.int64)
    inside = ((idx >= 0) & (idx < torch.tensor(dims, device=idx.device))).all(dim=-1)
    batch = torch.arange(b, device=idx.device).view(b, *([1] * (idx.dim() - 2)))
    batch = batch.expand(idx.shape[:-1])
    flat = ((batch * dims[0] + idx[..., 0]) * dims[1] + idx[..., 1]) * dims[2] + idx[..., 2]
    flat = flat[inside]
    vals = features[inside]
    out = torch.zeros(
        b * dims[0] * dims[1] * dims[2], c, device=features.device, dtype=features.dtype
    )
    out.index_add_(0, flat, vals)
    return out.view(b, *dims, c).permute(0, 4, 1, 2, 3).contiguous()


class DepthNet(nn.Module):
    """Per-pixel depth distribution over D bins and C context channels."""

    def __init__(self, in_channels: int, depth_bins: int, channels: int) -> None:
        super().__init__()
        self.depth_bins = depth_bins
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, in_channels, 3, padding=1),
            nn.BatchNorm2d(in_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(in_channels, depth_bins + channels, 1),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(M, Cin, Hf, Wf) → depth logits (M, D, Hf, Wf) and context (M, C, Hf, Wf)."""
        out = self.net(x)
        return out[:, : self.depth_bins], out[:, self.depth_bins :]


class LSSViewTransform(nn.Module):
    def __init__(
        self,
        *,
        in_channels: int,
        channels: int,
        depth_bins: tuple[float, float, float],
        stride: int,
        voxel_size: float,
        pc_range: tuple[float, ...],
    ) -> None:
        super().__init__()
        self.depth_bins, self.stride = depth_bins, stride
        self.voxel_size, self.pc_range = voxel_size, pc_range
        self.depthnet = DepthNet(in_channels, depth_bin_count(depth_bins), channels)

    def forward(
        self,
        feats: torch.Tensor,
        intrinsics: torch.Tensor,
        post: torch.Tensor,
        cam_to_lidar: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (B, N, Cin, Hf, Wf) → volume (B, C, X, Y, Z), depth logits (B, N, D, Hf, Wf)."""
        b, n, _, hf, wf = feats.shape
        logits, context = self.depthnet(feats.flatten(0, 1))
        prob = logits.softmax(dim=1)
        lifted = prob[:, :, None] * context[:, None]  # (M, D, C, Hf, Wf)
        lifted = lifted.view(b, n, *lifted.shape[1:]).permute(0, 1, 2, 4, 5, 3)
        depths = depth_values(self.depth_bins, feats.device)
        pts = frustum_points(intrinsics, post, cam_to_lidar, (hf, wf), self.stride, depths)
        volume = splat(lifted, pts, self.voxel_size, self.pc_range)
        return volume, logits.view(b, n, *logits.shape[1:])
