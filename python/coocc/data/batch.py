"""The batch format every layer above the datasets speaks: :class:`Sample`, one item of a
dataset, and :class:`Batch`, ``B`` samples after :func:`collate`.

Frames (docs/design.md §3): points and poses are in the LiDAR (ego) frame, metres;
cameras are OpenCV (x right, y down, z forward). ``N`` cameras per sample, images
``H × W`` after augmentation, ``P`` LiDAR points of all sweeps.
"""

from __future__ import annotations

from typing import Any, TypedDict, cast

import torch


class Sample(TypedDict):
    """One dataset item (no batch axis). Fields as in :class:`Batch`, except that
    ``points`` holds this sample's points only and there is no ``points_batch``."""

    images: torch.Tensor
    images_raw: torch.Tensor
    intrinsics: torch.Tensor
    post_transform: torch.Tensor
    projection: torch.Tensor
    cam_to_lidar: torch.Tensor
    points: torch.Tensor
    depth: torch.Tensor
    occupancy: torch.Tensor
    meta: dict[str, Any]


class Batch(TypedDict):
    """``B`` samples, stacked (points concatenated)."""

    images: torch.Tensor
    """(B, N, 3, H, W) float32, ImageNet-normalised RGB (the network input)."""
    images_raw: torch.Tensor
    """(B, N, 3, H, W) float32 RGB in [0, 1] (targets of the colour loss)."""
    intrinsics: torch.Tensor
    """(B, N, 3, 3) float32 camera matrices K as calibrated (pixels)."""
    post_transform: torch.Tensor
    """(B, N, 3, 3) float32 image augmentation (resize, crop, flip) applied after K."""
    projection: torch.Tensor
    """(B, N, 3, 3) float32 ``post_transform · K``: the camera matrix of the augmented
    image."""
    cam_to_lidar: torch.Tensor
    """(B, N, 4, 4) float32 camera → LiDAR transforms (metres)."""
    points: torch.Tensor
    """(ΣP, 5) float32 x, y, z (LiDAR frame, m), intensity, time (s, <= 0) of every
    sweep, expressed in the key frame."""
    points_batch: torch.Tensor
    """(ΣP,) int64 sample index of each point."""
    depth: torch.Tensor
    """(B, N, H, W) float32 projected key-frame LiDAR depth (camera z, m); 0 where none."""
    occupancy: torch.Tensor
    """(B, X, Y, Z) uint8 ground truth: 0 free, 1..K classes, 255 ignore."""
    meta: list[dict[str, Any]]
    """Per sample: its identity (``token`` or ``sequence``/``frame``) and camera names."""


_STACKED = (
    "images",
    "images_raw",
    "intrinsics",
    "post_transform",
    "projection",
    "cam_to_lidar",
    "depth",
    "occupancy",
)


def collate(samples: list[Sample]) -> Batch:
    """Stacks the fixed-size fields; concatenates points with a ``points_batch`` index."""
    stacked = {
        key: torch.stack([cast(dict[str, torch.Tensor], s)[key] for s in samples])
        for key in _STACKED
    }
    return Batch(
        images=stacked["images"],
        images_raw=stacked["images_raw"],
        intrinsics=stacked["intrinsics"],
        post_transform=stacked["post_transform"],
        projection=stacked["projection"],
        cam_to_lidar=stacked["cam_to_lidar"],
        depth=stacked["depth"],
        occupancy=stacked["occupancy"],
        points=torch.cat([s["points"] for s in samples]),
        points_batch=torch.cat(
            [torch.full((len(s["points"]),), b, dtype=torch.int64) for b, s in enumerate(samples)]
        ),
        meta=[s["meta"] for s in samples],
    )


def to_device(batch: Batch, device: torch.device) -> Batch:
    """The batch with every tensor on ``device`` (``meta`` as it is)."""
    moved = {
        k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
        for k, v in batch.items()
    }
    return cast(Batch, moved)
