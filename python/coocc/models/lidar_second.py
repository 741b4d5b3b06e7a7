"""The authors' LiDAR-only encoder (``lidar.encoder = "second"``, ``coocc_lidar.py``): UVTR's
SparseEncoderHD on coocc's sparse convolution, then SECOND3D and SECOND3DFPN on the dense
fused grid (docs/results/fidelity-sources.md, point 9).

points ─voxelize─► SparseTensor on the LiDAR grid, one z cell more than the range (as
mmdetection3d's sparse shape, so the last stride-2 conv without z padding lands on the
fused grid) ─SubM 3³ to b + BN + ReLU─► three stages of two residual SubM blocks and a
stride-2 3³ sparse conv (b → 2b → 4b → 8b; the third without z padding) ─two blocks at 8b,
a 1³ sparse conv to C + BN + ReLU─► dense (B, C, X, Y, Z) ─SECOND3D: three branches on that
volume, each a 3 × 3 × 1 conv (x, y; none across z) at stride 1 / 2 / 4 in x and y and five
more at stride 1, widths C / 2C / 4C─► SECOND3DFPN: each branch back to C at the fused grid
(a 1³ conv, 2 × 2 × 1 and 4 × 4 × 1 transposed convs), summed, three 3³ convs ─► F_L.

Every norm is BatchNorm (eps 1e-3, momentum 0.01), every conv without bias, as theirs. The
mask is the sparse encoder's output sites on the fused grid (the volume itself is dense).
"""

from __future__ import annotations

from functools import partial

import torch
from torch import nn

from coocc.config import CoOccConfig
from coocc.models.lidar_input import LidarInput
from coocc.models.lidar_sparse import SparseBasicBlock
from coocc.ops.voxelize import grid_shape
from coocc.sparse import SparseConv3d, SparseSequential, SparseTensor, SubMConv3d, spconv_backend

# mmdetection3d's (and the authors') norm settings for these modules.
BatchNorm1d = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)
BatchNorm3d = partial(nn.BatchNorm3d, eps=1e-3, momentum=0.01)


def _conv_bn_relu(conv: nn.Module, channels: int) -> nn.Sequential:
    return nn.Sequential(conv, BatchNorm3d(channels), nn.ReLU(inplace=True))


class SparseEncoderHD(nn.Module):
    """LiDAR voxels (N, F) at (b, x, y, z) sites → SparseTensor at the fused grid, C
    channels (three stride-2 stages: the LiDAR voxel must be 1/8 of the fused voxel)."""

    def __init__(self, point_features: int, base_channels: int, channels: int) -> None:
        super().__init__()
        b = base_channels
        self.input = SparseSequential(
            SubMConv3d(point_features, b, 3, indice_key="subm1"),
            BatchNorm1d(b),
            nn.ReLU(),
        )
        stages: list[SparseSequential] = []
        width = b
        for i in range(3):
            out = 2 * width
            z_padding = 0 if i == 2 else 1
            stages.append(
                SparseSequential(
                    SparseBasicBlock(width, f"subm{i + 1}", BatchNorm1d),
                    SparseBasicBlock(width, f"subm{i + 1}", BatchNorm1d),
                    SparseConv3d(
                        width,
                        out,
                        3,
                        stride=2,
                        padding=(1, 1, z_padding),
                        indice_key=f"spconv{i + 2}",
                    ),
                    BatchNorm1d(out),
                    nn.ReLU(),
                )
            )
            width = out
        stages.append(
            SparseSequential(
                SparseBasicBlock(width, "subm4", BatchNorm1d),
                SparseBasicBlock(width, "subm4", BatchNorm1d),
            )
        )
        self.stages = SparseSequential(*stages)
        self.output = SparseSequential(
            SparseConv3d(width, channels, 1, indice_key="spconv_out"), BatchNorm1d(channels),
            nn.ReLU(),
        )  # fmt: skip

    def forward(self, x: SparseTensor) -> SparseTensor:
        out: SparseTensor = self.output(self.stages(self.input(x)))
        return out


class Second3d(nn.Module):
    """SECOND3D: (B, C, X, Y, Z) → three maps (B, C·2^i, X/s, Y/s, Z), s = 1, 2, 4, each
    from the input (not cascaded), convs 3 × 3 × 1 (no mixing across z)."""

    def __init__(
        self, channels: int, layers: int = 5, strides: tuple[int, ...] = (1, 2, 4)
    ) -> None:
        super().__init__()
        self.branches = nn.ModuleList()
        for i, s in enumerate(strides):
            width = channels * 2**i
            convs = [_conv_bn_relu(self._conv(channels, width, s), width)]
            convs += [_conv_bn_relu(self._conv(width, width, 1), width) for _ in range(layers)]
            self.branches.append(nn.Sequential(*convs))
        for m in self.modules():  # the authors' Kaiming init of these convs
            if isinstance(m, nn.Conv3d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @staticmethod
    def _conv(c_in: int, c_out: int, stride: int) -> nn.Conv3d:
        return nn.Conv3d(
            c_in, c_out, (3, 3, 1), stride=(stride, stride, 1), padding=(1, 1, 0), bias=False
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [branch(x) for branch in self.branches]


class Second3dFPN(nn.Module):
    """SECOND3DFPN: the three maps back to C channels at the input grid (a 1³ conv at stride
    1, transposed convs of kernel = stride 2 × 2 × 1 and 4 × 4 × 1), summed, then three 3³
    conv-BN-ReLU."""

    def __init__(self, channels: int, strides: tuple[int, ...] = (1, 2, 4), extra: int = 3) -> None:
        super().__init__()
        self.lateral = nn.ModuleList()
        for i, s in enumerate(strides):
            width = channels * 2**i
            up: nn.Module = (
                nn.Conv3d(width, channels, 1, bias=False)
                if s == 1
                else nn.ConvTranspose3d(width, channels, (s, s, 1), stride=(s, s, 1), bias=False)
            )
            self.lateral.append(_conv_bn_relu(up, channels))
        self.extra = nn.Sequential(*(
            _conv_bn_relu(nn.Conv3d(channels, channels, 3, padding=1, bias=False), channels)
            for _ in range(extra)
        ))  # fmt: skip

    def forward(self, levels: list[torch.Tensor]) -> torch.Tensor:
        merged = torch.stack([f(x) for f, x in zip(self.lateral, levels, strict=True)]).sum(0)
        out: torch.Tensor = self.extra(merged)
        return out


class SecondLidarBranch(nn.Module):
    """LiDAR voxels → SparseEncoderHD → SECOND3D → SECOND3DFPN → (B, C, X, Y, Z) on the
    fused grid and the (B, X, Y, Z) mask of the encoder's output sites."""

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
        if abs(fused_voxel_size / voxel_size - 8) > 1e-6:
            raise ValueError(
                f"argument 'voxel_size': SparseEncoderHD halves three times, so the fused voxel "
                f"({fused_voxel_size} m) must be 8 LiDAR voxels, got {voxel_size} m"
            )
        x, y, z = grid_shape([voxel_size] * 3, pc_range)
        self.sparse_shape = (x, y, z + 1)
        self.fused_shape = grid_shape([fused_voxel_size] * 3, pc_range)
        self.channels = channels
        self.encoder = SparseEncoderHD(point_features, base_channels, channels)
        self.backbone = Second3d(channels)
        self.neck = Second3dFPN(channels)

    @classmethod
    def from_config(cls, cfg: CoOccConfig) -> SecondLidarBranch:
        lid = cfg.lidar
        return cls(
            channels=lid.channels, base_channels=lid.base_channels, voxel_size=lid.voxel_size,
            fused_voxel_size=cfg.fused_voxel_size, pc_range=tuple(cfg.grid.pc_range),
            point_features=lid.point_feature_count,
            backend=lid.encoder_backend,
        )  # fmt: skip

    def forward(self, lidar: LidarInput) -> tuple[torch.Tensor, torch.Tensor]:
        """The batch's LiDAR voxels → volume (B, C, X, Y, Z), mask (B, X, Y, Z)."""
        v, batch_size, dev = lidar.voxels, lidar.batch_size, lidar.device
        x, y, z = self.fused_shape
        mask = torch.zeros(batch_size, x, y, z, dtype=torch.bool, device=dev)
        if v.coords.shape[0] == 0:  # no point inside the range: the dense part runs on zeros
            dense = v.mean.new_zeros(batch_size, self.channels, x, y, z, device=dev)
        else:
            sites = torch.cat([v.batch[:, None], v.coords], dim=1).to(dev, torch.int32)
            t = SparseTensor(
                v.mean.to(dev), sites.contiguous(), self.sparse_shape, batch_size,
                spconv=spconv_backend.state_for(self.backend),
            )  # fmt: skip
            t = self.encoder(t)
            if t.spatial_shape != self.fused_shape:
                raise ValueError(
                    f"the encoder's grid {t.spatial_shape} is not the fused grid {self.fused_shape}"
                )
            idx = t.indices.long()
            mask[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]] = True
            dense = t.dense()
        return self.neck(self.backbone(dense)), mask
