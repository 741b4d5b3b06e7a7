"""Pictures of samples and predictions: camera images with projected LiDAR depth, a
bird's-eye view of the occupancy in the paper's palette, and a 3D voxel view rendered by
ray casting the occupancy grid itself."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from coocc.data.batch import Sample
from coocc.data.geometry import project_points
from coocc.labels import IGNORE, NUSCENES_PALETTE
from coocc.ops import raycast
from coocc.ops.raycast import FACE_NORMALS

# The 3D view's light: from above, ahead and to the left, so the three visible faces of a
# voxel take three shades.
LIGHT = np.array([0.4, 0.3, 0.866], dtype=np.float32) / np.linalg.norm([0.4, 0.3, 0.866])

# A perceptual-ish depth ramp: near = red, far = blue.
_RAMP = np.array(
    [[255, 40, 40], [255, 200, 0], [60, 220, 60], [0, 180, 255], [80, 40, 255]], dtype=np.float64
)


def depth_colours(depth: np.ndarray, max_depth: float = 60.0) -> np.ndarray:
    """(N,) metres → (N, 3) uint8 along a red → blue ramp."""
    t = np.clip(depth / max_depth, 0, 1) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - i)[:, None]
    out: np.ndarray = ((1 - f) * _RAMP[i] + f * _RAMP[i + 1]).astype(np.uint8)
    return out


def overlay_points(
    image: np.ndarray,
    points: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_lidar: np.ndarray,
    post: np.ndarray | None = None,
) -> np.ndarray:
    """Draws the LiDAR points that project into the image, coloured by depth."""
    uv, z = project_points(points, intrinsics, cam_to_lidar, post)
    h, w = image.shape[:2]
    ok = (z > 0.5) & np.isfinite(uv).all(1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < h - 1)
    out = image.copy()
    order = np.argsort(-z[ok])  # far first, near on top
    u = np.round(uv[ok, 0][order]).astype(int)
    v = np.round(uv[ok, 1][order]).astype(int)
    col = depth_colours(z[ok][order])
    for du in (0, 1):
        for dv in (0, 1):
            out[np.minimum(v + dv, h - 1), np.minimum(u + du, w - 1)] = col
    return out


def bev(occupancy: np.ndarray, palette: np.ndarray = NUSCENES_PALETTE) -> np.ndarray:
    """(X, Y, Z) labels → (X, Y, 3) top-down colours (x up, y left, ego at the centre)."""
    solid = (occupancy > 0) & (occupancy != IGNORE)
    top = occupancy.shape[2] - 1 - np.argmax(solid[:, :, ::-1], axis=2)
    label = np.take_along_axis(occupancy, top[:, :, None], axis=2)[:, :, 0]
    label = np.where(solid.any(axis=2) & (label != IGNORE), label, 0)
    colours: np.ndarray = palette[np.minimum(label, len(palette) - 1)]
    colours[label == 0] = 30
    return colours[::-1, ::-1].copy()


def voxel_view(
    occupancy: np.ndarray,
    voxel_size: float,
    pc_range: Sequence[float],
    palette: np.ndarray = NUSCENES_PALETTE,
    size: tuple[int, int] = (300, 400),
) -> np.ndarray:
    """A 3D view of the voxels from behind and above the ego, rendered by ray casting."""
    labels = np.where(occupancy == IGNORE, 0, occupancy).astype(np.uint8)
    h, w = size
    extent = pc_range[3] - pc_range[0]
    eye = np.array([pc_range[0] - 0.15 * extent, 0.0, 0.45 * extent])
    target = np.array([0.25 * pc_range[3], 0.0, pc_range[2]])
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    f = 0.9 * w
    v, u = np.mgrid[0:h, 0:w]
    d = (
        fwd[None, None] * f
        + right[None, None] * (u - w / 2)[..., None]
        + down[None, None] * (v - h / 2)[..., None]
    )
    d = d.reshape(-1, 3).astype(np.float32)
    o = np.broadcast_to(eye.astype(np.float32), d.shape).copy()
    hits = raycast(labels, o, d, voxel_size=voxel_size, pc_range=pc_range)
    normal = FACE_NORMALS[np.clip(hits.face, 0, 5)]
    shade = 0.45 + 0.55 * np.clip(normal @ LIGHT, 0, 1)
    colour = palette[np.minimum(hits.label, len(palette) - 1)] * shade[:, None]
    colour[~hits.hit] = 245
    out: np.ndarray = colour.reshape(h, w, 3).astype(np.uint8)
    return out


def _gt_title(occupancy: np.ndarray) -> str:
    """The GT panels' title: "no GT" for the all-IGNORE volume of a sample without GT."""
    return "no GT" if bool((occupancy == IGNORE).all()) else "GT"


def _tile(images: list[np.ndarray], columns: int) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    w = max(i.shape[1] for i in images)
    rows = -(-len(images) // columns)
    out = np.full((rows * h, columns * w, 3), 255, np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, columns)
        out[r * h : r * h + img.shape[0], c * w : c * w + img.shape[1]] = img
    return out


def sample_figure(
    sample: Sample,
    voxel_size: float,
    pc_range: Sequence[float],
    palette: np.ndarray = NUSCENES_PALETTE,
) -> Image.Image:
    """One picture of a dataset sample (:class:`coocc.data.batch.Sample`)."""
    raw = (sample["images"].numpy().transpose(0, 2, 3, 1) * 255).astype(np.uint8)
    pts = sample["points"].numpy()
    key = pts[pts[:, 4] == 0]
    cams = [
        overlay_points(
            raw[c],
            key,
            sample["intrinsics"][c].numpy(),
            sample["cam_to_lidar"][c].numpy(),
            sample["post_transform"][c].numpy(),
        )
        for c in range(len(raw))
    ]
    top = _tile(cams, 3 if len(cams) > 1 else 1)
    occ = sample["occupancy"].numpy()
    b = np.asarray(Image.fromarray(bev(occ, palette)).resize((300, 300), Image.Resampling.NEAREST))
    view = voxel_view(occ, voxel_size, pc_range, palette, (300, 400))
    bottom = np.full((300, top.shape[1], 3), 255, np.uint8)
    bottom[:, :300] = b
    bottom[:, 310 : 310 + min(400, top.shape[1] - 310)] = view[:, : min(400, top.shape[1] - 310)]
    fig = Image.fromarray(np.concatenate([top, bottom], axis=0))
    draw = ImageDraw.Draw(fig)
    name = sample["meta"].get("token", sample["meta"].get("frame", ""))
    title = _gt_title(occ)
    draw.text((4, top.shape[0] + 4), f"{name}  BEV ({title})", fill=(255, 255, 255))
    draw.text((314, top.shape[0] + 4), f"3D voxels ({title})", fill=(0, 0, 0))
    return fig
