"""Pictures that show where a prediction is wrong (``coocc viz prediction``, each frame of
``coocc viz video``): bird's-eye views of the GT, the prediction (masked as the metric
masks it) and the errors, a class legend, and every camera with the predicted volume as
that camera sees it, named. Built from :class:`coocc.scene_frames.SceneFrame`."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from coocc.labels import IGNORE
from coocc.scene_frames import ERROR_COLOURS, SceneFrame
from coocc.viz import bev, depth_colours, voxel_view

PANEL = 300  # pixels of a bird's-eye panel's side
OVERLAY_ALPHA = 0.45  # weight of the predicted classes over the camera image
_BACKGROUND = 30  # grey of a free bird's-eye column
_TEXT = (255, 255, 255)


def masked_prediction(frame: SceneFrame) -> np.ndarray | None:
    """The prediction as the metric sees it: IGNORE wherever the GT is (unobserved
    voxels, Occ3D's outside-camera voxels), so a picture draws both volumes alike."""
    if frame.prediction is None:
        return None
    if frame.gt is None:
        return frame.prediction
    return np.where(frame.gt == IGNORE, IGNORE, frame.prediction).astype(np.uint8)


def error_bev(frame: SceneFrame) -> np.ndarray | None:
    """(X, Y, 3) top-down error map (oriented as :func:`coocc.viz.bev`): per column the
    kind of its highest wrong voxel (:data:`ERROR_COLOURS`), grey where none."""
    errors = frame.errors
    if errors is None:
        return None
    kinds = np.zeros(errors.wrong_class.shape, np.uint8)
    for k, name in enumerate(ERROR_COLOURS, 1):
        kinds[getattr(errors, name)] = k
    palette = np.array([[0, 0, 0], *ERROR_COLOURS.values()], np.uint8)
    return bev(kinds, palette)


def _panel(rgb: np.ndarray, title: str) -> np.ndarray:
    image = Image.fromarray(rgb).resize((PANEL, PANEL), Image.Resampling.NEAREST)
    ImageDraw.Draw(image).text((4, 4), title, fill=_TEXT)
    return np.asarray(image)


def legend(frame: SceneFrame, height: int) -> np.ndarray:
    """A column naming every class by its colour, then the error kinds."""
    entries = [(name, tuple(frame.palette[i + 1])) for i, name in enumerate(frame.classes)]
    entries += [(k.replace("_", " "), c) for k, c in ERROR_COLOURS.items()]
    step = max(10, min(16, height // max(len(entries), 1)))
    image = Image.new("RGB", (170, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    for k, (name, colour) in enumerate(entries):
        y = 4 + k * step
        draw.rectangle((4, y, 4 + step - 3, y + step - 3), fill=tuple(int(c) for c in colour))
        draw.text((8 + step, y), name, fill=(0, 0, 0))
    return np.asarray(image)


def camera_overlays(frame: SceneFrame, labels: np.ndarray | None) -> list[np.ndarray]:
    """Each camera's image, with ``labels`` as that camera sees them blended over it, and
    its name."""
    out = []
    for cam in frame.cameras:
        image = cam.image.astype(np.float32)
        if labels is not None:
            seen = cam.first_labels(labels, frame.grid)
            hit = seen > 0
            colour = frame.palette[np.minimum(seen, len(frame.palette) - 1)].astype(np.float32)
            image[hit] = (1 - OVERLAY_ALPHA) * image[hit] + OVERLAY_ALPHA * colour[hit]
        tile = Image.fromarray(image.round().astype(np.uint8))
        ImageDraw.Draw(tile).text((4, 4), cam.name, fill=_TEXT)
        out.append(np.asarray(tile))
    return out


def tile(images: list[np.ndarray], columns: int, width: int) -> np.ndarray:
    """``images`` in rows of ``columns``, each scaled to ``width // columns`` wide, on a
    canvas exactly ``width`` wide."""
    w = width // columns
    scaled = [
        np.asarray(Image.fromarray(i).resize((w, max(1, round(i.shape[0] * w / i.shape[1])))))
        for i in images
    ]
    h = max(s.shape[0] for s in scaled)
    rows = -(-len(scaled) // columns)
    out = np.full((rows * h, width, 3), 255, np.uint8)
    for k, s in enumerate(scaled):
        r, c = divmod(k, columns)
        out[r * h : r * h + s.shape[0], c * w : c * w + s.shape[1]] = s
    return out


def depth_bar(width: int, max_depth: float = 60.0) -> np.ndarray:
    """A horizontal colour bar of the depth ramp, 0 to ``max_depth`` metres, labelled."""
    ramp = depth_colours(np.linspace(0, max_depth, width))
    image = Image.fromarray(np.repeat(ramp[None], 14, axis=0).astype(np.uint8))
    canvas = Image.new("RGB", (width, 28), (255, 255, 255))
    canvas.paste(image, (0, 0))
    draw = ImageDraw.Draw(canvas)
    for metres in range(0, int(max_depth) + 1, 10):
        x = min(width - 24, int(metres / max_depth * (width - 1)))
        draw.text((x, 15), f"{metres} m", fill=(0, 0, 0))
    return np.asarray(canvas)


def frame_picture(frame: SceneFrame, columns: int = 3) -> Image.Image:
    """GT | prediction | errors from above with the legend, over the cameras with the
    prediction as each sees it. Without GT or prediction, their panels say so."""
    shown = masked_prediction(frame)
    blank = np.full((PANEL, PANEL, 3), _BACKGROUND, np.uint8)
    panels = [
        _panel(bev(frame.gt, frame.palette), "GT") if frame.gt is not None
        else _panel(blank, "no GT"),
        _panel(bev(shown, frame.palette), "prediction") if shown is not None
        else _panel(blank, "no prediction"),
    ]  # fmt: skip
    errors = error_bev(frame)
    if errors is not None:
        panels.append(_panel(errors, "errors"))
    top = np.concatenate([*panels, legend(frame, PANEL)], axis=1)
    rows = [top]
    if frame.cameras:
        rows.append(tile(camera_overlays(frame, shown), columns, top.shape[1]))
    picture = Image.fromarray(np.concatenate(rows, axis=0))
    scores = frame.scores()
    if scores is not None:
        text = f"{frame.name}  IoU {100 * scores[0]:.1f}  mIoU {100 * scores[1]:.1f}"
        ImageDraw.Draw(picture).text((4, PANEL - 14), text, fill=_TEXT)
    return picture


def prediction_picture(
    frame: SceneFrame,
    lidar_depth: np.ndarray,
    render_colour: np.ndarray | None = None,
    render_depth: np.ndarray | None = None,
) -> Image.Image:
    """:func:`frame_picture`, then the GT and the prediction in 3D, then one row per
    camera — its input, the projected LiDAR depth (``lidar_depth`` (N, H, W) metres, 0
    where none) and the rendering head's colour and depth (``render_colour`` (N, h, w, 3)
    in [0, 1], ``render_depth`` (N, h, w) metres) — and the depth colour bar."""
    top = np.asarray(frame_picture(frame))
    width = top.shape[1]
    views = []
    shown = masked_prediction(frame)
    for title, labels in (("GT", frame.gt), ("prediction", shown)):
        if labels is not None:
            view = Image.fromarray(
                voxel_view(labels, frame.grid.voxel_size, frame.grid.pc_range, frame.palette)
            )
            ImageDraw.Draw(view).text((4, 4), f"3D {title}", fill=(0, 0, 0))
            views.append(np.asarray(view))
    rows = [top]
    if views:
        rows.append(tile(views, 2, width))
    heads = ["input", "LiDAR depth", "rendered colour", "rendered depth"]
    cells = []
    for c, cam in enumerate(frame.cameras):
        h, w = cam.image.shape[:2]
        row = [cam.image, _depth_image(lidar_depth[c])]
        if render_colour is not None:
            row.append(_resized((np.clip(render_colour[c], 0, 1) * 255).astype(np.uint8), h, w))
        if render_depth is not None:
            row.append(_resized(_depth_image(render_depth[c]), h, w))
        for k, cell in enumerate(row):
            image = Image.fromarray(np.ascontiguousarray(cell))
            ImageDraw.Draw(image).text((4, 4), f"{cam.name}: {heads[k]}", fill=_TEXT)
            cells.append(np.asarray(image))
    columns = 2 + (render_colour is not None) + (render_depth is not None)
    rows += [tile(cells, columns, width), depth_bar(width)]
    return Image.fromarray(np.concatenate(rows, axis=0))


def _depth_image(depth: np.ndarray, max_depth: float = 60.0) -> np.ndarray:
    """(H, W) metres → (H, W, 3) on the depth ramp; 0 (no depth) → black."""
    out = depth_colours(depth.reshape(-1), max_depth).reshape(*depth.shape, 3)
    out[depth <= 0] = 0
    return out


def _resized(image: np.ndarray, h: int, w: int) -> np.ndarray:
    return np.asarray(Image.fromarray(image).resize((w, h), Image.Resampling.BILINEAR))
