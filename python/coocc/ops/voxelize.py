"""LiDAR voxelization: ``coocc.ops.voxelize``.

Voxel ``(i, j, k)`` covers ``[lo + idx·vs, lo + (idx+1)·vs)`` per axis, computed as
``floor((p − lo) / vs)`` in float32 like the field's voxelizers; indices are ``(x, y, z)``.
Voxels come out sorted by ``(batch, x, y, z)``, points inside a voxel in input order,
so results do not depend on the number of threads. :class:`Voxelizer` is the reusable
form for one grid and one set of caps: the same results, without the per-call buffers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic

import numpy as np
import numpy.typing as npt
import torch

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops._arrays import ArrayT
from coocc.ops._dispatch import dispatch


@dataclass(frozen=True)
class Voxels(Generic[ArrayT]):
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

    point_voxel: ArrayT
    coords: ArrayT
    batch: ArrayT
    counts: ArrayT
    mean: ArrayT
    max: ArrayT | None
    voxels: ArrayT | None
    grid_shape: tuple[int, int, int]


def grid_shape(voxel_size: Sequence[float], pc_range: Sequence[float]) -> tuple[int, int, int]:
    """Voxels per axis of a range: ``round((hi - lo) / vs)`` (half away from zero)."""
    vs = arr.check_floats("voxel_size", voxel_size, 3)
    if any(v <= 0 for v in vs):
        raise arr.InvalidArgumentError(
            f"argument 'voxel_size': every entry must be > 0, got {list(vs)}"
        )
    r = arr.check_range("pc_range", pc_range)
    dims = tuple(math.floor((r[a + 3] - r[a]) / vs[a] + 0.5) for a in range(3))
    if any(d < 1 for d in dims):
        raise arr.InvalidArgumentError(
            f"argument 'voxel_size': larger than the range extent ({dims})"
        )
    if max(dims) > 2**24:
        raise arr.RequestTooLargeError(
            f"argument 'voxel_size': more than 2^24 voxels on an axis ({dims})"
        )
    if dims[0] * dims[1] * dims[2] >= 2**62:
        raise arr.RequestTooLargeError(
            f"argument 'voxel_size': a grid of {dims} voxels has more than 2^62 cells"
        )
    return (dims[0], dims[1], dims[2])


def voxelize(
    points: ArrayT,
    voxel_size: Sequence[float] | float,
    pc_range: Sequence[float],
    *,
    batch: ArrayT | None = None,
    max_points: int | None = None,
    max_voxels: int | None = None,
    with_max: bool = False,
    engine: str = "auto",
) -> Voxels[ArrayT]:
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
    grid_shape(vs, pc_range)
    rng = arr.check_range("pc_range", pc_range)
    pts, ids = _check_points(points, batch)
    if max_points is not None:
        max_points = arr.check_positive_int("max_points", max_points)
    if max_voxels is not None:
        max_voxels = arr.check_positive_int("max_voxels", max_voxels)
    return dispatch(
        Voxels,
        engine,
        {"points": pts, "batch": ids},
        native=_native.voxelize,
        twin=_voxelize_torch,
        voxel_size=vs,
        pc_range=rng,
        max_points=max_points,
        max_voxels=max_voxels,
        with_max=with_max,
    )


def _check_points(points: object, batch: object | None) -> tuple[arr.Array, arr.Array | None]:
    """The (N, F >= 3) float32 points and optional (N,) int64 batch ids, checked."""
    pts = arr.check_array("points", points, np.float32, (None, None), finite=True)
    if pts.shape[1] < 3:
        raise arr.InvalidArgumentError(
            f"argument 'points': need at least 3 columns (x, y, z), got {pts.shape}"
        )
    ids = None
    if batch is not None:
        ids = arr.check_batch_ids("batch", batch, pts.shape[0])
        arr.same_kind("batch", "points", ids, pts)
    return pts, ids


class Voxelizer:
    """:func:`voxelize` for one grid and one set of caps, keeping its buffers between
    calls (like spconv's ``PointToVoxel``): the native sort's scratch always, and the
    output arrays of an earlier call once nothing refers to them any more. Every call
    returns exactly what :func:`voxelize` returns for the same arguments, in arrays the
    caller owns; a result kept alive simply makes the next call use other buffers (two
    sets are kept, so a loop that holds the previous result while computing the next
    still reuses memory). One instance serves one thread at a time.

    Args:
        voxel_size: (3,) voxel edge per axis, or one number for cubes.
        pc_range: [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi].
        max_points: hard mode: keep the first ``max_points`` points of each voxel and
            return the padded (M, max_points, F) array.
        max_voxels: keep the ``max_voxels`` voxels whose first point comes earliest.
        with_max: also return the per-voxel maximum of each feature.
    """

    def __init__(
        self,
        voxel_size: Sequence[float] | float,
        pc_range: Sequence[float],
        *,
        max_points: int | None = None,
        max_voxels: int | None = None,
        with_max: bool = False,
    ) -> None:
        self.voxel_size = arr.check_floats("voxel_size", voxel_size, 3)
        self.grid_shape = grid_shape(self.voxel_size, pc_range)
        self.pc_range = arr.check_range("pc_range", pc_range)
        self.max_points = (
            None if max_points is None else arr.check_positive_int("max_points", max_points)
        )
        self.max_voxels = (
            None if max_voxels is None else arr.check_positive_int("max_voxels", max_voxels)
        )
        self.with_max = bool(with_max)
        self._native = _native.Voxelizer(
            self.voxel_size, self.pc_range, self.max_points, self.max_voxels, self.with_max
        )

    def __call__(
        self, points: ArrayT, *, batch: ArrayT | None = None, engine: str = "auto"
    ) -> Voxels[ArrayT]:
        """Voxelizes ``points`` (N, F) float32 (F >= 3, x, y, z first) with optional
        ``batch`` (N,) int64 ids >= 0; ``engine`` as in :func:`voxelize` (the torch twin,
        for tensors on another device, keeps no buffers)."""
        pts, ids = _check_points(points, batch)
        return dispatch(
            Voxels,
            engine,
            {"points": pts, "batch": ids},
            native=self._run_native,
            twin=_voxelize_torch,
            voxel_size=self.voxel_size,
            pc_range=self.pc_range,
            max_points=self.max_points,
            max_voxels=self.max_voxels,
            with_max=self.with_max,
        )

    def _run_native(
        self,
        points: npt.NDArray[np.float32],
        batch: npt.NDArray[np.int64] | None,
        **_params: object,
    ) -> _native.VoxelizeResult:
        # The grid and caps were fixed when the native voxelizer was made.
        return self._native(points, batch)

    def __repr__(self) -> str:
        return (
            f"Voxelizer(voxel_size={self.voxel_size}, pc_range={self.pc_range}, "
            f"max_points={self.max_points}, max_voxels={self.max_voxels}, "
            f"with_max={self.with_max})"
        )


def _voxelize_torch(
    points: torch.Tensor,
    batch: torch.Tensor | None,
    *,
    voxel_size: tuple[float, ...],
    pc_range: tuple[float, ...],
    max_points: int | None,
    max_voxels: int | None,
    with_max: bool,
) -> Voxels[torch.Tensor]:
    """The torch twin of :func:`voxelize`: one stable sort of the voxel keys, then
    segment reductions, for tensors on any device."""
    shape = grid_shape(voxel_size, pc_range)
    dev = points.device
    n, f = points.shape
    lo = torch.tensor(pc_range[:3], dtype=torch.float32, device=dev)
    vs = torch.tensor(voxel_size, dtype=torch.float32, device=dev)
    dims = torch.tensor(shape, dtype=torch.int64, device=dev)
    fidx = torch.floor((points[:, :3] - lo) / vs)
    inside = ((fidx >= 0) & (fidx < dims.to(torch.float32))).all(dim=1)
    idx = fidx.to(torch.int64)
    cells = int(np.prod(shape))
    b = batch if batch is not None else torch.zeros(n, dtype=torch.int64, device=dev)
    key = b * cells + (idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2]
    key = torch.where(inside, key, torch.full_like(key, -1))

    point_ids = torch.nonzero(inside).squeeze(1)
    sorted_keys, order = torch.sort(key[point_ids], stable=True)
    members = point_ids[order]  # kept points in (key, index) order
    uniq, counts_all = torch.unique_consecutive(sorted_keys, return_counts=True)
    m_all = uniq.shape[0]
    seg_start = torch.cumsum(counts_all, 0) - counts_all
    voxel_of_member = torch.repeat_interleave(torch.arange(m_all, device=dev), counts_all)
    rank = torch.arange(members.shape[0], device=dev) - seg_start[voxel_of_member]

    keep_voxel = torch.ones(m_all, dtype=torch.bool, device=dev)
    if max_voxels is not None and max_voxels < m_all:
        firsts = members[seg_start]
        threshold = torch.kthvalue(firsts, max_voxels).values
        keep_voxel = firsts <= threshold
    keep_member = keep_voxel[voxel_of_member]
    if max_points is not None:
        keep_member &= rank < max_points
    new_id = torch.cumsum(keep_voxel.to(torch.int64), 0) - 1
    m = int(keep_voxel.sum())

    kept = members[keep_member]
    kept_voxel = new_id[voxel_of_member[keep_member]]
    kept_rank = rank[keep_member]
    point_voxel = torch.full((n,), -1, dtype=torch.int64, device=dev)
    point_voxel[kept] = kept_voxel

    vkey = uniq[keep_voxel]
    cell = vkey % cells
    coords = torch.stack(
        [
            cell // (shape[1] * shape[2]),
            (cell // shape[2]) % shape[1],
            cell % shape[2],
        ],
        dim=1,
    ).to(torch.int32)
    batch_out = (vkey // cells).to(torch.int32)
    counts = torch.bincount(kept_voxel, minlength=m).to(torch.int32)
    feats = points[kept]
    sums = torch.zeros((m, f), dtype=torch.float64, device=dev)
    sums.index_add_(0, kept_voxel, feats.to(torch.float64))
    mean = (sums / counts.clamp(min=1).to(torch.float64)[:, None]).to(torch.float32)
    vmax = None
    if with_max:
        vmax = torch.full((m, f), -math.inf, dtype=torch.float32, device=dev)
        vmax.scatter_reduce_(
            0, kept_voxel[:, None].expand(-1, f), feats, reduce="amax", include_self=True
        )
    padded = None
    if max_points is not None:
        padded = torch.zeros((m, max_points, f), dtype=torch.float32, device=dev)
        padded[kept_voxel, kept_rank] = feats
    return Voxels(
        point_voxel=point_voxel,
        coords=coords,
        batch=batch_out,
        counts=counts,
        mean=mean,
        max=vmax,
        voxels=padded,
        grid_shape=shape,
    )
