"""LiDAR voxelization: ``coocc.ops.voxelize``.

Voxel ``(i, j, k)`` covers ``[lo + idx·vs, lo + (idx+1)·vs)`` per axis, computed as
``floor((p − lo) / vs)`` in float32 like the field's voxelizers; indices are ``(x, y, z)``.
Voxels come out sorted by ``(batch, x, y, z)``, points inside a voxel in input order,
so results do not depend on the number of threads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops import torch_twins


@dataclass(frozen=True)
class Voxels:
    """Result of :func:`voxelize` (numpy arrays or tensors, like the input).

    Attributes:
        point_voxel: (N,) int64 voxel row of each point; -1 outside the range or dropped.
        coords: (M, 3) int32 voxel indices (x, y, z).
        batch: (M,) int32 batch id of each voxel.
        counts: (M,) int32 number of (kept) points per voxel.
        mean: (M, F) float32 mean feature of the kept points.
        max: (M, F) float32 maximum feature, when ``with_max``.
        voxels: (M, max_points, F) float32 zero-padded points, in hard mode.
        grid_shape: (X, Y, Z) voxels per axis, ``round((hi - lo) / voxel_size)``.
    """

    point_voxel: Any
    coords: Any
    batch: Any
    counts: Any
    mean: Any
    max: Any
    voxels: Any
    grid_shape: tuple[int, int, int]


def grid_shape(voxel_size: Sequence[float], pc_range: Sequence[float]) -> tuple[int, int, int]:
    """Voxels per axis of a range: ``round((hi - lo) / vs)`` (half away from zero)."""
    vs = arr.check_floats("voxel_size", voxel_size, 3)
    if any(v <= 0 for v in vs):
        raise ValueError(f"argument 'voxel_size': every entry must be > 0, got {list(vs)}")
    r = arr.check_range("pc_range", pc_range)
    dims = tuple(math.floor((r[a + 3] - r[a]) / vs[a] + 0.5) for a in range(3))
    if any(d < 1 for d in dims):
        raise ValueError(f"argument 'voxel_size': larger than the range extent ({dims})")
    if max(dims) > 2**24:
        raise ValueError(f"argument 'voxel_size': more than 2^24 voxels on an axis ({dims})")
    if dims[0] * dims[1] * dims[2] >= 2**62:
        raise ValueError(f"argument 'voxel_size': a grid of {dims} voxels has more than 2^62 cells")
    return (dims[0], dims[1], dims[2])


def voxelize(
    points: arr.Array,
    voxel_size: Sequence[float] | float,
    pc_range: Sequence[float],
    *,
    batch: arr.Array | None = None,
    max_points: int | None = None,
    max_voxels: int | None = None,
    with_max: bool = False,
    engine: str = "auto",
) -> Voxels:
    """Groups points into the voxels of a regular grid.

    Args:
        points: (N, F) float32, F >= 3, columns x, y, z first (LiDAR frame, metres).
        voxel_size: (3,) voxel edge per axis, or one number for cubes.
        pc_range: [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi].
        batch: (N,) int64 batch id per point (>= 0); voxels never mix batch elements.
        max_points: hard mode: keep the first ``max_points`` points of each voxel and
            return the padded (M, max_points, F) array (the field's HardSimpleVFE input).
        max_voxels: keep the ``max_voxels`` voxels whose first point comes earliest.
        with_max: also return the per-voxel maximum of each feature.
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".

    Returns:
        :class:`Voxels`, numpy arrays for numpy input and tensors for tensor input.
    """
    vs = arr.check_floats("voxel_size", voxel_size, 3)
    shape = grid_shape(vs, pc_range)
    rng = arr.check_range("pc_range", pc_range)
    pts = arr.check_array("points", points, np.float32, (None, None))
    if pts.shape[1] < 3:
        raise ValueError(f"argument 'points': need at least 3 columns (x, y, z), got {pts.shape}")
    ids = None
    if batch is not None:
        ids = arr.check_batch_ids("batch", batch, pts.shape[0])
        arr.same_kind("batch", "points", ids, pts)
    if max_points is not None:
        max_points = arr.check_positive_int("max_points", max_points)
    if max_voxels is not None:
        max_voxels = arr.check_positive_int("max_voxels", max_voxels)

    if arr.use_torch(engine, pts):
        arr.check_array("points", pts, np.float32, (None, None), finite=True)
        out = torch_twins.voxelize(
            arr.to_torch(pts),
            vs,
            rng,
            shape,
            batch=None if ids is None else arr.to_torch(ids),
            max_points=max_points,
            max_voxels=max_voxels,
            with_max=with_max,
        )
        pv, coords, b, counts, mean, vmax, padded = (arr.from_torch_like(pts, t) for t in out)
        return Voxels(pv, coords, b, counts, mean, vmax, padded, grid_shape=shape)

    res = _native.voxelize(
        arr.to_numpy(pts),
        vs,
        rng,
        batch=None if ids is None else arr.to_numpy(ids),
        max_points=max_points,
        max_voxels=max_voxels,
        with_max=with_max,
    )
    pv, coords, b, counts, mean, vmax, padded = (arr.like(pts, r) for r in res)
    return Voxels(pv, coords, b, counts, mean, vmax, padded, grid_shape=shape)
