"""Projections shared by the datasets: LiDAR points into cameras, depth maps."""

from __future__ import annotations

import numpy as np


def project_points(
    points: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_lidar: np.ndarray,
    post_transform: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) LiDAR-frame points → (N, 2) pixel coordinates and (N,) camera depth (z).

    Pixels follow OpenCV (integer = pixel centre); ``post_transform`` is the 3×3 image
    augmentation applied after K.
    """
    lidar_to_cam = np.linalg.inv(cam_to_lidar.astype(np.float64))
    cam = points[:, :3].astype(np.float64) @ lidar_to_cam[:3, :3].T + lidar_to_cam[:3, 3]
    proj = intrinsics.astype(np.float64)
    if post_transform is not None:
        proj = post_transform.astype(np.float64) @ proj
    uvw = cam @ proj.T
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def depth_pixels(
    points: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_lidar: np.ndarray,
    image_size: tuple[int, int],
    post_transform: np.ndarray | None = None,
    min_depth: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """The pixels LiDAR points reach: (M,) int64 flat indices ``v·W + u`` in ascending
    order, each once, and (M,) float64 the camera z of the nearest point there."""
    h, w = image_size
    uv, z = project_points(points, intrinsics, cam_to_lidar, post_transform)
    front = z > min_depth
    uv = np.where(front[:, None], uv, -1.0)  # behind the camera: no pixel (and no NaN)
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat, zs = v[ok] * w + u[ok], z[ok]
    # Sorted by pixel, nearest first: the first of each pixel's run is its depth.
    order = np.lexsort((zs, flat))
    flat, zs = flat[order], zs[order]
    first = np.ones(len(flat), bool)
    first[1:] = flat[1:] != flat[:-1]
    return flat[first], zs[first]


def depth_map(
    points: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_lidar: np.ndarray,
    image_size: tuple[int, int],
    post_transform: np.ndarray | None = None,
    min_depth: float = 0.1,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """(H, W) float32 camera-z depth of the nearest LiDAR point per pixel, 0 where none
    (written into ``out``, a C-contiguous (H, W) float32 array, when given)."""
    h, w = image_size
    depth = np.empty((h, w), np.float32) if out is None else out
    if depth.shape != (h, w) or depth.dtype != np.float32 or not depth.flags.c_contiguous:
        raise ValueError(
            f"argument 'out': a C-contiguous ({h}, {w}) float32 array, got "
            f"{depth.shape} {depth.dtype}"
        )
    flat, z = depth_pixels(points, intrinsics, cam_to_lidar, image_size, post_transform, min_depth)
    depth.fill(0.0)
    depth.reshape(-1)[flat] = z
    return depth


def perturb_pose(
    cam_to_lidar: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_cm: float
) -> np.ndarray:
    """A camera pose with a random rotation (axis uniform, angle ~ N(0, rot_deg)) and a
    translation offset ~ N(0, trans_cm) per axis."""
    out = cam_to_lidar.astype(np.float64).copy()
    if rot_deg > 0:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(rng.normal(0.0, rot_deg))
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
        out[:3, :3] = rot @ out[:3, :3]
    if trans_cm > 0:
        out[:3, 3] += rng.normal(0.0, trans_cm / 100.0, 3)
    return out.astype(np.float32)
