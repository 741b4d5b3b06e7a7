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

from coocc import grids
from coocc.data.errors import DataFormatError
from coocc.data.formats.files import read_npy, read_records, save_npy_atomic
from coocc.labels import FREE, IGNORE


@dataclass(frozen=True)
class SparseLayout:
    """How one benchmark stores its ground truth."""

    name: str
    grid: tuple[int, int, int]
    voxel_size: float
    pc_range: tuple[float, float, float, float, float, float]
    zyx: bool  # columns stored as (z, y, x) instead of (x, y, z)
    num_classes: int = 16


SURROUNDOCC = SparseLayout(
    "SurroundOcc", grids.SURROUNDOCC.shape, grids.SURROUNDOCC.voxel_size,
    grids.SURROUNDOCC.pc_range, False,
)  # fmt: skip
NUSC_OCCUPANCY = SparseLayout(
    "nuScenes-Occupancy", grids.NUSC_OCCUPANCY.shape, grids.NUSC_OCCUPANCY.voxel_size,
    grids.NUSC_OCCUPANCY.pc_range, True,
)  # fmt: skip


def read_sparse(path: str | Path, layout: SparseLayout) -> np.ndarray:
    """A sparse GT file → dense (X, Y, Z) uint8 (0 free, 1..16 classes, 255 noise)."""
    p = Path(path)
    # At most one row of four int64 per voxel of the grid: the size is known before reading.
    rows = read_npy(p, "occupancy", "biuf", max_bytes=int(np.prod(layout.grid)) * 4 * 8)
    if rows.ndim != 2 or rows.shape[1] != 4:
        raise DataFormatError(p, "occupancy", f"expected (n, 4) numbers, got {rows.shape}")
    integral = np.issubdtype(rows.dtype, np.integer) or rows.dtype == np.bool_
    if not (integral or np.issubdtype(rows.dtype, np.floating)):
        raise DataFormatError(p, "occupancy", f"expected integer rows, got dtype {rows.dtype}")
    if np.issubdtype(rows.dtype, np.floating) and not (
        np.isfinite(rows).all() and np.array_equal(rows, np.round(rows))
    ):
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
    flat = np.ravel_multi_index(tuple(idx.T), layout.grid)
    # A voxel listed twice marks one cell twice: a bitmap over the grid counts the distinct
    # ones in linear time (np.unique hashes or sorts; seconds on a 0.2 m grid's file).
    seen = np.zeros(int(np.prod(layout.grid)), dtype=bool)
    seen[flat] = True
    distinct = int(np.count_nonzero(seen))
    if distinct != flat.size:
        raise DataFormatError(p, "voxel index", f"{flat.size - distinct} voxels are listed twice")
    dense = np.full(layout.grid, FREE, dtype=np.uint8)
    dense[idx[:, 0], idx[:, 1], idx[:, 2]] = np.where(label == 0, IGNORE, label).astype(np.uint8)
    return dense


def write_sparse(
    path: str | Path, dense: np.ndarray, layout: SparseLayout, dtype: type = np.int64
) -> None:
    """Dense (X, Y, Z) uint8 → the layout's sparse file (255 written as label 0), rows of
    ``dtype`` (int16 keeps a GT with large unknown regions small; readers take any int)."""
    if dense.shape != layout.grid:
        raise ValueError(f"argument 'dense': expected shape {layout.grid}, got {dense.shape}")
    bad = (dense > layout.num_classes) & (dense != IGNORE)
    if bad.any():
        raise ValueError(f"argument 'dense': labels above {layout.num_classes}")
    idx = np.argwhere(dense != FREE)
    label = dense[tuple(idx.T)].astype(np.int64)
    label[label == IGNORE] = 0
    cols = idx[:, [2, 1, 0]] if layout.zyx else idx
    save_npy_atomic(path, np.concatenate([cols, label[:, None]], axis=1).astype(dtype))


# Far above any automotive LiDAR sweep (a 128-beam sensor gives about 2.6 M points a
# second, nuScenes' 32 beams about 35 k a sweep), far below what would exhaust memory.
MAX_SCAN_POINTS = 4_000_000


def read_nuscenes_points(
    path: str | Path, width: int = 5, *, allow_empty: bool = False
) -> np.ndarray:
    """A nuScenes LiDAR ``.pcd.bin``: (N, 5) float32 x, y, z, intensity, ring.

    The format has no header, so a file of another layout whose size happens to fit (a
    float64 dump, another sensor's scan) is caught by sanity checks: finite coordinates
    within 1 km, intensity in [0, 255], ring ids whole numbers in [0, 255]. An empty scan
    is an error unless ``allow_empty``."""
    pts = read_records(path, "points", np.dtype("<f4"), width, MAX_SCAN_POINTS)
    check_scan(path, pts, allow_empty=allow_empty)
    if width >= 5:
        intensity, ring = pts[:, 3], pts[:, 4]
        if ((intensity < 0) | (intensity > 255)).any():
            raise DataFormatError(
                path, "points", "intensity outside [0, 255]: not a nuScenes float32 x 5 scan"
            )
        if ((ring < 0) | (ring > 255) | (ring != np.round(ring))).any():
            raise DataFormatError(
                path, "points", "ring ids are not whole numbers in [0, 255]: not a nuScenes "
                "float32 x 5 scan",
            )  # fmt: skip
    return pts


def check_scan(path: str | Path, pts: np.ndarray, *, allow_empty: bool = False) -> None:
    """Shared sanity of a LiDAR scan: not empty (unless allowed), finite, x/y/z in ±1 km."""
    if not len(pts) and not allow_empty:
        raise DataFormatError(path, "points", "empty scan (no points)")
    if not np.isfinite(pts).all():
        raise DataFormatError(path, "points", "contains NaN or infinite values")
    if len(pts) and float(np.abs(pts[:, :3]).max()) > 1000.0:
        raise DataFormatError(
            path, "points", "coordinates beyond 1 km: not a float32 scan of this layout"
        )
