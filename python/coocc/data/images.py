"""Camera images, read with their size checked from the header before any pixel is
decoded: a small compressed file can claim a huge image (a decompression bomb)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from PIL import Image

from coocc.data.errors import DataFormatError

# Far above any camera of the field (nuScenes 1600 × 900, KITTI 1241 × 376) and far below
# what would exhaust memory (3 bytes a pixel once decoded).
MAX_PIXELS = 50_000_000


def open_image(path: Path) -> Image.Image:
    """The image at ``path``, its header read and its size checked; no pixel decoded."""
    if not path.is_file():
        raise DataFormatError(path, "image", "file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(path)  # reads the header only
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise DataFormatError(path, "image", "claims more pixels than any camera has") from None
    except Exception as e:  # Pillow's decoders raise OSError, SyntaxError, ValueError, ...
        raise DataFormatError(path, "image", f"unreadable ({type(e).__name__})") from None
    w, h = img.size
    if w * h > MAX_PIXELS or w <= 0 or h <= 0:
        img.close()
        raise DataFormatError(path, "image", f"{w} x {h} pixels (more than {MAX_PIXELS}, or none)")
    return img


def image_size(path: Path) -> tuple[int, int]:
    """(H, W) of the image at ``path``, from its header."""
    with open_image(path) as img:
        w, h = img.size
    return int(h), int(w)


def load_image(
    path: Path,
    expected: tuple[int, ...] | None = None,
    what: str = "",
    mode: str = "RGB",
    reduce: int = 1,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB (``mode`` "L": (H, W) uint8, e.g. a per-pixel class image).
    With ``expected`` (H, W) a header of another size is an error (naming ``what``, the
    field that records the size) before any pixel is decoded. ``reduce`` k in 1, 2, 4, 8
    dividing both sides: a JPEG is decoded at (H / k, W / k) by libjpeg's DCT scaling
    (k² fewer pixels to decode and later resize); other formats at full size."""
    if reduce not in (1, 2, 4, 8):
        raise ValueError(f"argument 'reduce': 1, 2, 4 or 8, got {reduce!r}")
    with open_image(path) as img:
        h, w = img.size[1], img.size[0]
        if expected is not None and (h, w) != tuple(expected):
            raise DataFormatError(
                path, "image", f"size (H, W) = {(h, w)}, but {what} is {tuple(expected)} "
                "(the intrinsics are for that size)",
            )  # fmt: skip
        if reduce > 1 and img.format == "JPEG" and h % reduce == 0 and w % reduce == 0:
            img.draft(mode, (w // reduce, h // reduce))
        try:
            img.load()
            return np.asarray(img if img.mode == mode else img.convert(mode))
        except Exception as e:  # a truncated or corrupt body
            raise DataFormatError(path, "image", f"unreadable ({type(e).__name__}: "
                                  f"{str(e)[:80]})") from None  # fmt: skip
