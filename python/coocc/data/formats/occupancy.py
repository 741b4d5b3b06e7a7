"""Sparse occupancy ground truth of the nuScenes benchmarks (docs/design.md §4).

- SurroundOcc: one ``.npy`` per key frame, int (n, 4) = [x, y, z, label], 0.5 m,
  range [-50, -50, -5, 50, 50, 3], grid 200×200×16.
- nuScenes-Occupancy (OpenOccupancy): ``scene_{token}/occupancy/{lidar_token}.npy``,
  (n, 4) = [z, y, x, label], 0.2 m, range [-51.2, -51.2, -5, 51.2, 51.2, 3], 512×512×40.

In both, label 0 in the file is noise → 255 (ignore); voxels not listed are free (0).
Dense volumes here are (X, Y, Z) uint8, the order of docs/design.md §3.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coocc.data.errors import DataFormatError
from coocc.data.formats._io import read_records, save_npy_atomic
from coocc.data.labels import FREE, IGNORE


@dataclass(frozen=True)
class SparseLayout:
    """How one benchmark stores its ground truth."""

    name: str
    grid: tuple[int, int, int]
    voxel_size: float
    pc_range: tuple[float, float, float, float, float, float]
    zyx: bool  # columns stored as (z, y, x) instead of (x, y, z)
    num_classes: int = 16


SURROUNDOCC = SparseLayout("SurroundOcc", (200, 200, 16), 0.5, (-50, -50, -5, 50, 50, 3), False)
NUSC_OCCUPANCY = SparseLayout(
    "nuScenes-Occupancy", (512, 512, 40), 0.2, (-51.2, -51.2, -5, 51.2, 51.2, 3), True
)


def read_sparse(path: str | Path, layout: SparseLayout) -> np.ndarray:
    """A sparse GT file → dense (X, Y, Z) uint8 (0 free, 1..16 classes, 255 noise)."""
    p = Path(path)
    if not p.is_file():
        raise DataFormatError(p, "occupancy", "file not found")
    try:
        rows = np.load(p, allow_pickle=False)
    except ValueError as e:
        raise DataFormatError(p, "occupancy", f"not a numpy array file ({e})") from None
    if rows.ndim != 2 or rows.shape[1] != 4 or not np.issubdtype(rows.dtype, np.number):
        raise DataFormatError(p, "occupancy", f"expected (n, 4) numbers, got {rows.shape}")
    if np.issubdtype(rows.dtype, np.floating) and not np.array_equal(rows, np.round(rows)):
        raise DataFormatError(p, "occupancy", "voxel indices and labels must be integers")
    rows = rows.astype(np.int64)
    idx = rows[:, [2, 1, 0]] if layout.zyx else rows[:, :3]
    label = rows[:, 3]
    grid = np.array(layout.grid)
    out_of_grid = ((idx < 0) | (idx >= grid)).any(axis=1)
    if out_of_grid.any():
        raise DataFormatError(
            p, "voxel index", f"{int(out_of_grid.sum())} rows outside the {layout.grid} grid"
        )
    bad = (label < 0) | (label > layout.num_classes)
    if bad.any():
        raise DataFormatError(
            p,
            "label",
            f"values {sorted(set(label[bad].tolist()))[:5]} outside 0..{layout.num_classes}",
        )
    dense = np.full(layout.grid, FREE, dtype=np.uint8)
    dense[idx[:, 0], idx[:, 1], idx[:, 2]] = np.where(label == 0, IGNORE, label).astype(np.uint8)
    return dense


def write_sparse(path: str | Path, dense: np.ndarray, layout: SparseLayout) -> None:
    """Dense (X, Y, Z) uint8 → the layout's sparse file (255 written as label 0)."""
    if dense.shape != layout.grid:
        raise ValueError(f"argument 'dense': expected shape {layout.grid}, got {dense.shape}")
    bad = (dense > layout.num_classes) & (dense != IGNORE)
    if bad.any():
        raise ValueError(f"argument 'dense': labels above {layout.num_classes}")
    idx = np.argwhere(dense != FREE)
    label = dense[tuple(idx.T)].astype(np.int64)
    label[label == IGNORE] = 0
    cols = idx[:, [2, 1, 0]] if layout.zyx else idx
    save_npy_atomic(path, np.concatenate([cols, label[:, None]], axis=1).astype(np.int64))


def read_nuscenes_points(path: str | Path, width: int = 5) -> np.ndarray:
    """A nuScenes LiDAR ``.pcd.bin``: (N, 5) float32 x, y, z, intensity, ring."""
    pts = read_records(path, "points", np.dtype("<f4"), width)
    if not np.isfinite(pts).all():
        raise DataFormatError(path, "points", "contains NaN or infinite values")
    return pts
