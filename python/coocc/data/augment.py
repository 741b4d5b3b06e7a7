"""Augmentations, consistent across modalities.

Image augmentation (resize, crop, horizontal flip, rotation) changes only the pixels; it is
returned as the 3×3 ``post_transform`` applied after K, so every projection stays
exact. BEV augmentation (flips of x and y) changes the 3D side together: points,
occupancy grid and every cam_to_lidar are flipped by the same matrix.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torchvision.transforms.v2 import functional as TF


@dataclass(frozen=True)
class ImageAug:
    """Resize by ``scale``, crop to ``out_size`` at ``offset``, optionally flip, then rotate
    by ``rotate_deg`` (counter-clockwise as seen, about the output's centre; BEVDet's
    order), the corners left black."""

    scale: float
    offset: tuple[int, int]  # (left, top) of the crop in the resized image
    out_size: tuple[int, int]  # (H, W)
    flip: bool = False
    rotate_deg: float = 0.0
    in_size: tuple[int, int] | None = None
    """(H0, W0) the original image's size; set, :meth:`apply` also takes that image
    decoded at 1/k of it (:meth:`decode_reduction`) and gives the same geometry."""

    def decode_reduction(self, in_size: tuple[int, int]) -> int:
        """The largest k in 8, 4, 2, 1 by which an (H0, W0) = ``in_size`` image can be
        decoded (JPEG's DCT scaling) before :meth:`apply`: both sides divisible by k, and
        the reduced image no smaller than the resize target, so it is only shrunk."""
        h0, w0 = in_size
        rh, rw = round(h0 * self.scale), round(w0 * self.scale)
        for k in (8, 4, 2):
            if h0 % k == 0 and w0 % k == 0 and h0 // k >= rh and w0 // k >= rw:
                return k
        return 1

    def matrix(self) -> np.ndarray:
        """(3, 3) pixel transform: resized-and-cropped (and flipped) ← original."""
        # Pixel centres: continuous coordinate c maps to (c + 0.5) * s - 0.5.
        s = self.scale
        m = np.array(
            [
                [s, 0, 0.5 * s - 0.5 - self.offset[0]],
                [0, s, 0.5 * s - 0.5 - self.offset[1]],
                [0, 0, 1.0],
            ]
        )
        if self.flip:
            w = self.out_size[1]
            m = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]]) @ m
        if self.rotate_deg:
            h, w = self.out_size
            cx, cy = (w - 1) / 2, (h - 1) / 2  # the centre, in pixel-centre coordinates
            a = np.deg2rad(self.rotate_deg)
            c, s_ = np.cos(a), np.sin(a)
            rot = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])  # y points down
            shift = np.array([[1.0, 0, cx], [0, 1, cy], [0, 0, 1]])
            m = shift @ rot @ np.linalg.inv(shift) @ m
        return m

    def apply(self, image: np.ndarray, nearest: bool = False, fast: bool = False) -> np.ndarray:
        """(H0, W0, 3) or (H0, W0) uint8 → (H, W, 3) or (H, W) uint8; ``nearest`` resamples
        without blending (class images); ``fast`` resizes an RGB image with torch's
        antialiased uint8 bilinear (vectorised; within one grey level of Pillow's). With
        ``in_size`` the image may be that size / k for a whole k (decoded reduced): pixel
        centres map as (c + 0.5) · k − 0.5, so the resize to the same target keeps
        :meth:`matrix` exact."""
        h0, w0 = self.in_size or image.shape[:2]
        size = (round(w0 * self.scale), round(h0 * self.scale))
        mode = Image.Resampling.NEAREST if nearest else Image.Resampling.BILINEAR
        left, top = self.offset
        h, w = self.out_size
        inside = left >= 0 and top >= 0 and left + w <= size[0] and top + h <= size[1]
        if (image.shape[1], image.shape[0]) == size and inside:
            out = image[top : top + h, left : left + w]  # no resize: the crop is a view
        elif fast and not nearest and image.ndim == 3 and inside:
            out = _resize_bilinear(image, (size[1], size[0]))[top : top + h, left : left + w]
        else:
            img = Image.fromarray(image)
            if img.size != size:
                img = img.resize(size, mode)
            out = np.asarray(img.crop((left, top, left + w, top + h)))
        out = out[:, ::-1].copy() if self.flip else out
        if self.rotate_deg:
            out = np.asarray(Image.fromarray(out).rotate(self.rotate_deg, resample=mode))
        return out

    def apply_tensor(self, image: torch.Tensor) -> torch.Tensor:
        """(3, H0, W0) uint8 on any device (or that size / k, as :meth:`apply` takes) →
        (3, H, W) float32 0..255 there, rounded: :meth:`apply`'s geometry in torch
        (antialiased bilinear resize, crop with black outside, flip, bilinear rotation),
        for images decoded where the network runs (``data.image_decode = "device"``)."""
        h0, w0 = self.in_size or tuple(image.shape[1:])
        rh, rw = round(h0 * self.scale), round(w0 * self.scale)
        x = image[None].float()
        if tuple(x.shape[2:]) != (rh, rw):
            x = F.interpolate(
                x, size=(rh, rw), mode="bilinear", antialias=True, align_corners=False
            )
        left, top = self.offset
        h, w = self.out_size
        out = x.new_zeros((1, x.shape[1], h, w))
        y0, y1, x0, x1 = max(0, top), min(rh, top + h), max(0, left), min(rw, left + w)
        if y1 > y0 and x1 > x0:
            out[..., y0 - top : y1 - top, x0 - left : x1 - left] = x[..., y0:y1, x0:x1]
        if self.flip:
            out = out.flip(-1)
        if self.rotate_deg:
            out = TF.rotate(out, self.rotate_deg, interpolation=TF.InterpolationMode.BILINEAR)
        return out[0].round_().clamp_(0, 255)


def _resize_bilinear(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H0, W0, C) uint8 → (H, W, C) uint8 = ``size``, antialiased bilinear with pixel
    centres mapped as Pillow maps them ((c + 0.5) · scale − 0.5)."""
    with warnings.catch_warnings():  # Pillow's arrays are read-only; this only reads
        warnings.filterwarnings("ignore", "The given NumPy array is not writable")
        x = torch.from_numpy(image).permute(2, 0, 1)[None]  # channels-last: the uint8 kernel
    y = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    return y[0].permute(1, 2, 0).numpy()


def sample_image_aug(
    rng: np.random.Generator | None,
    in_size: tuple[int, int],
    out_size: tuple[int, int],
    scale_jitter: float = 0.0,
    flip: bool = False,
    rotation_deg: float = 0.0,
) -> ImageAug:
    """Resize so the image covers ``out_size``, bottom-aligned crop (the road), with random
    scale jitter, horizontal crop offset, flip and a rotation uniform in ±``rotation_deg``
    when ``rng`` is given (the rotation drawn last, so runs without one keep their draws)."""
    h0, w0 = in_size
    h, w = out_size
    base = max(h / h0, w / w0)
    s = base * (1.0 + (rng.uniform(0, scale_jitter) if rng is not None else 0.0))
    rh, rw = round(h0 * s), round(w0 * s)
    left = int(rng.integers(0, rw - w + 1)) if rng is not None else (rw - w) // 2
    top = rh - h
    do_flip = bool(flip and rng is not None and rng.random() < 0.5)
    angle = (
        float(rng.uniform(-rotation_deg, rotation_deg)) if rng is not None and rotation_deg else 0.0
    )
    return ImageAug(s, (left, top), out_size, do_flip, angle, (h0, w0))


def bev_flip_matrix(flip_x: bool, flip_y: bool) -> np.ndarray:
    """(4, 4) LiDAR-frame flip."""
    m = np.eye(4)
    if flip_x:
        m[0, 0] = -1
    if flip_y:
        m[1, 1] = -1
    return m


def flip_bev(
    points: np.ndarray, occupancy: np.ndarray, cam_to_lidar: np.ndarray, flip_x: bool, flip_y: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flips points (N, ≥3), an (X, Y, Z) grid symmetric about the origin and (N, 4, 4)
    camera poses together."""
    m = bev_flip_matrix(flip_x, flip_y)
    pts = points.copy()
    pts[:, :3] = pts[:, :3] @ m[:3, :3].T
    occ = occupancy
    if flip_x:
        occ = occ[::-1]
    if flip_y:
        occ = occ[:, ::-1]
    poses = np.einsum("ij,njk->nik", m, cam_to_lidar.astype(np.float64)).astype(np.float32)
    return pts, np.ascontiguousarray(occ), poses
