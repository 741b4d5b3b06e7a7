"""JPEG cameras that leave the loader's workers still encoded and are decoded where the
batch is used (``data.image_decode = "device"``): on a GPU by nvJPEG, batched, so the
workers only read files, project depth and build the GT. The bytes of a 1600×900 camera
are ~1/20 of its pixels, so a batch also crosses to the GPU smaller."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import numpy as np
import torch
from torchvision.io import ImageReadMode, decode_jpeg

from coocc.data.augment import ImageAug
from coocc.data.errors import DataFormatError
from coocc.data.images import open_image

# A JPEG of a camera is far smaller than its pixels; a file larger than twice its raw
# pixels plus a margin is not one, and reading it whole would cost memory for nothing.
_RAW_FACTOR, _MARGIN = 6, 1 << 20


@dataclass(frozen=True)
class EncodedImages:
    """The cameras of one sample (N files) or of a batch (B·N, sample-major): each file's
    bytes and the augmentation its decoded pixels get (:meth:`ImageAug.apply_tensor`;
    its ``in_size`` the file's (H0, W0))."""

    files: tuple[torch.Tensor, ...]
    """(L,) uint8 each: the bytes of one JPEG file, on the CPU."""
    augs: tuple[ImageAug, ...]
    paths: tuple[str, ...]
    """Each file's path, for an error naming it."""
    cameras: int
    """N, cameras per sample."""

    @property
    def out_size(self) -> tuple[int, int]:
        """(H, W) every decoded and augmented image has."""
        return self.augs[0].out_size

    @staticmethod
    def concat(parts: list[EncodedImages]) -> EncodedImages:
        """The samples' files in one batch, in sample order (same N and output size, which
        :func:`coocc.data.batch.collate` checks first)."""
        return EncodedImages(
            files=tuple(f for p in parts for f in p.files),
            augs=tuple(a for p in parts for a in p.augs),
            paths=tuple(s for p in parts for s in p.paths),
            cameras=parts[0].cameras,
        )


def read_jpeg(path: Path, expected: tuple[int, int], what: str) -> torch.Tensor:
    """(L,) uint8 the bytes of the JPEG at ``path``, once its header says it is a JPEG of
    (H, W) = ``expected`` (``what``: the field recording that size, for the message), so a
    file that cannot decode to it is refused here, in the worker, naming it."""
    with open_image(path) as img:
        size, fmt = (img.size[1], img.size[0]), img.format
    if fmt != "JPEG":
        raise DataFormatError(
            path, "image", f"a {fmt} file: data.image_decode = 'device' decodes JPEG cameras "
            "only (use 'fast' for other formats)",
        )  # fmt: skip
    if size != tuple(expected):
        raise DataFormatError(
            path, "image", f"size (H, W) = {size}, but {what} is {tuple(expected)} "
            "(the intrinsics are for that size)",
        )  # fmt: skip
    limit = _RAW_FACTOR * size[0] * size[1] + _MARGIN
    if path.stat().st_size > limit:
        raise DataFormatError(path, "image", f"{path.stat().st_size} bytes, more than a JPEG "
                              f"of {size[1]} x {size[0]} pixels holds ({limit})")  # fmt: skip
    return torch.from_numpy(np.fromfile(path, np.uint8))


def decode(images: EncodedImages, device: torch.device) -> torch.Tensor:
    """(B, N, 3, H, W) float32 RGB in [0, 1] on ``device``: every file decoded there in
    one call (nvJPEG's batched decode on CUDA, libjpeg-turbo on the CPU) and augmented
    there. A file that does not decode is a :class:`DataFormatError` naming it."""
    try:
        pictures = decode_jpeg(list(images.files), mode=ImageReadMode.RGB, device=device)
    except RuntimeError:
        _raise_for_the_bad_file(images, device)
    h, w = images.out_size
    out = torch.empty((len(pictures), 3, h, w), device=device)
    for c, (picture, aug, path) in enumerate(zip(pictures, images.augs, images.paths, strict=True)):
        if aug.in_size is not None and tuple(picture.shape[1:]) != aug.in_size:
            raise DataFormatError(path, "image", f"decodes to (H, W) = {tuple(picture.shape[1:])}"
                                  f", its header says {aug.in_size}")  # fmt: skip
        out[c] = aug.apply_tensor(picture)
    return out.div_(255.0).view(-1, images.cameras, 3, h, w)


def _raise_for_the_bad_file(images: EncodedImages, device: torch.device) -> NoReturn:
    for data, path in zip(images.files, images.paths, strict=True):
        try:
            decode_jpeg(data, mode=ImageReadMode.RGB, device=device)
        except RuntimeError as e:
            raise DataFormatError(path, "image", f"unreadable JPEG ({str(e)[:80]})") from None
    raise DataFormatError(images.paths[0], "image", "the batch's JPEGs did not decode together")
