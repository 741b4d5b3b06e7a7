"""A scene as a Rerun recording (``.rrd``; open it with ``rerun FILE.rrd`` or in the web
viewer): the frames of a scene on the timeline ``frame``, in the LiDAR / ego frame the GT
uses (rerun's ``world``, x forward, y left, z up).

Entities (docs/design.md §11):

- ``world`` (static): the annotation context — every label's class name and colour in
  the paper's palette, so boxes, points and segmentation images share one legend.
- ``world/gt``, ``world/prediction``: one box per occupied voxel at its centre
  (``Boxes3D``; class ids, one half size for all).
- ``world/errors/false_positive``, ``…/false_negative``, ``…/wrong_class``: the voxels
  where the prediction is wrong (:class:`coocc.scene_frames.VoxelErrors`).
- ``world/lidar``: the sweep coloured by intensity; ``world/lidar_predicted``: the same
  points with the predicted class of their voxel.
- ``world/cameras/NAME``: the camera's pose (``Transform3D``, camera → LiDAR) and pinhole
  (the image's camera matrix and size), under it ``image`` (RGB), ``prediction`` (the
  predicted volume as the camera sees it, a ``SegmentationImage``) and, as the optional
  layer ``depth``, ``rendered_depth`` (the rendering head's depth, a ``DepthImage``).
- ``world/gate`` (the optional layer ``gate``, a model with GSFusion): one point per
  gated LiDAR voxel of the fused grid, coloured by ω's channel mean (red low, blue
  high, scaled to the frame's largest), and ``metrics/gate_zero`` the share at ω = 0.
- ``metrics/iou``, ``metrics/miou``: the frame's own scores (``Scalars``).
"""

from __future__ import annotations

import time
import urllib.parse
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
from PIL import Image

from coocc.atomic import replace_atomic_by_path
from coocc.scene_frames import ERROR_COLOURS, SceneFrame
from coocc.viz import depth_colours

LAYERS = ("gate", "depth")
"""Optional layers (``coocc viz rerun --layers``)."""

TIMELINE = "frame"


@dataclass(frozen=True)
class RecordingSummary:
    frames: int
    bytes: int


def _annotation_context(frame: SceneFrame) -> rr.AnnotationContext:
    names = ("free", *frame.classes)
    return rr.AnnotationContext(
        [(i, names[i], tuple(int(c) for c in frame.palette[i])) for i in range(len(names))]
    )


def _boxes(frame: SceneFrame, labels: np.ndarray) -> rr.Boxes3D:
    occupied = (labels != 0) & (labels != 255)
    half = frame.grid.voxel_size / 2
    return rr.Boxes3D(
        centers=frame.grid.centres(occupied),
        half_sizes=[[half, half, half]],
        class_ids=labels[occupied].astype(np.uint16),
    )


def _ramp(values: np.ndarray, top: float) -> np.ndarray:
    """(N,) values → (N, 3) uint8 on the depth ramp, 0 → red, ``top`` and above → blue."""
    return depth_colours(np.clip(values / max(top, 1e-6), 0, 1), max_depth=1.0)


def log_frame(
    rec: rr.RecordingStream, index: int, frame: SceneFrame, layers: tuple[str, ...]
) -> None:
    """Logs one frame at ``frame = index`` into the recording stream ``rec``."""
    log = rec.log
    rec.set_time(TIMELINE, sequence=index)
    log("world/frame_name", rr.TextDocument(frame.name))
    # An entity this frame lacks is cleared, or the viewer would keep the previous one.
    clear = rr.Clear(recursive=False)
    log("world/gt", clear if frame.gt is None else _boxes(frame, frame.gt))
    log("world/prediction", clear if frame.prediction is None else _boxes(frame, frame.prediction))
    errors = frame.errors
    if errors is None:
        for kind in ERROR_COLOURS:
            log(f"world/errors/{kind}", clear)
    else:
        half = frame.grid.voxel_size / 2
        for kind, colour in ERROR_COLOURS.items():
            log(f"world/errors/{kind}", rr.Boxes3D(
                centers=frame.grid.centres(getattr(errors, kind)),
                half_sizes=[[half, half, half]], colors=[colour],
            ))  # fmt: skip
    intensity = frame.points[:, 3]
    top = float(np.percentile(intensity, 99)) if len(intensity) else 1.0
    colours = _ramp(intensity, top)
    log("world/lidar", rr.Points3D(frame.points[:, :3], colors=colours, radii=0.05))
    if frame.prediction is None:
        log("world/lidar_predicted", clear)
    else:
        log("world/lidar_predicted", rr.Points3D(
            frame.points[:, :3], class_ids=frame.point_labels(frame.prediction), radii=0.05
        ))  # fmt: skip
    for c, cam in enumerate(frame.cameras):
        path = f"world/cameras/{cam.name}"
        log(path, rr.Transform3D(
            translation=cam.cam_to_lidar[:3, 3], mat3x3=cam.cam_to_lidar[:3, :3]
        ))  # fmt: skip
        log(path, rr.Pinhole(
            image_from_camera=cam.projection, resolution=list(cam.resolution),
            camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0,
        ))  # fmt: skip
        log(f"{path}/image", rr.Image(cam.image))
        if frame.prediction is None:
            log(f"{path}/prediction", clear)
        else:
            seen = cam.first_labels(frame.prediction, frame.grid)
            log(f"{path}/prediction", rr.SegmentationImage(seen, opacity=0.5))
        if "depth" in layers and frame.rendered_depth is not None:
            # The head renders at a stride of the image: nearest-resized to the pinhole's
            # size, so the viewer places and back-projects it like the image.
            depth = Image.fromarray(frame.rendered_depth[c].astype(np.float32))
            full = np.asarray(depth.resize(cam.resolution, Image.Resampling.NEAREST))
            log(f"{path}/rendered_depth", rr.DepthImage(full, meter=1.0))
    if "gate" in layers and frame.gate is not None:
        g = frame.gate
        colours = _ramp(g.omega, float(g.omega.max()) if len(g.omega) else 1.0)
        log("world/gate", rr.Points3D(g.centres, colors=colours, radii=g.voxel_size / 3))
        log("metrics/gate_zero", rr.Scalars(float((g.omega == 0).mean()) if len(g.omega) else 0.0))
    scores = frame.scores()
    if scores is not None:
        log("metrics/iou", rr.Scalars(scores[0]))
        log("metrics/miou", rr.Scalars(scores[1]))


def _log_all(rec: rr.RecordingStream, frames: Iterable[SceneFrame], layers: tuple[str, ...]) -> int:
    """Logs every frame (the annotation context with the first); returns how many."""
    unknown = sorted(set(layers) - set(LAYERS))
    if unknown:
        raise ValueError(
            f"argument 'layers': unknown layer {unknown[0]!r}; choose {', '.join(LAYERS)}"
        )
    count = 0
    for index, frame in enumerate(frames):
        if index == 0:
            rec.log("world", _annotation_context(frame), static=True)
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log_frame(rec, index, frame, layers)
        count += 1
    return count


def write_recording(
    frames: Iterable[SceneFrame], out: Path, *, layers: tuple[str, ...] = (),
    application: str = "coocc",
) -> RecordingSummary:  # fmt: skip
    """Writes ``frames`` (in timeline order) to ``out`` as one recording; the file appears
    whole or not at all."""
    counted: list[int] = []

    def write(tmp: Path) -> None:
        rec = rr.RecordingStream(application, recording_id=out.stem)
        rec.save(tmp)
        try:
            counted.append(_log_all(rec, frames, layers))
            rec.flush()
        finally:
            rec.disconnect()  # closes the file: its footer is written

    replace_atomic_by_path(out, write)
    return RecordingSummary(counted[0], out.stat().st_size)


def serve_recording(
    frames: Iterable[SceneFrame], *, layers: tuple[str, ...] = (), web_port: int = 9090,
    ready: Callable[[str], None] | None = None, application: str = "coocc",
) -> None:  # fmt: skip
    """Streams ``frames`` to a relay in this process and hosts the web viewer on
    ``web_port``; once every frame is logged, calls ``ready`` with the viewer's address
    (connected to the relay) and returns when it does (default: serves until Ctrl-C).
    A port already in use is a :class:`ViewerPortError`."""
    rec = rr.RecordingStream(application)
    try:
        relay = rec.serve_relay()
        try:
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=relay)
        except RuntimeError as e:
            raise ViewerPortError(f"the web viewer's port {web_port}: {e}") from None
        _log_all(rec, frames, layers)
        rec.flush()
        address = f"http://localhost:{web_port}/?url={urllib.parse.quote(relay, safe='')}"
        if ready is not None:
            ready(address)
        else:
            while True:
                time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        rec.disconnect()


class ViewerPortError(RuntimeError):
    """The web viewer could not listen on its port."""
