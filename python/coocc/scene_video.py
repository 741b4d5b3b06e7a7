"""A scene as a video (``coocc viz video``): one :func:`coocc.frame_pictures.frame_picture`
per frame — GT, prediction and errors from above with the legend, the cameras with the
prediction as each sees them — as an H.264 MP4 (through imageio-ffmpeg's packaged ffmpeg)
or an animated GIF (Pillow). The file appears whole or not at all."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from coocc.atomic import replace_atomic_by_path
from coocc.frame_pictures import frame_picture
from coocc.scene_frames import SceneFrame

FORMATS = (".mp4", ".gif")
_BLOCK = 16  # H.264 in yuv420p wants even sides; 16 is the codec's macroblock


@dataclass(frozen=True)
class VideoSummary:
    frames: int
    width: int
    height: int
    bytes: int


def _padded(picture: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``picture`` on a white canvas of ``size`` (height, width), top left."""
    out = np.full((*size, 3), 255, np.uint8)
    h, w = min(size[0], picture.shape[0]), min(size[1], picture.shape[1])
    out[:h, :w] = picture[:h, :w]
    return out


def write_video(frames: Iterable[SceneFrame], out: Path, fps: float = 2.0) -> VideoSummary:
    """Writes one picture per frame to ``out`` (``.mp4`` or ``.gif``); every picture is
    placed on the first one's canvas, rounded up to a multiple of 16 for MP4."""
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"argument 'out': {out.name}: choose a {' or '.join(FORMATS)} file")
    if not fps > 0:
        raise ValueError(f"argument 'fps': {fps} is not a positive frame rate")
    pictures = (np.asarray(frame_picture(f)) for f in frames)
    size: list[int] = []
    count = [0]

    def canvas(picture: np.ndarray) -> np.ndarray:
        if not size:
            h, w = picture.shape[:2]
            if out.suffix.lower() == ".mp4":
                h, w = -(-h // _BLOCK) * _BLOCK, -(-w // _BLOCK) * _BLOCK
            size.extend((h, w))
        count[0] += 1
        return _padded(picture, (size[0], size[1]))

    def write_mp4(tmp: Path) -> None:
        import imageio_ffmpeg

        writer = None
        try:
            for picture in pictures:
                frame = canvas(picture)
                if writer is None:
                    writer = imageio_ffmpeg.write_frames(
                        str(tmp), (size[1], size[0]), fps=fps, codec="libx264",
                        pix_fmt_out="yuv420p", macro_block_size=1, quality=7,
                        output_params=["-f", "mp4"],
                    )  # fmt: skip
                    writer.send(None)
                writer.send(np.ascontiguousarray(frame))
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise ValueError("argument 'frames': no frame to write")

    def write_gif(tmp: Path) -> None:
        images = [Image.fromarray(canvas(p)) for p in pictures]
        if not images:
            raise ValueError("argument 'frames': no frame to write")
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=round(1000 / fps), loop=0)  # fmt: skip

    replace_atomic_by_path(out, write_mp4 if out.suffix.lower() == ".mp4" else write_gif)
    return VideoSummary(count[0], size[1], size[0], out.stat().st_size)
