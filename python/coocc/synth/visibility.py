"""Occ3D-style visibility masks of a synthetic GT volume, by ray casting (docs/design.md §4).

A free voxel is visible from a sensor when the segment from the sensor to its centre meets
no solid voxel; a solid voxel when a ray to one of the faces it turns to the sensor (a
point just inside that face's centre) reaches it first. (The centre alone would hide most
of the ground: a ray to the centre of a ground voxel at a grazing angle enters the surface
layer through the neighbouring voxel.)

``mask_camera``: visible from at least one camera whose image the centre projects into;
``mask_lidar``: visible from at least one sweep's LiDAR position within the LiDAR's
elevation range and maximum range. The volume is cast with every solid voxel (IGNORE
interiors too), so what lies behind a wall or inside a building is masked out.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from coocc.ops import raycast
from coocc.synth.sensors import Camera, Lidar


def _centres(shape: Sequence[int], voxel_size: float, pc_range: Sequence[float]) -> np.ndarray:
    axes = [pc_range[a] + (np.arange(shape[a]) + 0.5) * voxel_size for a in range(3)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack(grid, axis=-1).reshape(-1, 3)


def _first_hits(
    solid: np.ndarray,
    origin: np.ndarray,
    targets: np.ndarray,
    voxel_size: float,
    pc_range: Sequence[float],
) -> tuple[np.ndarray, np.ndarray]:
    """Flat id of the first solid voxel (−1: none) and its entry distance, per target."""
    d = (targets - origin).astype(np.float32)
    o = np.broadcast_to(origin.astype(np.float32), d.shape).copy()
    hits = raycast(solid, o, d, voxel_size=voxel_size, pc_range=pc_range)
    flat = np.ravel_multi_index(tuple(np.maximum(hits.voxel, 0).T), solid.shape)
    return np.where(hits.label > 0, flat, -1), hits.distance


def _unoccluded(
    solid: np.ndarray,
    origin: np.ndarray,
    centres: np.ndarray,
    voxels: np.ndarray,
    voxel_size: float,
    pc_range: Sequence[float],
) -> np.ndarray:
    """(M,) bool: which voxels (flat ids ``voxels``, centres ``centres``) the origin sees."""
    out = np.zeros(len(voxels), bool)
    if not len(voxels):
        return out
    is_solid = solid.reshape(-1)[voxels] > 0
    free = ~is_solid
    hit, distance = _first_hits(solid, origin, centres[free], voxel_size, pc_range)
    reach = np.linalg.norm(centres[free] - origin, axis=1)
    out[free] = (hit < 0) | (distance > reach)
    rows = np.nonzero(is_solid)[0]
    inset = 0.5 * voxel_size * 0.98
    for axis in range(3):
        offset = origin[axis] - centres[rows, axis]
        facing = rows[np.abs(offset) > 0.5 * voxel_size]  # the sensor is beyond this face
        if not len(facing):
            continue
        point = centres[facing].copy()
        point[:, axis] += np.sign(origin[axis] - point[:, axis]) * inset
        hit, _ = _first_hits(solid, origin, point, voxel_size, pc_range)
        out[facing] |= hit == voxels[facing]
    return out


def visibility_masks(
    volume: np.ndarray,
    voxel_size: float,
    pc_range: Sequence[float],
    lidar_origins: np.ndarray,
    lidar: Lidar,
    cameras: Sequence[Camera],
) -> tuple[np.ndarray, np.ndarray]:
    """(mask_lidar, mask_camera): (X, Y, Z) bool of the (X, Y, Z) uint8 ``volume`` (any
    non-zero label solid) over ``pc_range``; origins and cameras in the volume's frame."""
    solid = (volume > 0).astype(np.uint8)
    centres = _centres(volume.shape, voxel_size, pc_range)
    flat = np.arange(len(centres))
    lidar_mask = np.zeros(len(centres), bool)
    lo, hi = np.deg2rad(min(lidar.elevation_deg)), np.deg2rad(max(lidar.elevation_deg))
    for origin in np.asarray(lidar_origins, np.float64).reshape(-1, 3):
        rel = centres - origin
        dist = np.linalg.norm(rel, axis=1)
        elevation = np.arcsin(np.clip(rel[:, 2] / np.maximum(dist, 1e-9), -1, 1))
        seen = (dist <= lidar.max_range) & (elevation >= lo) & (elevation <= hi) & ~lidar_mask
        lidar_mask[seen] = _unoccluded(
            solid, origin, centres[seen], flat[seen], voxel_size, pc_range
        )
    camera_mask = np.zeros(len(centres), bool)
    for cam in cameras:
        pose = np.asarray(cam.cam_to_lidar, np.float64)
        in_cam = (centres - pose[:3, 3]) @ pose[:3, :3]  # lidar → camera frame
        z = in_cam[:, 2]
        uv = in_cam @ np.asarray(cam.intrinsics, np.float64).T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uv[:, 0] / z, uv[:, 1] / z
        h, w = cam.image_size
        seen = (z > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h) & ~camera_mask
        camera_mask[seen] = _unoccluded(
            solid, pose[:3, 3], centres[seen], flat[seen], voxel_size, pc_range
        )
    return lidar_mask.reshape(volume.shape), camera_mask.reshape(volume.shape)
