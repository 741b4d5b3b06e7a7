"""OpenOccupancy's occupancy network on the fused volume, as the paper uses it (section IV-A:
"the same occupancy decoder and head as OpenOccupancy", cascade ratio 2).

F_IL ─3D ResNet (stem + stages)─► FPN3D (one map per stage) ─► occupancy head:
  per-level 3³ conv → soft weights (softmax over levels, per voxel) → one coarse map →
  coarse logits on the fused grid; cascade: every coarse voxel predicted occupied (in
  training at most ``fine_topk`` of them, drawn at random) is split into its r³ children,
  each classified from the coarse features sampled at its centre and the image features
  at its projection into every camera (summed over cameras). Children of coarse voxels
  predicted free are free. docs/design.md §7 lists the sources and the deviations.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from coocc.losses import OccupancyTerms, block_mode_target
from coocc.models.blocks import ResBlock3d, conv_norm_act
from coocc.models.decoding import CameraGeometry, DecoderInputs, DecoderOutputs
from coocc.ops import sample_volume

FREE = 0
# Non-free logits of fine voxels that are not refined: softmax gives free probability 1.
_UNREFINED_LOGIT = -1e4


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 16 groups (the authors') where each group keeps at least 4 channels,
    fewer groups below 64 channels. On (N, C) point features a one-channel group would
    normalise every value to 0 (its own mean), so the layer would output only its bias."""
    groups = max(g for g in range(1, 17) if channels % g == 0 and channels // g >= min(4, channels))
    return nn.GroupNorm(groups, channels)


class ResNet3d(nn.Module):
    """OpenOccupancy's CustomResNet3D: a 1×1×1 channel stem (no spatial downsampling),
    then one stage per width, each ``blocks`` basic blocks, stride 1 for the first stage
    and 2 after. (B, C, X, Y, Z) → one (B, Cᵢ, X/2ⁱ, Y/2ⁱ, Z/2ⁱ) map per stage (rounded
    up)."""

    def __init__(self, in_channels: int, widths: Sequence[int], blocks: int) -> None:
        super().__init__()
        self.stem = conv_norm_act(in_channels, widths[0], 1)
        stages = []
        prev = widths[0]
        for i, w in enumerate(widths):
            layers = [ResBlock3d(prev, w, stride=1 if i == 0 else 2)]
            layers += [ResBlock3d(w, w) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
            prev = w
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        x = self.stem(x)
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out


class FPN3d(nn.Module):
    """OpenOccupancy's FPN3D: 1×1 lateral conv-BN-ReLU per level, top-down trilinear sum,
    3³ conv-BN-ReLU per level; every level is kept, each ``channels`` wide."""

    def __init__(self, in_channels: Sequence[int], channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(conv_norm_act(c, channels, 1) for c in in_channels)
        self.output = nn.ModuleList(conv_norm_act(channels, channels, 3) for _ in in_channels)

    def forward(self, levels: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        lat = [conv(x) for conv, x in zip(self.lateral, levels, strict=True)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(
                lat[i], size=lat[i - 1].shape[-3:], mode="trilinear", align_corners=False
            )
        return [conv(x) for conv, x in zip(self.output, lat, strict=True)]


def project_to_images(
    points: torch.Tensor, geometry: CameraGeometry, batch_id: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 3) LiDAR-frame points of sample ``batch_id`` → (N, P, 2) grid_sample coordinates
    in [-1, 1] (x right, y down; align_corners=False over the image) and an (N, P) mask of
    points in front of the camera and inside its image."""
    t = geometry.cam_to_lidar[batch_id].to(points.dtype)  # (N, 4, 4)
    rot, trans = t[:, :3, :3], t[:, :3, 3]
    cam = torch.einsum("nji,npj->npi", rot, points[None] - trans[:, None])  # R⁻¹ (p − t)
    z = cam[..., 2]
    front = z > 1e-3
    pix = cam / z.clamp(min=1e-3)[..., None]
    proj = geometry.post_transform[batch_id].to(points.dtype) @ geometry.intrinsics[batch_id].to(
        points.dtype
    )
    uvw = torch.einsum("nij,npj->npi", proj, pix)
    h, w = geometry.image_size
    norm = torch.stack([(2 * uvw[..., 0] + 1) / w - 1, (2 * uvw[..., 1] + 1) / h - 1], dim=-1)
    inside = front & (norm.abs() <= 1).all(dim=-1)
    return norm, inside


class OccupancyHead(nn.Module):
    """OpenOccupancy's OccHead with soft level weights and cascade refinement.

    Args:
        in_channels: width of every FPN level.
        levels: number of FPN levels.
        num_classes: K including free (class 0).
        cascade_ratio: r; the GT grid is the fused grid × r (1: no refinement).
        image_channels: channels of the camera features the fine points sample (0: none).
        fine_topk: in training, at most this many coarse voxels are refined (0: all).
        refine: False keeps only the coarse prediction, trilinearly upsampled to the GT
            grid (the authors' LiDAR-only configuration).
    """

    def __init__(
        self,
        in_channels: int,
        levels: int,
        num_classes: int,
        *,
        cascade_ratio: int,
        image_channels: int = 0,
        fine_topk: int = 15_000,
        refine: bool = True,
    ) -> None:
        super().__init__()
        mid = in_channels // 2
        self.ratio, self.fine_topk = cascade_ratio, fine_topk
        self.refine = refine and cascade_ratio > 1
        self.level_convs = nn.ModuleList(conv_norm_act(in_channels, mid, 3) for _ in range(levels))
        # The last 1³ convs without bias, the image input conv with one: OccHead's
        # (mmcv's default conv_cfg, and img_mlp_0's plain nn.Conv2d).
        self.soft_weights = nn.Sequential(
            conv_norm_act(mid, mid // 2, 1), nn.Conv3d(mid // 2, levels, 1, bias=False)
        )
        self.predict = nn.Sequential(
            conv_norm_act(mid, mid // 2, 1), nn.Conv3d(mid // 2, num_classes, 1, bias=False)
        )
        self.image_in: nn.Module | None = None
        self.image_out: nn.Module | None = None
        point_in = mid
        if self.refine and image_channels:
            self.image_in = nn.Sequential(
                nn.Conv2d(image_channels, mid, 1),
                group_norm(mid),
                nn.ReLU(inplace=True),
            )
            self.image_out = nn.Sequential(
                nn.Linear(mid, mid // 2), group_norm(mid // 2), nn.ReLU(inplace=True)
            )
            point_in += mid // 2
        self.fine_mlp = (
            nn.Sequential(
                nn.Linear(point_in, mid // 2),
                group_norm(mid // 2),
                nn.ReLU(inplace=True),
                nn.Linear(mid // 2, num_classes),
            )
            if self.refine
            else None
        )

    def forward(
        self,
        levels: Sequence[torch.Tensor],
        pc_range: Sequence[float],
        image_features: torch.Tensor | None = None,
        geometry: CameraGeometry | None = None,
    ) -> DecoderOutputs:
        """FPN maps (B, C, X'/2ⁱ, ...) → :class:`DecoderOutputs`. ``image_features``
        (B, N, C_img, Hf, Wf) and ``geometry`` are needed when the head samples images."""
        feats = [conv(x) for conv, x in zip(self.level_convs, levels, strict=True)]
        size = feats[0].shape[-3:]
        weights = self.soft_weights(feats[0]).softmax(dim=1)  # (B, L, X', Y', Z')
        voxel = sum(
            weights[:, i : i + 1]
            * (f if i == 0 else F.interpolate(f, size=size, mode="trilinear", align_corners=False))
            for i, f in enumerate(feats)
        )
        assert isinstance(voxel, torch.Tensor)
        coarse = self.predict(voxel)
        r = self.ratio
        b, k = coarse.shape[:2]
        fine_shape = (size[0] * r, size[1] * r, size[2] * r)
        if not self.refine:
            logits = coarse if r == 1 else F.interpolate(
                coarse, size=fine_shape, mode="trilinear", align_corners=False
            )  # fmt: skip
            return DecoderOutputs(coarse, logits, None, None)
        parents = torch.nonzero(coarse.detach().argmax(dim=1) != FREE)  # (n, 4)
        if self.training and self.fine_topk and parents.shape[0] > self.fine_topk:
            keep = torch.randperm(parents.shape[0], device=parents.device)[: self.fine_topk]
            parents = parents[keep.sort().values]
        index = _children(parents, r)  # (n·r³, 4) on the GT grid
        logits = torch.full(
            (b, *fine_shape, k), _UNREFINED_LOGIT, device=coarse.device, dtype=coarse.dtype
        )
        logits[..., FREE] = 0.0
        point_logits = coarse.new_zeros((0, k))
        if index.shape[0]:
            point_logits = self._classify(
                voxel, index, fine_shape, pc_range, image_features, geometry
            )
            logits = logits.index_put(tuple(index.T), point_logits.to(logits.dtype))
        return DecoderOutputs(coarse, logits.permute(0, 4, 1, 2, 3), point_logits, index)

    def _classify(
        self,
        voxel: torch.Tensor,
        index: torch.Tensor,
        fine_shape: tuple[int, int, int],
        pc_range: Sequence[float],
        image_features: torch.Tensor | None,
        geometry: CameraGeometry | None,
    ) -> torch.Tensor:
        """Fine voxels (P, 4) → (P, K) logits from the coarse features (trilinear at the
        voxel centre) and, with images, the summed image features at its projections."""
        assert self.fine_mlp is not None
        dims = torch.tensor(fine_shape, device=voxel.device, dtype=voxel.dtype)
        centre = (index[:, 1:].to(voxel.dtype) + 0.5) / dims  # (P, 3) in [0, 1]
        lo = torch.tensor(pc_range[:3], device=voxel.device, dtype=voxel.dtype)
        hi = torch.tensor(pc_range[3:], device=voxel.device, dtype=voxel.dtype)
        metric = lo + centre * (hi - lo)
        grid = (centre * 2 - 1).flip(-1)  # sample_volume reads (z, y, x)
        per_sample = []
        for bi in range(voxel.shape[0]):
            sel = torch.nonzero(index[:, 0] == bi).squeeze(1)
            f = sample_volume(voxel[bi : bi + 1], grid[sel][None])[0].T  # (P_b, C)
            if self.image_in is not None:
                if image_features is None or geometry is None:
                    raise ValueError(
                        "argument 'image_features': this head samples the images; pass the "
                        "camera features and geometry"
                    )
                f = torch.cat(
                    [f, self._image_features(image_features, geometry, metric[sel], bi)], 1
                )
            per_sample.append((sel, f))
        c = per_sample[0][1].shape[1]
        feats = voxel.new_zeros((index.shape[0], c))
        for sel, f in per_sample:
            feats = feats.index_copy(0, sel, f)
        out: torch.Tensor = self.fine_mlp(feats)
        return out

    def _image_features(
        self,
        image_features: torch.Tensor,
        geometry: CameraGeometry,
        points: torch.Tensor,
        batch_id: int,
    ) -> torch.Tensor:
        """(P, 3) LiDAR-frame points of one sample → (P, C/4) image features: each
        camera's projected feature map (bilinear, zero outside), summed over cameras."""
        assert self.image_in is not None and self.image_out is not None
        maps = self.image_in(image_features[batch_id])  # (N, C', Hf, Wf)
        norm, inside = project_to_images(points, geometry, batch_id)
        sampled = F.grid_sample(
            maps,
            norm[:, :, None].to(maps.dtype),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )[..., 0]  # fmt: skip  (N, C', P)
        summed = (sampled * inside[:, None].to(sampled.dtype)).sum(dim=0).T  # (P, C')
        out: torch.Tensor = self.image_out(summed)
        return out


def _children(parents: torch.Tensor, ratio: int) -> torch.Tensor:
    """(n, 4) coarse (b, x, y, z) → (n·r³, 4) indices of their children on the fine grid,
    the r³ children of each parent consecutive."""
    o = torch.arange(ratio, device=parents.device)
    off = torch.stack(torch.meshgrid(o, o, o, indexing="ij"), -1).reshape(-1, 3)  # (r³, 3)
    fine = parents[:, None, 1:] * ratio + off[None]
    batch = parents[:, None, :1].expand(-1, off.shape[0], 1)
    return torch.cat([batch, fine], dim=-1).reshape(-1, 4)


class OpenOccupancyDecoder(nn.Module):
    """ResNet3d → FPN3d → :class:`OccupancyHead` on the fused volume (B, C, X', Y', Z')."""

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        *,
        stage_channels: Sequence[int],
        blocks_per_stage: int,
        fpn_channels: int,
        cascade_ratio: int,
        image_channels: int = 0,
        fine_topk: int = 15_000,
        refine: bool = True,
    ) -> None:
        super().__init__()
        self.encoder = ResNet3d(in_channels, stage_channels, blocks_per_stage)
        self.neck = FPN3d(stage_channels, fpn_channels)
        self.head = OccupancyHead(
            fpn_channels,
            len(stage_channels),
            num_classes,
            cascade_ratio=cascade_ratio,
            image_channels=image_channels,
            fine_topk=fine_topk,
            refine=refine,
        )

    def forward(self, x: torch.Tensor, inputs: DecoderInputs) -> DecoderOutputs:
        """Reads ``inputs.pc_range`` and, when the head samples images, the image features
        and their geometry."""
        out: DecoderOutputs = self.head(
            self.neck(self.encoder(x)), inputs.pc_range, inputs.image_features, inputs.geometry
        )
        return out

    def loss(
        self,
        outputs: DecoderOutputs,
        target: torch.Tensor,
        weights: torch.Tensor | None,
        terms: OccupancyTerms,
    ) -> list[dict[str, torch.Tensor]]:
        """As the authors': the occupancy terms on the coarse logits against the block-mode
        GT (class-weighted; also when there are no refined points) and on the refined fine
        points (unweighted)."""
        groups = []
        if terms.coarse or outputs.point_logits is None:
            coarse_target = block_mode_target(target, self.head.ratio)
            groups.append(terms(outputs.coarse, coarse_target, weights, "coarse_"))
        if outputs.point_logits is not None and outputs.point_index is not None:
            points = target[tuple(outputs.point_index.T)]
            groups.append(terms(outputs.point_logits.T[None], points[None], None))
        return groups
