"""Inputs of the docs/design.md §5 benchmark cases, shared by the benchmarks and the tests.

Voxel coordinates are produced the way the pipeline produces them (``nonzero`` of an
occupancy volume, i.e. sorted), optionally shuffled; LiDAR points come in scan order
(sweep, azimuth, beam) like a real spinning sensor's, from a simple scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KnnCase:
    name: str
    grid: tuple[int, int, int]
    n_refs: int
    n_queries: int
    k: int = 2
    radius: float = 2.0


KNN_CASES = [
    KnnCase("100x100x8 grid, 60k cam / 15k lidar voxels", (100, 100, 8), 60_000, 15_000),
    KnnCase("512x512x40 grid, 2.1M cam / 200k lidar voxels", (512, 512, 40), 2_100_000, 200_000),
]


def voxel_coordinates(
    rng: np.random.Generator, grid: tuple[int, int, int], n: int, *, shuffled: bool = False
) -> np.ndarray:
    """(n, 3) float32 distinct voxel indices, in ``nonzero`` order unless shuffled."""
    cells = int(np.prod(grid))
    flat = np.sort(rng.choice(cells, size=n, replace=False))
    if shuffled:
        flat = rng.permutation(flat)
    return np.stack(np.unravel_index(flat, grid), axis=1).astype(np.float32)


def knn_inputs(case: KnnCase, seed: int = 0, *, shuffled: bool = False):
    rng = np.random.default_rng(seed)
    refs = voxel_coordinates(rng, case.grid, case.n_refs, shuffled=shuffled)
    queries = voxel_coordinates(rng, case.grid, case.n_queries, shuffled=shuffled)
    return queries, refs


def uniform_points(n_refs: int, n_queries: int, k_target: float, seed: int = 0):
    """Uniform float points in the unit cube and the radius holding ~k_target refs."""
    rng = np.random.default_rng(seed)
    refs = rng.random((n_refs, 3), dtype=np.float32)
    queries = rng.random((n_queries, 3), dtype=np.float32)
    radius = float((k_target / (n_refs * 4.0 / 3.0 * np.pi)) ** (1.0 / 3.0))
    return queries, refs, radius


def lidar_sweeps(
    n_points: int = 340_000,
    sweeps: int = 10,
    beams: int = 32,
    seed: int = 0,
) -> np.ndarray:
    """(n_points, 5) float32 [x, y, z, intensity, sweep time] from a spinning LiDAR.

    The scene: flat ground 1.8 m below the sensor and walls (buildings, vehicles) at
    azimuth-dependent ranges; the ego moves 0.5 m forward per sweep. Points are in
    scan order — sweep, azimuth, beam — as a real sensor delivers them.
    """
    rng = np.random.default_rng(seed)
    per_sweep = n_points // sweeps
    n_az = per_sweep // beams
    elev = np.deg2rad(np.linspace(10.0, -30.0, beams))
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)
    # Walls: a piecewise-constant range per azimuth sector, 6-45 m.
    sectors = rng.uniform(6.0, 45.0, 72)
    wall = sectors[((az + np.pi) / (2 * np.pi) * 72).astype(int) % 72]
    out = []
    for s in range(sweeps):
        a, e = np.meshgrid(az, elev, indexing="ij")  # (n_az, beams): azimuth-major
        ground = np.where(e < 0, 1.8 / np.maximum(np.tan(-e), 1e-6), np.inf)
        horizontal = np.minimum(ground * np.cos(e), wall[:, None])
        rng_noise = rng.normal(0.0, 0.02, a.shape)
        r = horizontal / np.cos(e) + rng_noise
        x = r * np.cos(e) * np.cos(a) - 0.5 * s
        y = r * np.cos(e) * np.sin(a)
        z = r * np.sin(e)
        pts = np.stack(
            [x, y, z, rng.random(a.shape), np.full(a.shape, -0.05 * s)], axis=-1
        ).reshape(-1, 5)
        out.append(pts)
    pts = np.concatenate(out)
    if len(pts) < n_points:
        pts = np.concatenate([pts, pts[: n_points - len(pts)]])
    return pts.astype(np.float32)


def random_points(
    n_points: int = 340_000,
    box: tuple[float, ...] = (-60.0, -60.0, -6.0, 60.0, 60.0, 4.0),
    seed: int = 0,
) -> np.ndarray:
    """(n_points, 5) float32 points drawn uniformly over ``box`` (larger than the
    benchmark's range, so some fall outside), with random intensity and sweep time: the
    worst case for locality, as no two consecutive points are near each other."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(box[:3]), np.array(box[3:])
    xyz = lo + (hi - lo) * rng.random((n_points, 3))
    extra = np.stack([rng.random(n_points), -0.05 * rng.integers(0, 10, n_points)], axis=1)
    return np.concatenate([xyz, extra], axis=1).astype(np.float32)


def azimuth_sorted(points: np.ndarray) -> np.ndarray:
    """``points`` in order of azimuth (stable), as a spinning sensor emits them."""
    order = np.argsort(np.arctan2(points[:, 1], points[:, 0]), kind="stable")
    return np.ascontiguousarray(points[order])


def nuscenes_like_rig(n_cams: int = 6):
    """(N, 3, 3) intrinsics and (N, 4, 4) cam_to_lidar of the nuScenes-like rig at
    1600×900 (docs/design.md §4): the synthetic sensors' rig, as arrays."""
    from coocc.synth.sensors import nuscenes_rig

    cams = nuscenes_rig(1.0)[:n_cams]
    return np.stack([c.intrinsics for c in cams]), np.stack([c.cam_to_lidar for c in cams])


def street_volume(seed: int = 0):
    """A (400, 400, 32) uint8 label volume at 0.25 m over [-50, 50]² × [-3, 5]: ground,
    and random boxes standing on it (buildings at the sides, vehicles on the road)."""
    rng = np.random.default_rng(seed)
    vs = 0.25
    pc_range = [-50.0, -50.0, -3.0, 50.0, 50.0, 5.0]
    labels = np.zeros((400, 400, 32), np.uint8)
    labels[:, :, :4] = 11  # ground up to z = -2 m
    for _ in range(300):
        x, y = rng.integers(0, 390, 2)
        sx, sy = rng.integers(4, 40, 2)
        h = rng.integers(6, 28)
        labels[x : x + sx, y : y + sy, 4 : 4 + h] = rng.integers(1, 17)
    labels[180:220, 180:220, 4:] = 0  # keep the sensor rig in the clear
    return labels, vs, pc_range


def occ3d_volume(seed: int = 0):
    """A (200, 200, 16) uint8 label volume on Occ3D-nuScenes' grid (0.4 m over
    [-40, 40]² × [-1, 5.4]): ground to z = 0.2 m and random boxes standing on it."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((200, 200, 16), np.uint8)
    labels[:, :, :3] = 11
    for _ in range(250):
        x, y = rng.integers(0, 195, 2)
        sx, sy = rng.integers(2, 20, 2)
        h = rng.integers(3, 14)
        labels[x : x + sx, y : y + sy, 3 : 3 + h] = rng.integers(1, 18)
    labels[80:120, 90:110, 3:] = 0  # the ego's street in the clear
    return labels, 0.4, [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]
