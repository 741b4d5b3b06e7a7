"""The decoders' one contract: what a decoder reads beside the fused volume
(:class:`DecoderInputs`), what it predicts (:class:`DecoderOutputs`), and that it owns the
occupancy loss of its outputs (:class:`Decoder`), so the model composes any decoder
without knowing which it is."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch

from coocc.losses import OccupancyTerms


@dataclass(frozen=True)
class CameraGeometry:
    """What projecting a LiDAR-frame point into the B × N cameras needs: intrinsics and
    post_transform (B, N, 3, 3) (image pixels, integer = pixel centre), cam_to_lidar
    (B, N, 4, 4), and the network input size (H, W)."""

    intrinsics: torch.Tensor
    post_transform: torch.Tensor
    cam_to_lidar: torch.Tensor
    image_size: tuple[int, int]


@dataclass(frozen=True)
class DecoderInputs:
    """What a decoder may read beside the fused volume; each reads what it uses.

    refine_target: (B, X, Y, Z) GT labels in training (the light decoder also refines the
        coarse voxels holding GT occupancy), None in eval mode: the GT is not read.
    point_counts: (B, X, Y, Z) LiDAR points per GT voxel (the light decoder's
        ``point_evidence``), None when not asked for.
    pc_range: the volume's range (x0, y0, z0, x1, y1, z1), metres.
    image_features: (B, N, C, H/f, W/f) camera features; geometry: their calibration
        (the OpenOccupancy head samples them at its fine points). None without cameras.
    """

    pc_range: Sequence[float]
    refine_target: torch.Tensor | None = None
    point_counts: torch.Tensor | None = None
    image_features: torch.Tensor | None = None
    geometry: CameraGeometry | None = None


@dataclass(frozen=True)
class DecoderOutputs:
    """coarse (B, K, X', Y', Z') logits on the fused grid; logits (B, K, X, Y, Z) on the GT
    grid (X = X'·r); point_logits (P, K) of the fine voxels refined as points, at
    point_index (P, 4) = (b, x, y, z) GT-grid indices (None for a decoder without them,
    or without refinement)."""

    coarse: torch.Tensor
    logits: torch.Tensor
    point_logits: torch.Tensor | None = None
    point_index: torch.Tensor | None = None


class Decoder(Protocol):
    """A decoder: (B, C, X', Y', Z') fused volume → :class:`DecoderOutputs`, and the
    occupancy loss terms of those outputs."""

    def __call__(self, fused: torch.Tensor, inputs: DecoderInputs) -> DecoderOutputs: ...

    def loss(
        self,
        outputs: DecoderOutputs,
        target: torch.Tensor,
        weights: torch.Tensor | None,
        terms: OccupancyTerms,
    ) -> list[dict[str, torch.Tensor]]:
        """Groups of named loss terms against the (B, X, Y, Z) GT labels; ``weights`` the
        class weights (K,) or None."""
        ...
