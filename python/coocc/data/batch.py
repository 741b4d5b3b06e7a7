"""The batch format every layer above the datasets speaks: :class:`Sample`, one item of a
dataset, and :class:`Batch`, ``B`` samples after :func:`collate`.

Frames (docs/design.md §3): points and poses are in the LiDAR (ego) frame, metres;
cameras are OpenCV (x right, y down, z forward). ``N`` cameras per sample, images
``H × W`` after augmentation, ``P`` LiDAR points of all sweeps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NotRequired, TypedDict, cast

import torch
from torch.utils.data import get_worker_info

from coocc.data.encoded import EncodedImages, decode
from coocc.data.errors import DataFormatError


@dataclass(frozen=True)
class SparseDepth:
    """Depth maps as their non-zero pixels, the form a ``compact`` loader carries them in
    (the LiDAR reaches a few per cent of the pixels): plain tensors, so nothing of torch's
    sparse layout crosses between processes."""

    index: torch.Tensor
    """(P,) int64 flat positions in the maps, ascending."""
    values: torch.Tensor
    """(P,) float32 the depth (camera z, m) there."""
    shape: tuple[int, ...]
    """The maps' dense shape: (N, H, W) for a sample, (B, N, H, W) for a batch."""

    def to_dense(self, device: torch.device | None = None) -> torch.Tensor:
        """The dense float32 maps of ``shape`` on ``device`` (default: the CPU), 0 where
        there is no point."""
        dense = torch.zeros(math.prod(self.shape), dtype=self.values.dtype, device=device)
        dense[self.index.to(dense.device)] = self.values.to(dense.device)
        return dense.view(self.shape)

    @staticmethod
    def stack(parts: list[SparseDepth]) -> SparseDepth:
        """One sample's maps after another along a new leading axis (one shape, which
        :func:`collate` checks first)."""
        size = math.prod(parts[0].shape)
        return SparseDepth(
            index=torch.cat([p.index + b * size for b, p in enumerate(parts)]),
            values=torch.cat([p.values for p in parts]),
            shape=(len(parts), *parts[0].shape),
        )


class Sample(TypedDict):
    """One dataset item (no batch axis). Fields as in :class:`Batch`, except that
    ``points`` holds this sample's points only and there is no ``points_batch``."""

    images: NotRequired[torch.Tensor]
    encoded_images: NotRequired[EncodedImages]
    image_classes: NotRequired[torch.Tensor]
    intrinsics: torch.Tensor
    post_transform: torch.Tensor
    projection: torch.Tensor
    cam_to_lidar: torch.Tensor
    points: torch.Tensor
    points_beam: torch.Tensor
    depth: NotRequired[torch.Tensor]
    sparse_depth: NotRequired[SparseDepth]
    occupancy: torch.Tensor
    meta: dict[str, Any]


class Batch(TypedDict):
    """``B`` samples, stacked (points concatenated)."""

    images: NotRequired[torch.Tensor]
    """(B, N, 3, H, W) float32 RGB in [0, 1], as the cameras measured them: the colour
    loss's target and, encoded by the camera branch (``camera.image_scale``,
    ``channel_order``), its input. From a dataset opened with ``compact`` they are uint8
    0..255 until :func:`to_device`; every batch :func:`to_device` returns has them."""
    encoded_images: NotRequired[EncodedImages]
    """In place of ``images`` until :func:`to_device` (which decodes them on its device):
    the cameras' JPEG files, from a dataset whose ``AugConfig.encoded_images`` is set."""
    image_classes: NotRequired[torch.Tensor]
    """(B, N, K + 1, H, W) float32 one-hot GT classes 0..K of every pixel: the oracle
    camera's input (``camera.input = "oracle"``, the nusc-sim test bed) in place of RGB.
    Present in every sample of a batch or in none."""
    intrinsics: torch.Tensor
    """(B, N, 3, 3) float32 camera matrices K as calibrated (pixels)."""
    post_transform: torch.Tensor
    """(B, N, 3, 3) float32 image augmentation (resize, crop, flip) applied after K."""
    projection: torch.Tensor
    """(B, N, 3, 3) float32 ``post_transform · K``: the camera matrix of the augmented
    image."""
    cam_to_lidar: torch.Tensor
    """(B, N, 4, 4) float32 camera → LiDAR transforms (metres)."""
    points: torch.Tensor
    """(ΣP, 5) float32 x, y, z (LiDAR frame, m), intensity, time (s, <= 0) of every
    sweep, expressed in the key frame."""
    points_batch: torch.Tensor
    """(ΣP,) int64 sample index of each point."""
    points_beam: torch.Tensor
    """(ΣP,) int64 the beam (ring) of the LiDAR that measured each point, as its scan
    file gives it (coocc synth: 0 the top beam); −1 where the format has none (KITTI)."""
    depth: NotRequired[torch.Tensor]
    """(B, N, H, W) float32 projected key-frame LiDAR depth (camera z, m); 0 where none.
    Every batch :func:`to_device` returns has it."""
    sparse_depth: NotRequired[SparseDepth]
    """In place of ``depth`` from a ``compact`` dataset, until :func:`to_device`."""
    occupancy: torch.Tensor
    """(B, X, Y, Z) uint8 ground truth: 0 free, 1..K classes, 255 ignore."""
    meta: list[dict[str, Any]]
    """Per sample: its identity (``token`` or ``sequence``/``frame``) and camera names."""


_STACKED = (
    "intrinsics",
    "post_transform",
    "projection",
    "cam_to_lidar",
    "occupancy",
)


_OPTIONAL_STACKED = ("images", "depth", "image_classes")
_PER_CAMERA = frozenset(_STACKED + _OPTIONAL_STACKED) - {"occupancy"}


def _name(meta: dict[str, Any]) -> str:
    """A sample's identity for a message: its token, or SemanticKITTI sequence_frame."""
    if "token" in meta:
        return str(meta["token"])
    if "sequence" in meta and "frame" in meta:
        return f"{meta['sequence']}_{meta['frame']}"
    return "?"


def _source(samples: list[Sample]) -> str:
    """The files the samples came from (their ``meta["source"]``), for a message."""
    sources = sorted({str(s["meta"]["source"]) for s in samples if "source" in s["meta"]})
    return ", ".join(sources) if sources else "<batch>"


def _check_shapes(samples: list[Sample]) -> None:
    """Every stacked field must have one shape across the batch; otherwise a
    :class:`DataFormatError` naming the samples (their tokens) and what differs, instead of
    ``torch.stack``'s message. The file named is the samples' ``meta["source"]`` (the index
    or the SemanticKITTI sequence folder they came from), ``<batch>`` if they carry none."""
    for key in _OPTIONAL_STACKED:
        holding = [key in s for s in samples]
        if any(holding) and not all(holding):
            names = ", ".join(
                _name(s["meta"]) for s, has in zip(samples, holding, strict=True) if not has
            )
            raise DataFormatError(
                _source(samples), key, f"some samples of the batch have it and {names} not"
            )
    for key in _STACKED + tuple(k for k in _OPTIONAL_STACKED if k in samples[0]):
        shapes = [tuple(cast(dict[str, torch.Tensor], s)[key].shape) for s in samples]
        if len(set(shapes)) == 1:
            continue
        metas = [s["meta"] for s in samples]
        source = _source(samples)
        cameras = key in _PER_CAMERA and len({shape[0] for shape in shapes}) > 1
        groups: dict[object, list[str]] = {}
        for shape, meta in zip(shapes, metas, strict=True):
            groups.setdefault(shape[0] if cameras else shape, []).append(_name(meta))
        unit = " cameras" if cameras else ""
        listed = "; ".join(f"{v}{unit} in {', '.join(names)}" for v, names in groups.items())
        if cameras:
            raise DataFormatError(
                source,
                "cameras",
                f"a batch needs the same number of cameras in every sample, got {listed} "
                "(use batch size 1 or an index whose samples share their cameras)",
            )
        raise DataFormatError(
            source, key, f"a batch needs one shape per field across its samples, got {listed}"
        )
    _check_carried(samples, "encoded_images", lambda e: e.out_size, "image size")
    _check_carried(samples, "sparse_depth", lambda d: d.shape, "depth map shape")


def _check_carried(
    samples: list[Sample], key: str, size: Callable[[Any], tuple[int, ...]], what: str
) -> None:
    """A field in a loader's transport form (``key``; the check of the field it stands
    for has seen that every sample or none carries it) has one ``size`` across them."""
    sizes = sorted({size(cast(dict[str, Any], s)[key]) for s in samples if key in s})
    if len(sizes) > 1:
        raise DataFormatError(
            _source(samples), key, f"a batch needs one {what} across its samples, got {sizes}"
        )


def new_tensor(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor; inside a ``DataLoader`` worker it lives in shared memory,
    so handing it (or a batch that views it) to the main process copies nothing."""
    if get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    nbytes = math.prod(shape) * dtype.itemsize
    storage: torch.UntypedStorage = torch.UntypedStorage._new_shared(nbytes)  # type: ignore[no-untyped-call]
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape, _contiguous_strides(shape))


def _contiguous_strides(shape: tuple[int, ...]) -> tuple[int, ...]:
    strides, step = [], 1
    for n in reversed(shape):
        strides.append(step)
        step *= n
    return tuple(reversed(strides))


def _stack(tensors: list[torch.Tensor]) -> torch.Tensor:
    """``torch.stack`` along a new batch axis, without copies where none are needed: one
    tensor is viewed (unless a worker would then copy it into shared memory), and a
    worker stacks straight into shared memory (as ``default_collate`` does)."""
    first = tensors[0]
    in_worker = get_worker_info() is not None
    if len(tensors) == 1 and (not in_worker or first.is_shared()):  # type: ignore[no-untyped-call]
        return first.unsqueeze(0)
    if not in_worker:
        return torch.stack(tensors)
    out = new_tensor((len(tensors), *first.shape), first.dtype)
    return torch.stack(tensors, out=out)


def collate(samples: list[Sample]) -> Batch:
    """Stacks the fixed-size fields; concatenates points with a ``points_batch`` index.
    Samples whose fields differ in shape (another number of cameras, images of another
    size) are a :class:`DataFormatError` naming them."""
    _check_shapes(samples)
    stacked = {
        key: _stack([cast(dict[str, torch.Tensor], s)[key] for s in samples]) for key in _STACKED
    }
    batch = Batch(
        intrinsics=stacked["intrinsics"],
        post_transform=stacked["post_transform"],
        projection=stacked["projection"],
        cam_to_lidar=stacked["cam_to_lidar"],
        occupancy=stacked["occupancy"],
        points=torch.cat([s["points"] for s in samples]),
        points_batch=torch.cat(
            [torch.full((len(s["points"]),), b, dtype=torch.int64) for b, s in enumerate(samples)]
        ),
        points_beam=torch.cat([s["points_beam"] for s in samples]),
        meta=[s["meta"] for s in samples],
    )
    if "depth" in samples[0]:
        batch["depth"] = _stack([s["depth"] for s in samples])
    else:
        batch["sparse_depth"] = SparseDepth.stack([s["sparse_depth"] for s in samples])
    if "images" in samples[0]:
        batch["images"] = _stack([s["images"] for s in samples])
    else:
        batch["encoded_images"] = EncodedImages.concat([s["encoded_images"] for s in samples])
    if "image_classes" in samples[0]:
        batch["image_classes"] = _stack([s["image_classes"] for s in samples])
    return batch


def to_device(batch: Batch, device: torch.device) -> Batch:
    """The batch with every tensor on ``device`` (``meta`` as it is). A ``compact``
    loader's batch is restored there: uint8 images become float32 [0, 1] (the values
    ``astype(float32) / 255`` gives), the sparse depth dense; ``encoded_images`` are
    decoded and augmented on ``device`` into ``images``."""
    moved = cast(
        Batch,
        {
            k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
            for k, v in batch.items()
        },
    )
    if "encoded_images" in moved:
        moved["images"] = decode(moved.pop("encoded_images"), device)
    if moved["images"].dtype == torch.uint8:
        moved["images"] = moved["images"].float().div_(255.0)
    if "sparse_depth" in moved:
        moved["depth"] = moved.pop("sparse_depth").to_dense(device)
    return moved
