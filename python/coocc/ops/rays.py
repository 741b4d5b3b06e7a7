"""Ray-frustum sampling for volume rendering: ``coocc.ops.ray_samples``, and the one
``grid_sample`` helper that reads a (B, C, X, Y, Z) volume at those samples.

One ray per downsampled pixel ``(i, j)``; it covers full-resolution pixels
``[j·f, (j+1)·f)``, so its centre is ``u = j·f + (f−1)/2`` (integer pixel coordinates are
pixel centres, as in OpenCV). ``n_samples`` depths are uniform in camera z from ``near``
to ``far`` inclusive. Pixels map to camera rays through ``(post_transform · K)⁻¹``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops import torch_twins


@dataclass(frozen=True)
class RaySamples:
    """Result of :func:`ray_samples` for N cameras, Hd × Wd rays, S samples per ray.

    Attributes:
        depths: (S,) camera-z of the samples.
        points: (N, Hd, Wd, S, 3) sample points in the LiDAR frame.
        deltas: (N, Hd, Wd, S) metric distance along the ray to the next sample (the
            last sample repeats the previous spacing).
        directions: (N, Hd, Wd, 3) unit ray directions in the LiDAR frame.
        depth_to_distance: (N, Hd, Wd) metres along the ray per metre of camera depth.
        origins: (N, Hd, Wd, 3) ray origins (camera centres) in the LiDAR frame.
        valid: (N, Hd, Wd, S) bool, the sample lies in ``[lo, hi)`` of ``pc_range``.
        grid: (N, Hd, Wd, S, 3) coordinates for :func:`sample_volume` (``grid_sample``
            with ``align_corners=False`` on (B, C, X, Y, Z): last axis is (z, y, x)).
    """

    depths: Any
    points: Any
    deltas: Any
    directions: Any
    depth_to_distance: Any
    origins: Any
    valid: Any
    grid: Any


def ray_samples(
    intrinsics: arr.Array,
    cam_to_lidar: arr.Array,
    image_size: Sequence[int],
    *,
    downsample: int = 16,
    n_samples: int = 112,
    near: float = 2.0,
    far: float = 58.0,
    post_transform: arr.Array | None = None,
    pc_range: Sequence[float] | None = None,
    with_grid: bool = True,
    engine: str = "auto",
) -> RaySamples:
    """Samples points along pixel-centre rays of every camera.

    Args:
        intrinsics: (N, 3, 3) float32 camera matrices K (with resize/crop folded in).
        cam_to_lidar: (N, 4, 4) float32 camera → LiDAR transforms (OpenCV camera frame).
        image_size: (H, W) that K refers to.
        downsample: ray grid stride in pixels (paper: 16); gives Hd = H // f, Wd = W // f.
        n_samples: samples per ray, >= 2 (paper: 112).
        near, far: first and last sample depth (camera z, metres).
        post_transform: optional (N, 3, 3) image-augmentation transform applied after K.
        pc_range: volume range [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi] for ``valid`` and
            ``grid``; without it both are None.
        with_grid: compute ``grid`` (needs ``pc_range``).
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    k = arr.check_array("intrinsics", intrinsics, np.float32, (None, 3, 3), finite=True)
    t = arr.check_array("cam_to_lidar", cam_to_lidar, np.float32, (k.shape[0], 4, 4), finite=True)
    arr.same_kind("cam_to_lidar", "intrinsics", t, k)
    post = None
    if post_transform is not None:
        post = arr.check_array(
            "post_transform", post_transform, np.float32, (k.shape[0], 3, 3), finite=True
        )
        arr.same_kind("post_transform", "intrinsics", post, k)
    if len(image_size) != 2:
        raise ValueError(f"argument 'image_size': expected (H, W), got {image_size}")
    hw = (
        arr.check_positive_int("image_size", image_size[0]),
        arr.check_positive_int("image_size", image_size[1]),
    )
    downsample = arr.check_positive_int("downsample", downsample)
    n_samples = arr.check_positive_int("n_samples", n_samples, minimum=2)
    near_f = arr.check_float("near", near)
    far_f = arr.check_float("far", far)
    if near_f < 0:
        raise ValueError(f"argument 'near': must be >= 0, got {near_f}")
    if far_f <= near_f:
        raise ValueError(f"argument 'far': must be > near ({near_f}), got {far_f}")
    rng = None if pc_range is None else arr.check_range("pc_range", pc_range)
    with_grid = with_grid and rng is not None
    if hw[0] < downsample or hw[1] < downsample:
        raise ValueError(f"argument 'image_size': {hw} is smaller than downsample {downsample}")

    if arr.use_torch(engine, k, t):
        out = torch_twins.ray_samples(
            arr.to_torch(k),
            arr.to_torch(t),
            hw,
            downsample=downsample,
            n_samples=n_samples,
            near=near_f,
            far=far_f,
            post_transform=None if post is None else arr.to_torch(post),
            pc_range=rng,
            with_grid=with_grid,
        )
        return RaySamples(*(arr.from_torch_like(k, x) for x in out))

    res = _native.ray_samples(
        arr.to_numpy(k),
        arr.to_numpy(t),
        hw,
        downsample,
        n_samples,
        near_f,
        far_f,
        post_transform=None if post is None else arr.to_numpy(post),
        pc_range=rng,
        with_grid=with_grid,
    )
    return RaySamples(*(arr.like(k, x) for x in res))


def sample_volume(volume: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Trilinear lookup of a (B, C, X, Y, Z) volume at normalised sample coordinates.

    ``grid_sample`` on 5-D input reads the last grid axis as (W, H, D), which for this
    layout is (Z, Y, X): exactly the order :func:`ray_samples` writes. Outside the
    volume the value is 0.

    Args:
        volume: (B, C, X, Y, Z).
        grid: (B, ..., 3) coordinates in [-1, 1], last axis (z, y, x).

    Returns:
        (B, C, ...) interpolated features.
    """
    if volume.ndim != 5:
        raise ValueError(f"argument 'volume': expected (B, C, X, Y, Z), got {tuple(volume.shape)}")
    if grid.shape[0] != volume.shape[0] or grid.shape[-1] != 3:
        raise ValueError(
            f"argument 'grid': expected (B={volume.shape[0]}, ..., 3), got {tuple(grid.shape)}"
        )
    b = grid.shape[0]
    rest = grid.shape[1:-1]
    flat = grid.reshape(b, 1, 1, -1, 3).to(volume.dtype)
    out = F.grid_sample(volume, flat, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(b, volume.shape[1], *rest)
