"""Ray casting through a label volume: ``coocc.ops.raycast`` (synthetic sensors).

The volume is ``(X, Y, Z)`` uint8 labels over the grid of ``pc_range`` and
``voxel_size`` (DESIGN §3 indexing); label 0 is empty, every other label is solid. Each
ray returns the first solid voxel it enters within ``max_distance`` (Amanatides–Woo
DDA in float64; ties between axes step the lowest axis first).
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
from coocc.ops.voxelize import grid_shape


@dataclass(frozen=True)
class RayHits:
    """Result of :func:`raycast` for R rays.

    Attributes:
        distance: (R,) float32 metric distance along the ray to where it enters the hit
            voxel; +inf on a miss, 0 when the origin is inside a solid voxel.
        label: (R,) uint8 label of the hit voxel; 0 on a miss.
        voxel: (R, 3) int32 index (x, y, z) of the hit voxel; -1 on a miss.
        face: (R,) int8 face the ray entered through: 0 -x, 1 +x, 2 -y, 3 +y, 4 -z, 5 +z
            (the outward normal of the visible surface); -1 on a miss or from inside.
    """

    distance: Any
    label: Any
    voxel: Any
    face: Any

    @property
    def hit(self) -> Any:
        """(R,) bool: which rays hit something."""
        return self.label > 0


def raycast(
    labels: arr.Array,
    origins: arr.Array,
    directions: arr.Array,
    *,
    voxel_size: Sequence[float] | float,
    pc_range: Sequence[float],
    max_distance: float = math.inf,
    engine: str = "auto",
) -> RayHits:
    """Casts rays through a label volume.

    Args:
        labels: (X, Y, Z) uint8, X, Y, Z = ``grid_shape(voxel_size, pc_range)``.
        origins: (R, 3) float32 ray origins (LiDAR/ego frame, metres).
        directions: (R, 3) float32 ray directions (any non-zero length).
        voxel_size, pc_range: the grid of ``labels``.
        max_distance: hits farther than this along the ray are misses.
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    vs = arr.check_floats("voxel_size", voxel_size, 3)
    shape = grid_shape(vs, pc_range)
    rng = arr.check_range("pc_range", pc_range)
    lab = arr.check_array("labels", labels, np.uint8, shape)
    o = arr.check_array("origins", origins, np.float32, (None, 3))
    d = arr.check_array("directions", directions, np.float32, (o.shape[0], 3))
    arr.same_kind("origins", "labels", o, lab)
    arr.same_kind("directions", "labels", d, lab)
    if isinstance(max_distance, bool) or not isinstance(max_distance, int | float):
        raise TypeError("argument 'max_distance': expected a number")
    if not max_distance > 0:
        raise ValueError(f"argument 'max_distance': must be > 0, got {max_distance}")
    lo = (rng[0], rng[1], rng[2])

    if arr.use_torch(engine, lab, o, d):
        arr.check_array("origins", o, np.float32, (None, 3), finite=True)
        arr.check_array("directions", d, np.float32, (o.shape[0], 3), finite=True)
        out = torch_twins.raycast(
            arr.to_torch(lab), lo, vs, arr.to_torch(o), arr.to_torch(d), float(max_distance)
        )
        dist, label, voxel, face = (arr.from_torch_like(o, t) for t in out)
        return RayHits(dist, label, voxel, face)

    res = _native.raycast(
        arr.to_numpy(lab), lo, vs, arr.to_numpy(o), arr.to_numpy(d), float(max_distance)
    )
    dist, label, voxel, face = (arr.like(o, x) for x in res)
    return RayHits(dist, label, voxel, face)
