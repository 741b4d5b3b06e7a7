"""Occ3D-nuScenes ground truth and prediction files (docs/design.md §4).

GT: ``gts/<scene_name>/<sample_token>/labels.npz`` with ``semantics`` (uint8 0 others,
1..16 the nuScenes classes, 17 free), ``mask_lidar`` and ``mask_camera`` (0/1), each
(200, 200, 16) indexed (x, y, z) in the ego frame, 0.4 m voxels over
[-40, -40, -1, 40, 40, 5.4]. The challenge scores inside ``mask_camera``.

Predictions: ``<sample_token>.npz`` holding the (200, 200, 16) uint8 volume in Occ3D's
labels twice, as ``arr_0`` (what the challenge devkit's and SparseOcc's ``format_results``
write and their scoring reads) and ``pred`` (what SparseOcc's standalone ``ray_metrics.py``
and ``old_metrics.py`` read).

In coocc the labels are swapped at the ends (:func:`coocc.labels.occ3d_to_coocc`):
0 free, 1..16 nuScenes, 17 others.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coocc import grids
from coocc.data.errors import DataFormatError
from coocc.data.formats.files import read_npz, write_npz
from coocc.data.formats.occupancy import SparseLayout
from coocc.labels import OCC3D_CLASSES, OCC3D_FREE, coocc_to_occ3d, occ3d_to_coocc

GRID = grids.OCC3D.shape
VOXEL_SIZE = grids.OCC3D.voxel_size
PC_RANGE = grids.OCC3D.pc_range
LAYOUT = SparseLayout("Occ3D-nuScenes", GRID, VOXEL_SIZE, PC_RANGE, False, len(OCC3D_CLASSES))
"""Occ3D's grid described like the other layouts (the config checks read it)."""

MASKS = ("camera", "lidar", "none")
PREDICTION_KEYS = ("arr_0", "pred")


@dataclass(frozen=True)
class Occ3DFrame:
    """One labels.npz in coocc's labels: (X, Y, Z) uint8 semantics and bool masks."""

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray

    def masked(self, mask: str) -> np.ndarray:
        """The semantics with voxels outside ``mask`` ("camera", "lidar" or "none") set to
        IGNORE (255), which training and the metrics skip."""
        if mask not in MASKS:
            raise ValueError(f"argument 'mask': choose one of {list(MASKS)}, got {mask!r}")
        if mask == "none":
            return self.semantics
        keep = self.mask_camera if mask == "camera" else self.mask_lidar
        return np.where(keep, self.semantics, np.uint8(255)).astype(np.uint8)


# A member holds at most one int64 per voxel of the grid.
_MAX_MEMBER = int(np.prod(GRID)) * 8
_LABEL_MEMBERS = (("semantics", "iu"), ("mask_lidar", "biu"), ("mask_camera", "biu"))


def _volume(
    path: Path, arrays: dict[str, np.ndarray], key: str, shape: tuple[int, ...] = GRID
) -> np.ndarray:
    if key not in arrays:
        raise DataFormatError(path, key, "missing")
    a = arrays[key]
    if a.shape != shape:
        raise DataFormatError(path, key, f"expected shape {shape}, got {a.shape}")
    return a


def _mask(
    path: Path, arrays: dict[str, np.ndarray], key: str, shape: tuple[int, ...] = GRID
) -> np.ndarray:
    m = _volume(path, arrays, key, shape)
    if m.dtype == np.bool_:
        return m
    if not np.issubdtype(m.dtype, np.integer):
        raise DataFormatError(path, key, f"expected a 0/1 integer or bool mask, got {m.dtype}")
    if m.size and (m.min() < 0 or m.max() > 1):
        raise DataFormatError(path, key, f"values outside 0/1 (max {int(m.max())})")
    return m.astype(bool)


def read_labels(path: str | Path) -> Occ3DFrame:
    """One Occ3D ``labels.npz`` → coocc's labels and bool masks."""
    p = Path(path)
    arrays = read_npz(p, "labels", _LABEL_MEMBERS, _MAX_MEMBER)
    sem = _volume(p, arrays, "semantics")
    if not np.issubdtype(sem.dtype, np.integer):
        raise DataFormatError(p, "semantics", f"expected uint8 labels, got {sem.dtype}")
    if sem.size and (sem.min() < 0 or sem.max() > OCC3D_FREE):
        bad = sorted(set(np.unique(sem[(sem < 0) | (sem > OCC3D_FREE)]).tolist()))[:5]
        raise DataFormatError(p, "semantics", f"labels {bad} outside 0..{OCC3D_FREE}")
    return Occ3DFrame(
        occ3d_to_coocc(sem.astype(np.uint8)), _mask(p, arrays, "mask_lidar"),
        _mask(p, arrays, "mask_camera"),
    )  # fmt: skip


def write_masks(path: str | Path, mask_lidar: np.ndarray, mask_camera: np.ndarray) -> None:
    """Occ3D's two visibility masks (uint8, its member names) alone, on any grid: the
    masks file beside a SurroundOcc-style GT file (``coocc synth --preset nusc-sim``)."""
    if mask_lidar.shape != mask_camera.shape or mask_lidar.ndim != 3:
        raise ValueError("arguments 'mask_lidar', 'mask_camera': one (X, Y, Z) shape")
    write_npz(
        path, mask_lidar=mask_lidar.astype(np.uint8), mask_camera=mask_camera.astype(np.uint8)
    )


def read_masks(path: str | Path, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A masks file → (mask_lidar, mask_camera) bool, each checked to be ``shape``."""
    p = Path(path)
    limit = int(np.prod(shape)) * 8
    arrays = read_npz(p, "masks", _LABEL_MEMBERS[1:], limit)
    return _mask(p, arrays, "mask_lidar", shape), _mask(p, arrays, "mask_camera", shape)


def _check_labels(argument: str, labels: np.ndarray) -> None:
    if labels.shape != GRID or labels.dtype != np.uint8:
        raise ValueError(
            f"argument '{argument}': expected {GRID} uint8, got {labels.shape} {labels.dtype}"
        )
    if labels.max(initial=0) > len(OCC3D_CLASSES):
        raise ValueError(f"argument '{argument}': labels above {len(OCC3D_CLASSES)}")


def write_labels(
    path: str | Path, semantics: np.ndarray, mask_lidar: np.ndarray, mask_camera: np.ndarray
) -> None:
    """coocc labels and bool masks → one Occ3D ``labels.npz`` (uint8 everywhere)."""
    _check_labels("semantics", semantics)
    for name, m in (("mask_lidar", mask_lidar), ("mask_camera", mask_camera)):
        if m.shape != GRID:
            raise ValueError(f"argument '{name}': expected shape {GRID}, got {m.shape}")
    write_npz(
        path,
        semantics=coocc_to_occ3d(semantics),
        mask_lidar=mask_lidar.astype(np.uint8),
        mask_camera=mask_camera.astype(np.uint8),
    )


def write_prediction(path: str | Path, labels: np.ndarray) -> None:
    """A coocc prediction → ``<token>.npz`` in Occ3D labels under both keys the field's
    scripts read (:data:`PREDICTION_KEYS`)."""
    _check_labels("labels", labels)
    volume = coocc_to_occ3d(labels)
    write_npz(path, **{key: volume for key in PREDICTION_KEYS})


def read_prediction(path: str | Path) -> np.ndarray:
    """A prediction file of the field (either key) → coocc labels."""
    p = Path(path)
    arrays = read_npz(p, "prediction", [(k, "iu") for k in PREDICTION_KEYS], _MAX_MEMBER)
    key = next((k for k in PREDICTION_KEYS if k in arrays), None)
    if key is None:
        raise DataFormatError(p, "prediction", f"no array {list(PREDICTION_KEYS)}")
    volume = _volume(p, arrays, key)
    if volume.dtype != np.uint8 or volume.max(initial=0) > OCC3D_FREE:
        raise DataFormatError(p, key, f"expected uint8 labels 0..{OCC3D_FREE}")
    return occ3d_to_coocc(volume)
