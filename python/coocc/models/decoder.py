"""Occupancy decoder: a 3D encoder-decoder (residual blocks, two scales, FPN-style merge)
on the fused grid and an occupancy head with cascade refinement to the GT grid."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

from coocc.labels import IGNORE
from coocc.losses import OccupancyTerms, children_ce
from coocc.models.blocks import ResBlock3d
from coocc.models.decoding import DecoderInputs, DecoderOutputs


def upsample_nearest(x: torch.Tensor, ratio: int) -> torch.Tensor:
    """(B, C, X, Y, Z) → (B, C, X·r, Y·r, Z·r), every voxel copied into its r³ children
    (one copy, of the broadcast view)."""
    b, c, *dims = x.shape
    r = ratio
    spread = x[:, :, :, None, :, None, :, None].expand(b, c, dims[0], r, dims[1], r, dims[2], r)
    return spread.reshape(b, c, dims[0] * r, dims[1] * r, dims[2] * r)


class OccupancyDecoder(nn.Module):
    """Encoder-decoder on the fused grid, a coarse head there, and cascade refinement: the
    coarse voxels most likely occupied (and, in training, those holding GT occupancy) are
    split into their r³ children, each predicted from the trilinearly sampled features at
    its centre plus its offset; every other fine voxel keeps its parent's coarse logits.
    "Most likely occupied": a predicted occupancy above ``refine_threshold``. At most
    ``max_refine`` coarse voxels are refined per batch (None: all candidates).
    This keeps the GT-resolution work proportional to the occupied space (the 0.2 m grid
    has 10.5 M voxels). With ``point_evidence`` each child also reads log(1 + the LiDAR
    points inside it): the GT-resolution evidence that pooling into the fused grid loses
    (which half of a 1 m cell a wall is in), as OpenOccupancy's fine points read the LiDAR
    voxels. ``refine=False``: no refinement, the coarse logits trilinearly upsampled to the
    GT grid (as OpenOccupancy's head without its fine points: the authors' LiDAR-only
    model)."""

    def __init__(
        self,
        channels: int,
        num_classes: int,
        *,
        cascade_ratio: int,
        max_refine: int | None = 60_000,
        point_evidence: bool = False,
        refine: bool = True,
        refine_threshold: float = 0.5,
    ) -> None:
        super().__init__()
        self.refine_threshold = refine_threshold
        if point_evidence and not refine:
            raise ValueError("argument 'point_evidence': read by the refinement (refine=False)")
        self.cascade_ratio = cascade_ratio
        self.max_refine = max_refine
        self.point_evidence = point_evidence
        self.refines = refine
        self.stage1 = ResBlock3d(channels, channels)
        self.stage2 = ResBlock3d(channels, 2 * channels, stride=2)
        self.lateral = nn.Conv3d(2 * channels, channels, 1)
        self.merge = ResBlock3d(channels, channels)
        self.coarse_head = nn.Conv3d(channels, num_classes, 1)
        self.refine = nn.Sequential(
            nn.Linear(channels + num_classes + 3 + int(point_evidence), channels),
            nn.ReLU(inplace=True),
            nn.Linear(channels, num_classes),
        ) if refine else None  # fmt: skip

    def forward(self, x: torch.Tensor, inputs: DecoderInputs) -> DecoderOutputs:
        """(B, C, X', Y', Z') → ``coarse`` logits there and ``logits`` at the GT grid
        (X'·r, Y'·r, Z'·r); ``inputs.refine_target`` (B, X, Y, Z), when given, adds the
        coarse voxels holding GT occupancy to the refined set; ``inputs.point_counts`` (B,
        X, Y, Z), the LiDAR points per GT voxel, is required with ``point_evidence``."""
        target, point_counts = inputs.refine_target, inputs.point_counts
        if self.point_evidence and point_counts is None:
            raise ValueError("argument 'point_counts': required by point_evidence=True")
        s1 = self.stage1(x)
        s2 = self.stage2(s1)
        up = F.interpolate(
            self.lateral(s2), size=s1.shape[-3:], mode="trilinear", align_corners=False
        )
        feat = self.merge(s1 + up)
        coarse = self.coarse_head(feat)
        r = self.cascade_ratio
        b, k, cx, cy, cz = coarse.shape
        if self.refine is None:
            size = (cx * r, cy * r, cz * r)
            upsampled = F.interpolate(coarse, size=size, mode="trilinear", align_corners=False)
            return DecoderOutputs(coarse, upsampled)
        # Channels-last fine logits: the refined rows are written in place, and the losses
        # read (voxels, K) rows of the result without a transposing copy.
        last = coarse.permute(0, 2, 3, 4, 1)[:, :, None, :, None, :, None]
        fine = last.expand(b, cx, r, cy, r, cz, r, k).reshape(b, cx * r, cy * r, cz * r, k)
        score = 1.0 - coarse.detach().softmax(dim=1)[:, 0]  # (B, X', Y', Z') occupancy
        if target is not None:
            occupied = (target > 0) & (target != IGNORE)
            gt = occupied.view(b, cx, r, cy, r, cz, r).any(dim=6).any(dim=4).any(dim=2)
            score = score + 2.0 * gt.to(score.dtype)
        flat = score.flatten()
        candidates = int((flat > self.refine_threshold).sum())
        n = candidates if self.max_refine is None else min(self.max_refine, candidates)
        if n == 0:
            return DecoderOutputs(coarse, fine.permute(0, 4, 1, 2, 3))
        chosen = torch.topk(flat, n).indices
        bi = chosen // (cx * cy * cz)
        rem = chosen % (cx * cy * cz)
        ix, iy, iz = rem // (cy * cz), (rem // cz) % cy, rem % cz
        # Children (r³ per chosen voxel) and their fine-grid indices.
        o = torch.arange(r, device=x.device)
        ox, oy, oz = torch.meshgrid(o, o, o, indexing="ij")
        ch = torch.stack([ox, oy, oz], -1).reshape(-1, 3)  # (r³, 3)
        fx = ix[:, None] * r + ch[None, :, 0]
        fy = iy[:, None] * r + ch[None, :, 1]
        fz = iz[:, None] * r + ch[None, :, 2]
        # The trilinear sample at every fine voxel centre (border-clamped) is the
        # trilinear upsampling of the volume: one fixed-stencil pass for all batches, and
        # a backward without the scatter of a free-form grid_sample.
        at_centres = F.interpolate(
            feat, size=(cx * r, cy * r, cz * r), mode="trilinear", align_corners=False
        ).permute(0, 2, 3, 4, 1)
        bb = bi.repeat_interleave(r**3)
        per_child = at_centres[bb, fx.reshape(-1), fy.reshape(-1), fz.reshape(-1)]
        parent = coarse[bi, :, ix, iy, iz]  # (n, K)
        offset = (ch.to(x.dtype) + 0.5) / r - 0.5  # (r³, 3)
        parts = [per_child, parent.repeat_interleave(r**3, 0), offset.repeat(n, 1)]
        if self.point_evidence:
            assert point_counts is not None
            counts = point_counts[bb, fx.reshape(-1), fy.reshape(-1), fz.reshape(-1)]
            parts.append(torch.log1p(counts.to(x.dtype))[:, None])
        inp = torch.cat(parts, 1)
        logits_children = self.refine(inp)  # (n·r³, K)
        fine.index_put_((bb, fx.reshape(-1), fy.reshape(-1), fz.reshape(-1)), logits_children)
        return DecoderOutputs(coarse, fine.permute(0, 4, 1, 2, 3))

    def loss(
        self,
        outputs: DecoderOutputs,
        target: torch.Tensor,
        weights: torch.Tensor | None,
        terms: OccupancyTerms,
    ) -> list[dict[str, torch.Tensor]]:
        """The occupancy terms on the dense GT-grid logits and (``terms.coarse``) the
        coarse head's CE against the class distribution of each coarse voxel's children."""
        groups = [terms(outputs.logits, target, weights)]
        if terms.coarse:
            ce = children_ce(outputs.coarse, target, self.cascade_ratio, weights)
            groups.append({"loss_coarse": ce})
        return groups


@contextmanager
def refinement_gate(model: nn.Module, threshold: float) -> Iterator[None]:
    """Inside the block, every refining :class:`OccupancyDecoder` of ``model`` refines the
    coarse voxels predicted more than ``threshold`` occupied (its ``refine_threshold``);
    each is restored on leaving. An inference setting: the weights do not depend on it
    (training refines every GT-occupied coarse voxel whatever the gate). A ValueError when
    ``model`` has no refining decoder, or the threshold is outside (0, 1)."""
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"argument 'threshold': {threshold} is not in (0, 1)")
    decoders = [m for m in model.modules() if isinstance(m, OccupancyDecoder) and m.refines]
    if not decoders:
        raise ValueError("argument 'model': has no refining light decoder (no gate to set)")
    kept = [d.refine_threshold for d in decoders]
    try:
        for d in decoders:
            d.refine_threshold = threshold
        yield
    finally:
        for d, value in zip(decoders, kept, strict=True):
            d.refine_threshold = value
