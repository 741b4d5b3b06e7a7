"""Ray casting through a label volume: ``coocc.ops.raycast`` (synthetic sensors).

The volume is ``(X, Y, Z)`` uint8 labels over the grid of ``pc_range`` and
``voxel_size`` (docs/design.md §3 indexing); label 0 is empty, every other label is solid. Each
ray returns the first solid voxel it enters within ``max_distance`` (Amanatides–Woo
DDA in float64; ties between axes step the lowest axis first).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic

import numpy as np
import torch

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops._arrays import ArrayT
from coocc.ops._dispatch import dispatch
from coocc.ops.voxelize import grid_shape

FACE_NORMALS = np.array(
    [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=np.float32
)
"""(6, 3) outward normal of each face :func:`raycast` reports (:attr:`RayHits.face`)."""


@dataclass(frozen=True)
class RayHits(Generic[ArrayT]):
    """Result of :func:`raycast` for R rays.

    Attributes:
        distance: (R,) float32 metric distance along the ray to where it enters the hit
            voxel; +inf on a miss, 0 when the origin is inside a solid voxel.
        label: (R,) uint8 label of the hit voxel; 0 on a miss.
        voxel: (R, 3) int32 index (x, y, z) of the hit voxel; -1 on a miss.
        face: (R,) int8 face the ray entered through: 0 -x, 1 +x, 2 -y, 3 +y, 4 -z, 5 +z
            (the outward normal of the visible surface); -1 on a miss or from inside.
    """

    distance: ArrayT
    label: ArrayT
    voxel: ArrayT
    face: ArrayT

    @property
    def hit(self) -> ArrayT:
        """(R,) bool: which rays hit something."""
        return self.label > 0


def raycast(
    labels: ArrayT,
    origins: ArrayT,
    directions: ArrayT,
    *,
    voxel_size: Sequence[float] | float,
    pc_range: Sequence[float],
    max_distance: float = math.inf,
    engine: str = "auto",
) -> RayHits[ArrayT]:
    """Casts rays through a label volume.

    Args:
        labels: (X, Y, Z) uint8, X, Y, Z = ``grid_shape(voxel_size, pc_range)``.
        origins: (R, 3) float32 ray origins (LiDAR/ego frame, metres).
        directions: (R, 3) float32 ray directions (any non-zero length).
        voxel_size, pc_range: the grid of ``labels``.
        max_distance: hits farther than this along the ray are misses.
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    rays = _checked_rays(labels, origins, directions, voxel_size, pc_range, max_distance)
    return dispatch(
        RayHits,
        engine,
        {"labels": rays.labels, "origins": rays.origins, "directions": rays.directions},
        native=_native.raycast,
        twin=_raycast_torch,
        grid_origin=rays.grid_origin,
        voxel_size=rays.voxel_size,
        max_distance=rays.max_distance,
    )


@dataclass(frozen=True)
class _Rays(Generic[ArrayT]):
    """The checked arguments of the ray kernels."""

    labels: ArrayT
    origins: ArrayT
    directions: ArrayT
    grid_origin: tuple[float, float, float]
    voxel_size: tuple[float, ...]
    max_distance: float


def _checked_rays(
    labels: ArrayT,
    origins: ArrayT,
    directions: ArrayT,
    voxel_size: Sequence[float] | float,
    pc_range: Sequence[float],
    max_distance: float,
) -> _Rays[ArrayT]:
    vs = arr.check_floats("voxel_size", voxel_size, 3)
    shape = grid_shape(vs, pc_range)
    rng = arr.check_range("pc_range", pc_range)
    lab = arr.check_array("labels", labels, np.uint8, shape)
    o = arr.check_array("origins", origins, np.float32, (None, 3), finite=True)
    d = arr.check_array("directions", directions, np.float32, (o.shape[0], 3), finite=True)
    arr.same_kind("origins", "labels", o, lab)
    arr.same_kind("directions", "labels", d, lab)
    if isinstance(max_distance, bool) or not isinstance(max_distance, int | float):
        raise TypeError("argument 'max_distance': expected a number")
    if not max_distance > 0:
        raise arr.InvalidArgumentError(f"argument 'max_distance': must be > 0, got {max_distance}")
    zero = (d == 0).all(1)
    if bool(zero.any()):
        ray = int(zero.nonzero()[0][0])  # numpy: a tuple of index arrays; torch: (k, 1)
        raise arr.InvalidArgumentError(f"argument 'directions': ray {ray} has a zero direction")
    return _Rays(lab, o, d, (rng[0], rng[1], rng[2]), vs, float(max_distance))  # type: ignore[arg-type]


def _raycast_torch(
    labels: torch.Tensor,
    origins: torch.Tensor,
    directions: torch.Tensor,
    *,
    grid_origin: tuple[float, float, float],
    voxel_size: tuple[float, ...],
    max_distance: float,
) -> RayHits[torch.Tensor]:
    """The torch twin of :func:`raycast`: the same DDA, all rays stepping together (the
    active set shrinks as rays hit or leave), in the same float64 operation order."""
    lo = grid_origin
    dev = origins.device
    n = origins.shape[0]
    dims = torch.tensor(labels.shape, dtype=torch.int64, device=dev)
    lo_t = torch.tensor(lo, dtype=torch.float64, device=dev)
    vs = torch.tensor(voxel_size, dtype=torch.float64, device=dev)
    o = origins.to(torch.float64)
    d = directions.to(torch.float64)
    # Traverse with the direction as given, in units of its length (as the kernel does).
    norm = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    hi = lo_t + dims.to(torch.float64) * vs

    t_enter = torch.zeros(n, dtype=torch.float64, device=dev)
    t_exit = float(np.float32(max_distance)) / norm
    face = torch.full((n,), -1, dtype=torch.int64, device=dev)
    miss = torch.zeros(n, dtype=torch.bool, device=dev)
    for a in range(3):
        da, oa = d[:, a], o[:, a]
        flat = da == 0
        miss |= flat & ((oa < lo_t[a]) | (oa >= hi[a]))
        safe = torch.where(flat, torch.ones_like(da), da)
        t0, t1 = (lo_t[a] - oa) / safe, (hi[a] - oa) / safe
        near, far = torch.minimum(t0, t1), torch.maximum(t0, t1)
        update = ~flat & (near > t_enter)
        t_enter = torch.where(update, near, t_enter)
        face = torch.where(update, 2 * a + (da < 0).long(), face)
        t_exit = torch.where(flat, t_exit, torch.minimum(t_exit, far))
    miss |= t_enter > t_exit

    p = o + t_enter[:, None] * d
    idx = torch.floor((p - lo_t) / vs).long().clamp(min=torch.zeros_like(dims), max=dims - 1)
    pos = d > 0
    step = torch.where(pos, 1, torch.where(d < 0, -1, 0))
    boundary = lo_t + (idx + pos.long()).to(torch.float64) * vs
    safe_d = torch.where(d == 0, torch.ones_like(d), d)
    t_max = torch.where(d == 0, torch.inf, (boundary - o) / safe_d)
    t_delta = torch.where(d == 0, torch.inf, vs / safe_d.abs())

    out_t = torch.full((n,), math.inf, dtype=torch.float32, device=dev)
    out_label = torch.zeros(n, dtype=torch.uint8, device=dev)
    out_voxel = torch.full((n, 3), -1, dtype=torch.int32, device=dev)
    out_face = torch.full((n,), -1, dtype=torch.int8, device=dev)
    active = torch.nonzero(~miss).squeeze(1)
    t = t_enter[active]
    idx, step, t_max, t_delta = idx[active], step[active], t_max[active], t_delta[active]
    face, t_exit = face[active], t_exit[active]
    strides = torch.tensor(
        [labels.shape[1] * labels.shape[2], labels.shape[2], 1], dtype=torch.int64, device=dev
    )
    flat_labels = labels.reshape(-1)
    while active.numel():
        lab = flat_labels[(idx * strides).sum(dim=1)]
        hit = lab != 0
        if bool(hit.any()):
            rows = active[hit]
            out_t[rows] = (t[hit] * norm[rows]).to(torch.float32)
            out_label[rows] = lab[hit]
            out_voxel[rows] = idx[hit].to(torch.int32)
            out_face[rows] = face[hit].to(torch.int8)
        # Step across the nearest boundary (argmin takes the first, i.e. lowest, axis).
        axis = torch.argmin(t_max, dim=1)
        r = torch.arange(axis.shape[0], device=dev)
        t = t_max[r, axis]
        new_idx = idx.clone()
        new_idx[r, axis] += step[r, axis]
        inside = (new_idx[r, axis] >= 0) & (new_idx[r, axis] < dims[axis])
        keep = ~hit & (t <= t_exit) & inside
        t_max[r, axis] += t_delta[r, axis]
        face = 2 * axis + (step[r, axis] < 0).long()
        active, t, idx = active[keep], t[keep], new_idx[keep]
        step, t_max, t_delta, face, t_exit = (
            step[keep],
            t_max[keep],
            t_delta[keep],
            face[keep],
            t_exit[keep],
        )
    return RayHits(distance=out_t, label=out_label, voxel=out_voxel, face=out_face)


def traversed(
    labels: np.ndarray,
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    voxel_size: Sequence[float] | float,
    pc_range: Sequence[float],
    max_distance: float = math.inf,
) -> np.ndarray:
    """Which voxels rays observe (Occ3D's ray-traversal visibility): (X, Y, Z) bool, True
    for every voxel some ray passes through from its origin up to and including the first
    solid voxel it enters, within ``max_distance`` metres. Arguments as :func:`raycast`;
    numpy only (the synthetic generator's tool: it runs where the data is written)."""
    if not all(isinstance(a, np.ndarray) for a in (labels, origins, directions)):
        raise TypeError("arguments 'labels', 'origins', 'directions': expected numpy arrays")
    rays = _checked_rays(labels, origins, directions, voxel_size, pc_range, max_distance)
    seen = _native.raycast_traversed(
        np.asarray(rays.labels), rays.grid_origin, rays.voxel_size, np.asarray(rays.origins),
        np.asarray(rays.directions), rays.max_distance,
    )  # fmt: skip
    out: np.ndarray = seen.astype(bool)
    return out
