"""Per-instance object boxes of a nusc-sim key frame, as nuScenes annotates its objects: a
box (centre, size, yaw) in the LiDAR frame, the class, and how many key-frame LiDAR points
and camera pixels fall on the instance (nuScenes' ``num_lidar_pts``; our pixel count stands
for its visibility level). Every object instance of the scene is listed, also those no
sensor reaches, so the audit can count the ones LiDAR misses."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coocc.data.errors import DataFormatError
from coocc.data.formats.files import read_npz, write_npz

MAX_BOXES = 65_535  # instance ids are uint16
_FIELDS = ("instance", "label", "centre", "size", "yaw", "lidar_points", "camera_pixels")


@dataclass(frozen=True)
class ObjectBoxes:
    """N object instances (LiDAR frame, metres; ``centre`` the base centre, ``size``
    length along ``yaw``, width, height)."""

    instance: np.ndarray  # (N,) int32 instance id (the panoptic file's instance % 1000)
    label: np.ndarray  # (N,) uint8 class
    centre: np.ndarray  # (N, 3) float32
    size: np.ndarray  # (N, 3) float32
    yaw: np.ndarray  # (N,) float32
    lidar_points: np.ndarray  # (N,) int32 key-frame returns on the instance
    camera_pixels: np.ndarray  # (N,) int32 pixels of all cameras that see the instance

    def __len__(self) -> int:
        return len(self.instance)


def write_boxes(path: str | Path, boxes: ObjectBoxes) -> None:
    write_npz(path, **{name: getattr(boxes, name) for name in _FIELDS})


def read_boxes(path: str | Path) -> ObjectBoxes:
    """A boxes file, each member checked for its kind and for one row per instance."""
    p = Path(path)
    kinds = {"instance": "i", "label": "u", "centre": "f", "size": "f", "yaw": "f",
             "lidar_points": "i", "camera_pixels": "i"}  # fmt: skip
    arrays = read_npz(p, "boxes", list(kinds.items()), MAX_BOXES * 12)
    missing = [name for name in _FIELDS if name not in arrays]
    if missing:
        raise DataFormatError(p, missing[0], "missing")
    n = len(arrays["instance"])
    for name in _FIELDS:
        shape = (n, 3) if name in ("centre", "size") else (n,)
        if arrays[name].shape != shape:
            raise DataFormatError(p, name, f"shape {arrays[name].shape}, expected {shape}")
    for name in ("centre", "size", "yaw"):
        if not np.isfinite(arrays[name]).all():
            raise DataFormatError(p, name, "not finite")
    return ObjectBoxes(**{name: arrays[name] for name in _FIELDS})
