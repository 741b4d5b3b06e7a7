"""The per-ray Python ray marcher: the naive reference of ``raycast`` and RayIoU in the
tests, and RayIoU's peer in the benchmarks."""

from __future__ import annotations

import itertools
import math

import numpy as np


def first_hit_loop(volume, origin, direction, voxel_size, pc_range):
    """One ray's first non-free voxel by a sweep over every grid-plane crossing (not a DDA):
    between consecutive crossings the ray stays in one voxel, found from the midpoint.
    Returns (label, metres to where the ray leaves that voxel), or (0, inf) on a miss."""
    lo = [float(v) for v in pc_range[:3]]
    vs = [float(voxel_size)] * 3 if np.isscalar(voxel_size) else [float(v) for v in voxel_size]
    o = [float(v) for v in origin]
    d = [float(v) for v in direction]
    norm = math.sqrt(sum(v * v for v in d))
    d = [v / norm for v in d]
    shape = volume.shape
    crossings = [0.0]
    for a in range(3):
        if d[a] != 0:
            for i in range(shape[a] + 1):
                t = (lo[a] + i * vs[a] - o[a]) / d[a]
                if t > 0:
                    crossings.append(t)
    crossings.sort()
    for t0, t1 in itertools.pairwise(crossings):
        if t1 - t0 < 1e-12:
            continue
        mid = 0.5 * (t0 + t1)
        idx = [math.floor((o[a] + mid * d[a] - lo[a]) / vs[a]) for a in range(3)]
        if all(0 <= idx[a] < shape[a] for a in range(3)):
            label = int(volume[idx[0], idx[1], idx[2]])
            if label != 0:
                return label, t1
    return 0, math.inf
