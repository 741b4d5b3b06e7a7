"""Lift-splat view transform (LSS): camera features and depth distributions → a
(B, C, X, Y, Z) volume in the LiDAR frame.

For every feature-map pixel (stride s) and depth bin d, the frustum point is the pixel
centre lifted to camera depth d through ``(post · K)⁻¹`` and moved to the LiDAR frame by
``cam_to_lidar``; its feature is depth_prob(d) × context. Points are pooled (summed) into
the voxels they fall in by :func:`coocc.ops.frustum_pool`, which never forms the
(points × C) tensor of those products.

The depth distribution and the context come from a DepthNet: ``simple`` (:class:`DepthNet`,
a 3×3 and a 1×1 conv) or ``bevdepth`` (:class:`BEVDepthNet`, which also reads each
camera's intrinsics, augmentation and pose).
"""

from __future__ import annotations

import torch
from torch import nn
from torchvision.ops import DeformConv2d

from coocc.config import ConfigError, depth_bin_count
from coocc.models.blocks import conv_norm_act
from coocc.models.tensor_memo import TensorMemo
from coocc.ops.pool import PoolPlan, frustum_pool, frustum_pool_plan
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


def frustum_voxels(
    points: torch.Tensor, voxel_size: float, pc_range: tuple[float, ...]
) -> tuple[torch.Tensor, tuple[int, int, int]]:
    """(B, N, D, Hf, Wf, 3) LiDAR-frame frustum points → (B·N·D·Hf·Wf,) int64 flat voxel
    ``((b·X + i)·Y + j)·Z + k`` of each point (-1 outside the range), and (X, Y, Z)."""
    b = points.shape[0]
    dims = grid_shape([voxel_size] * 3, pc_range)
    lo = torch.tensor(pc_range[:3], device=points.device, dtype=torch.float32)
    # In place where possible: at the paper's setting there are millions of points.
    cell = (points - lo).div_(voxel_size).floor_()
    top = torch.tensor(dims, device=points.device, dtype=torch.float32)
    inside = ((cell >= 0) & (cell < top)).all(dim=-1)
    x, y, z = (cell[..., a].to(torch.int64) for a in range(3))
    del cell
    batch = torch.arange(b, device=points.device).view(b, *([1] * (points.dim() - 2)))
    flat = x.add_(batch * dims[0]).mul_(dims[1]).add_(y).mul_(dims[2]).add_(z)
    return flat.masked_fill_(~inside, -1).reshape(-1), dims


def frustum_plan(
    points: torch.Tensor, voxel_size: float, pc_range: tuple[float, ...]
) -> tuple[PoolPlan[torch.Tensor], tuple[int, int, int]]:
    """(B, N, D, Hf, Wf, 3) frustum points → their pooling plan into B (X, Y, Z) grids."""
    b = points.shape[0]
    point_voxel, dims = frustum_voxels(points, voxel_size, pc_range)
    return frustum_pool_plan(point_voxel, b * dims[0] * dims[1] * dims[2]), dims


def pool_volume(
    prob: torch.Tensor,
    context: torch.Tensor,
    plan: PoolPlan[torch.Tensor],
    dims: tuple[int, int, int],
) -> torch.Tensor:
    """prob (B·N, D, Hf, Wf) × context (B·N, C, Hf, Wf) summed into the (B, C, X, Y, Z)
    volume by ``plan``, without forming the (points × C) products."""
    b = plan.n_voxels // (dims[0] * dims[1] * dims[2])
    pooled = frustum_pool(prob, context.permute(0, 2, 3, 1), plan, batch_size=b)
    return pooled.view(b, -1, *dims)


def splat(
    prob: torch.Tensor,
    context: torch.Tensor,
    points: torch.Tensor,
    voxel_size: float,
    pc_range: tuple[float, ...],
) -> torch.Tensor:
    """Sum-pools the lifted frustum into a (B, C, X, Y, Z) volume: frustum point
    (b, n, d, h, w) at ``points`` (B, N, D, Hf, Wf, 3) carries prob (B·N, D, Hf, Wf) ×
    context (B·N, C, Hf, Wf); points outside the range are dropped."""
    plan, dims = frustum_plan(points, voxel_size, pc_range)
    return pool_volume(prob, context, plan, dims)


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


CAMERA_PARAMETERS = 22
"""Length of :func:`camera_parameters`' vector."""


def camera_parameters(
    intrinsics: torch.Tensor, post: torch.Tensor, cam_to_lidar: torch.Tensor
) -> torch.Tensor:
    """(B, N, 3, 3) K, (B, N, 3, 3) post_transform, (B, N, 4, 4) cam_to_lidar → (B, N, 22)
    per-camera vector of the BEVDepth DepthNet: fx, fy, cx, cy; the image augmentation's
    2×2 rotation/scale with its translation, row by row (p00, p01, t0, p10, p11, t1); the
    3×4 [R | t] of cam_to_lidar, row by row."""
    k = intrinsics
    return torch.cat(
        [
            torch.stack([k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2]], dim=-1),
            post[..., :2, :].flatten(-2),
            cam_to_lidar[..., :3, :].flatten(-2),
        ],
        dim=-1,
    )


class _BasicBlock(nn.Module):
    """ResNet basic block at constant width: (conv 3×3-BN-ReLU-conv 3×3-BN) + x, ReLU."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            conv_norm_act(channels, channels, 3, dims=2),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = torch.relu(self.body(x) + x)
        return out


class _ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1×1 and dilated 3×3 (6, 12, 18) branches and an
    image-pooled branch, concatenated → 1×1-BN-ReLU, dropout 0.5 (training)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            [conv_norm_act(channels, channels, 1, dims=2)]
            + [conv_norm_act(channels, channels, 3, dilation=d, dims=2) for d in (6, 12, 18)]
        )
        self.pooled = nn.Sequential(
            nn.AdaptiveAvgPool2d(1), conv_norm_act(channels, channels, 1, dims=2)
        )
        self.project = nn.Sequential(
            conv_norm_act(5 * channels, channels, 1, dims=2), nn.Dropout(0.5)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(M, C, H, W) → (M, C, H, W)."""
        pooled = self.pooled(x).expand(-1, -1, *x.shape[-2:])  # a 1×1 map: upsampling = copy
        out: torch.Tensor = self.project(torch.cat([*(b(x) for b in self.branches), pooled], 1))
        return out


class _DeformableConv(nn.Module):
    """3×3 deformable conv in 4 channel groups with one learned offset field (the offsets
    start at zero, so it starts as a plain grouped conv)."""

    def __init__(self, channels: int, groups: int = 4) -> None:
        super().__init__()
        self.offset = nn.Conv2d(channels, 2 * 3 * 3, 3, padding=1)
        for p in self.offset.parameters():
            nn.init.zeros_(p)
        self.conv = DeformConv2d(channels, channels, 3, padding=1, groups=groups, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.conv(x, self.offset(x))
        return out


class _SEGate(nn.Module):
    """x · sigmoid(1×1(ReLU(1×1(v)))) with v a per-image vector: a channel gate from the
    camera parameters."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(channels, channels, 1)
        self.expand = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """x (M, C, H, W), v (M, C) → (M, C, H, W)."""
        gate = self.expand(torch.relu(self.reduce(v[:, :, None, None])))
        out: torch.Tensor = x * gate.sigmoid()
        return out


def _mlp(cin: int, channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(cin, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels)
    )


class BEVDepthNet(nn.Module):
    """BEVDepth's camera-aware DepthNet, the authors' choice.

    reduce 3×3-BN-ReLU (Cin → mid); the camera parameters (:func:`camera_parameters`,
    BatchNorm1d-normalised) through two MLPs (→ mid → mid) gate the reduced map (SE) for
    the context and the depth paths; context: 1×1 → C; depth: 3 residual basic blocks,
    ASPP, a 3×3 deformable conv, 1×1 → D.

    The authors' vector has 27 entries for nuScenes: the 5 entries of their BEV
    augmentation (which coocc does not have) sit between the image augmentation's and the
    extrinsics, camera → LiDAR as here (their loader's ``rot, tran`` are lidar2cam⁻¹,
    though their code names them sensor2ego); here it has :data:`CAMERA_PARAMETERS` = 22.
    """

    def __init__(self, in_channels: int, depth_bins: int, channels: int, mid: int) -> None:
        super().__init__()
        if mid % 4:
            raise ValueError(
                f"camera.depthnet_channels: {mid} is not a multiple of 4 (the deformable "
                "conv's channel groups)"
            )
        self.reduce = nn.Sequential(
            nn.Conv2d(in_channels, mid, 3, padding=1), nn.BatchNorm2d(mid), nn.ReLU(inplace=True)
        )
        self.camera_norm = nn.BatchNorm1d(CAMERA_PARAMETERS)
        self.context_mlp, self.context_gate = _mlp(CAMERA_PARAMETERS, mid), _SEGate(mid)
        self.context = nn.Conv2d(mid, channels, 1)
        self.depth_mlp, self.depth_gate = _mlp(CAMERA_PARAMETERS, mid), _SEGate(mid)
        self.depth = nn.Sequential(
            *(_BasicBlock(mid) for _ in range(3)),
            _ASPP(mid),
            _DeformableConv(mid),
            nn.Conv2d(mid, depth_bins, 1),
        )

    def forward(self, x: torch.Tensor, cameras: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(M, Cin, Hf, Wf) features, (M, 22) camera parameters → depth logits
        (M, D, Hf, Wf) and context (M, C, Hf, Wf)."""
        if self.training and x.shape[0] == 1 and not _synced(self.camera_norm):
            # BatchNorm over a single image fails (camera vector, ASPP's pooled branch).
            raise ConfigError(
                "camera.depthnet: 'bevdepth' trains with BatchNorm over the images of a "
                "micro-batch and cannot train on 1 image (1 sample of 1 camera); raise "
                "optim.batch_size or use camera.depthnet=simple"
            )
        cams = self.camera_norm(cameras.float())  # fx ~ 10³ px: kept out of float16
        x = self.reduce(x)
        context = self.context(self.context_gate(x, self.context_mlp(cams)))
        depth = self.depth(self.depth_gate(x, self.depth_mlp(cams)))
        return depth, context


def _synced(bn: nn.Module) -> bool:
    """Whether ``bn`` takes its statistics over several ranks (SyncBatchNorm under DDP)."""
    return (
        isinstance(bn, nn.SyncBatchNorm)
        and torch.distributed.is_initialized()
        and (torch.distributed.get_world_size() > 1)
    )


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
        depthnet: str = "simple",
        depthnet_channels: int = 512,
        depth_topk: int = 0,
    ) -> None:
        super().__init__()
        self.depth_bins, self.stride, self.depth_topk = depth_bins, stride, depth_topk
        self.voxel_size, self.pc_range = voxel_size, pc_range
        self._last_plan: TensorMemo[tuple[PoolPlan[torch.Tensor], tuple[int, int, int]]] = (
            TensorMemo()
        )
        d = depth_bin_count(depth_bins)
        self.depthnet: DepthNet | BEVDepthNet
        if depthnet == "simple":
            self.depthnet = DepthNet(in_channels, d, channels)
        elif depthnet == "bevdepth":
            self.depthnet = BEVDepthNet(in_channels, d, channels, depthnet_channels)
        else:
            raise ValueError(f"argument 'depthnet': {depthnet!r}; choose 'simple' or 'bevdepth'")

    def forward(
        self,
        feats: torch.Tensor,
        intrinsics: torch.Tensor,
        post: torch.Tensor,
        cam_to_lidar: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (B, N, Cin, Hf, Wf) → volume (B, C, X, Y, Z), depth logits (B, N, D, Hf, Wf)."""
        b, n, _, hf, wf = feats.shape
        if isinstance(self.depthnet, BEVDepthNet):
            cams = camera_parameters(intrinsics, post, cam_to_lidar)
            logits, context = self.depthnet(feats.flatten(0, 1), cams.flatten(0, 1))
        else:
            logits, context = self.depthnet(feats.flatten(0, 1))
        plan, dims = self._plan(intrinsics, post, cam_to_lidar, (hf, wf))
        volume = pool_volume(self._depth_weights(logits), context, plan, dims)
        return volume, logits.view(b, n, *logits.shape[1:])

    def _depth_weights(self, logits: torch.Tensor) -> torch.Tensor:
        """(M, D, Hf, Wf) logits → the depth distribution; with ``depth_topk`` only each
        ray's k most likely bins keep their probability (the rest 0, not renormalised), so
        the splatted volume is empty where no ray places its surface."""
        probs = logits.softmax(dim=1)
        if not self.depth_topk or self.depth_topk >= probs.shape[1]:
            return probs
        top = probs.topk(self.depth_topk, dim=1).indices
        keep = torch.zeros_like(probs).scatter_(1, top, 1.0)
        return probs * keep

    def _plan(
        self,
        intrinsics: torch.Tensor,
        post: torch.Tensor,
        cam_to_lidar: torch.Tensor,
        feature_hw: tuple[int, int],
    ) -> tuple[PoolPlan[torch.Tensor], tuple[int, int, int]]:
        """The pooling plan of this rig; the last one is kept, so a fixed rig (evaluation,
        a video without augmentation) computes its float64 geometry and sort once."""
        rig = (intrinsics, post, cam_to_lidar)
        kept = self._last_plan.get(rig, feature_hw)
        if kept is not None:
            return kept
        depths = depth_values(self.depth_bins, intrinsics.device)
        pts = frustum_points(intrinsics, post, cam_to_lidar, feature_hw, self.stride, depths)
        plan, dims = self._last_plan.put(
            rig, frustum_plan(pts, self.voxel_size, self.pc_range), feature_hw
        )
        return plan, dims
