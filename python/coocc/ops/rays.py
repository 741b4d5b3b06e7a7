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
from typing import Generic

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops._arrays import ArrayT
from coocc.ops._dispatch import dispatch


@dataclass(frozen=True)
class RaySamples(Generic[ArrayT]):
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

    depths: ArrayT
    points: ArrayT
    deltas: ArrayT
    directions: ArrayT
    depth_to_distance: ArrayT
    origins: ArrayT
    valid: ArrayT | None
    grid: ArrayT | None


def ray_samples(
    intrinsics: ArrayT,
    cam_to_lidar: ArrayT,
    image_size: Sequence[int],
    *,
    downsample: int = 16,
    n_samples: int = 112,
    near: float = 2.0,
    far: float = 58.0,
    post_transform: ArrayT | None = None,
    pc_range: Sequence[float] | None = None,
    with_grid: bool = True,
    engine: str = "auto",
) -> RaySamples[ArrayT]:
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
        raise arr.InvalidArgumentError(f"argument 'image_size': expected (H, W), got {image_size}")
    hw = (
        arr.check_positive_int("image_size", image_size[0]),
        arr.check_positive_int("image_size", image_size[1]),
    )
    downsample = arr.check_positive_int("downsample", downsample)
    n_samples = arr.check_positive_int("n_samples", n_samples, minimum=2)
    near_f = arr.check_float("near", near)
    far_f = arr.check_float("far", far)
    if near_f < 0:
        raise arr.InvalidArgumentError(f"argument 'near': must be >= 0, got {near_f}")
    if far_f <= near_f:
        raise arr.InvalidArgumentError(f"argument 'far': must be > near ({near_f}), got {far_f}")
    rng = None if pc_range is None else arr.check_range("pc_range", pc_range)
    with_grid = with_grid and rng is not None
    if hw[0] < downsample or hw[1] < downsample:
        raise arr.InvalidArgumentError(
            f"argument 'image_size': {hw} is smaller than downsample {downsample}"
        )

    _check_projection(k, t, post)
    return dispatch(
        RaySamples,
        engine,
        {"intrinsics": k, "cam_to_lidar": t, "post_transform": post},
        native=_native.ray_samples,
        twin=_ray_samples_torch,
        image_size=hw,
        downsample=downsample,
        n_samples=n_samples,
        near=near_f,
        far=far_f,
        pc_range=rng,
        with_grid=with_grid,
    )


def _small_f64(x: arr.Array) -> npt.NDArray[np.float64]:
    """A few camera matrices as float64 numpy (copied off any device)."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy().astype(np.float64)
    return x.astype(np.float64)


def _check_projection(k: arr.Array, cam_to_lidar: arr.Array, post: arr.Array | None) -> None:
    """Both engines invert ``post · K`` per camera and need rigid-like 4×4 poses: a
    (numerically) singular projection — |det| <= 1e-12 · max|entry|³ — or a last pose
    row other than [0, 0, 0, 1] is an error naming the argument and the camera."""
    proj = _small_f64(k)
    if post is not None:
        proj = _small_f64(post) @ proj
    det = np.linalg.det(proj)
    scale = np.abs(proj).max(axis=(1, 2))
    singular = ~np.isfinite(det) | (np.abs(det) <= 1e-12 * scale**3)
    if singular.any():
        name = "post_transform" if post is not None else "intrinsics"
        cam = int(np.flatnonzero(singular)[0])
        raise arr.InvalidArgumentError(
            f"argument '{name}': camera {cam}: the pixel projection is singular"
        )
    bottom = _small_f64(cam_to_lidar)[:, 3, :]
    wrong = ~(bottom == np.array([0.0, 0.0, 0.0, 1.0])).all(axis=1)
    if wrong.any():
        cam = int(np.flatnonzero(wrong)[0])
        raise arr.InvalidArgumentError(
            f"argument 'cam_to_lidar': camera {cam}: last row must be [0, 0, 0, 1], "
            f"got {bottom[cam].tolist()}"
        )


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


def _sample_depths(near: float, far: float, n: int, device: torch.device) -> torch.Tensor:
    """``near + (far − near) · s / (n − 1)`` in float64, then float32 (as the kernel)."""
    near32, far32 = float(np.float32(near)), float(np.float32(far))
    s = torch.arange(n, dtype=torch.float64, device=device)
    return (near32 + (far32 - near32) * s / (n - 1)).to(torch.float32)


def _ray_samples_torch(
    intrinsics: torch.Tensor,
    cam_to_lidar: torch.Tensor,
    post_transform: torch.Tensor | None,
    *,
    image_size: tuple[int, int],
    downsample: int,
    n_samples: int,
    near: float,
    far: float,
    pc_range: tuple[float, ...] | None,
    with_grid: bool,
) -> RaySamples[torch.Tensor]:
    """The torch twin of :func:`ray_samples`, in the kernel's float64/float32 operation
    order, for tensors on any device."""
    dev = intrinsics.device
    f = downsample
    hd, wd = image_size[0] // f, image_size[1] // f
    proj = intrinsics.to(torch.float64)
    if post_transform is not None:
        proj = post_transform.to(torch.float64) @ proj
    pixel_to_cam = torch.linalg.inv(proj)  # (N, 3, 3)
    half = (f - 1) / 2.0
    v = torch.arange(hd, dtype=torch.float64, device=dev) * f + half
    u = torch.arange(wd, dtype=torch.float64, device=dev) * f + half
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (Hd, Wd, 3)
    dc = torch.einsum("nij,hwj->nhwi", pixel_to_cam, pix)
    dc = dc / dc[..., 2:3]
    rot = cam_to_lidar[:, :3, :3].to(torch.float64)
    dl = torch.einsum("nij,nhwj->nhwi", rot, dc)
    norm = torch.linalg.vector_norm(dl, dim=-1)
    d32 = dl.to(torch.float32)
    norm32 = norm.to(torch.float32)
    directions = (dl / norm[..., None]).to(torch.float32)
    trans = cam_to_lidar[:, :3, 3]  # float32
    depths = _sample_depths(near, far, n_samples, dev)
    steps = torch.empty_like(depths)
    steps[:-1] = depths[1:] - depths[:-1]
    steps[-1] = depths[-1] - depths[-2]
    points = (
        trans[:, None, None, None, :] + depths[None, None, None, :, None] * d32[:, :, :, None, :]
    )
    deltas = steps[None, None, None, :] * norm32[..., None]
    n = intrinsics.shape[0]
    origins = trans[:, None, None, :].expand(n, hd, wd, 3).contiguous()
    valid = grid = None
    if pc_range is not None:
        lo = torch.tensor(pc_range[:3], dtype=torch.float32, device=dev)
        hi = torch.tensor(pc_range[3:], dtype=torch.float32, device=dev)
        valid = ((points >= lo) & (points < hi)).all(dim=-1)
        if with_grid:
            sc = torch.tensor(
                [np.float32(2.0 / (pc_range[a + 3] - pc_range[a])) for a in range(3)],
                dtype=torch.float32,
                device=dev,
            )
            grid = ((points - lo) * sc - 1.0).flip(-1).contiguous()
    return RaySamples(
        depths=depths,
        points=points,
        deltas=deltas,
        directions=directions,
        depth_to_distance=norm32,
        origins=origins,
        valid=valid,
        grid=grid,
    )
