"""The sparse LiDAR encoder (``lidar.encoder = "sparse"``): OpenOccupancy's and the
authors' SparseLiDAREnc8x on coocc's own sparse convolution (:mod:`coocc.sparse`).

points ─voxelize (mean of x, y, z, intensity, time per LiDAR voxel)─► SparseTensor on the
LiDAR grid (800×800×64 at 0.125 m for nuScenes) ─SubM 3³ + GroupNorm + ReLU─► per stage:
a stride-2 sparse 3³ conv (+ BN + ReLU) and two residual SubM blocks, one stage per halving
from the LiDAR voxel to the fused voxel (``lidar_stride`` = 8: three) ─SubM 3³ + GroupNorm
+ ReLU─► dense onto the fused grid. Widths: ``base_channels`` doubled each stage.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from coocc.config import CoOccConfig
from coocc.models.lidar_input import LidarInput
from coocc.models.openoccupancy import group_norm
from coocc.ops.voxelize import grid_shape
from coocc.sparse import (
    SparseConv3d,
    SparseModule,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
    spconv_backend,
)


class SparseBasicBlock(SparseModule):
    """SubM 3³ + BN + ReLU, SubM 3³ + BN, plus the input, ReLU (sites unchanged); ``norm``
    makes each BatchNorm1d (PyTorch's defaults unless given)."""

    def __init__(
        self, channels: int, indice_key: str, norm: Callable[[int], nn.Module] = nn.BatchNorm1d
    ) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(channels, channels, 3, indice_key=indice_key)
        self.bn1 = norm(channels)
        self.conv2 = SubMConv3d(channels, channels, 3, indice_key=indice_key)
        self.bn2 = norm(channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y: SparseTensor = self.conv1(x)
        y = y.replace_features(F.relu(self.bn1(y.features)))
        y = self.conv2(y)
        return y.replace_features(F.relu(self.bn2(y.features) + x.features))


class SparseLidarBranch(nn.Module):
    """LiDAR voxels → the sparse encoder → (B, C, X, Y, Z) on the fused grid and the (B, X,
    Y, Z) mask of fused voxels the encoder's output sites cover."""

    def __init__(
        self,
        *,
        channels: int,
        base_channels: int,
        voxel_size: float,
        fused_voxel_size: float,
        pc_range: tuple[float, ...],
        point_features: int = 5,
        backend: str = "coocc",
    ) -> None:
        super().__init__()
        spconv_backend.state_for(backend)  # an unknown backend or a missing spconv fails here
        self.backend = backend
        ratio = fused_voxel_size / voxel_size
        stages = round(math.log2(ratio))
        if abs(2**stages - ratio) > 1e-6:
            raise ValueError(
                f"argument 'voxel_size': the fused voxel {fused_voxel_size} m is not a "
                f"power-of-two multiple of the LiDAR voxel {voxel_size} m"
            )
        self.voxel_size, self.pc_range = voxel_size, pc_range
        self.sparse_shape = grid_shape([voxel_size] * 3, pc_range)
        self.fused_shape = grid_shape([fused_voxel_size] * 3, pc_range)
        self.channels = channels
        self.input = SparseSequential(
            # Biased like OpenOccupancy's (spconv's default) input and output convs.
            SubMConv3d(point_features, base_channels, 3, bias=True, indice_key="subm0"),
            group_norm(base_channels),
            nn.ReLU(),
        )
        blocks = []
        width = base_channels
        for i in range(stages):
            out = base_channels * 2 ** (i + 1)
            blocks.append(
                SparseSequential(
                    SparseConv3d(width, out, 3, stride=2, padding=1, indice_key=f"down{i}"),
                    nn.BatchNorm1d(out),
                    nn.ReLU(),
                    SparseBasicBlock(out, f"subm{i + 1}"),
                    SparseBasicBlock(out, f"subm{i + 1}"),
                )
            )
            width = out
        self.stages = SparseSequential(*blocks)
        self.output = SparseSequential(
            SubMConv3d(width, channels, 3, bias=True, indice_key=f"subm{stages}"),
            group_norm(channels),
            nn.ReLU(),
        )

    @classmethod
    def from_config(cls, cfg: CoOccConfig) -> SparseLidarBranch:
        lid = cfg.lidar
        return cls(
            channels=lid.channels,
            base_channels=lid.base_channels,
            voxel_size=lid.voxel_size,
            fused_voxel_size=cfg.fused_voxel_size,
            pc_range=tuple(cfg.grid.pc_range),
            point_features=lid.point_feature_count,
            backend=lid.encoder_backend,
        )

    def forward(self, lidar: LidarInput) -> tuple[torch.Tensor, torch.Tensor]:
        """The batch's LiDAR voxels → volume (B, C, X, Y, Z), mask (B, X, Y, Z)."""
        v, batch_size, dev = lidar.voxels, lidar.batch_size, lidar.device
        x, y, z = self.fused_shape
        if v.coords.shape[0] == 0:  # no point inside the range
            volume = v.mean.new_zeros(batch_size, self.channels, x, y, z, device=dev)
            return volume, torch.zeros(batch_size, x, y, z, dtype=torch.bool, device=dev)
        sites = torch.cat([v.batch[:, None], v.coords], dim=1).to(dev, torch.int32).contiguous()
        t = SparseTensor(
            v.mean.to(dev), sites, self.sparse_shape, batch_size,
            spconv=spconv_backend.state_for(self.backend),
        )  # fmt: skip
        t = self.output(self.stages(self.input(t)))
        if t.spatial_shape != self.fused_shape:
            raise ValueError(
                f"the encoder's grid {t.spatial_shape} is not the fused grid {self.fused_shape}"
            )
        mask = torch.zeros(batch_size, x, y, z, dtype=torch.bool, device=dev)
        idx = t.indices.long()
        mask[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]] = True
        return t.dense(), mask
