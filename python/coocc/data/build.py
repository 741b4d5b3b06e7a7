"""Datasets for a run: the data directory, a split name and the configuration → a torch
dataset whose grid matches the model's.

- nuScenes layout: ``DIR/index_{split}.json`` (written by ``coocc synth`` or
  ``coocc data nuscenes-index``).
- SemanticKITTI layout: ``DIR/sequences/NN``; ``train`` = 00-07, 09, 10, ``val`` = 08,
  ``test`` = 11-21 (those present), or an explicit list ``seq:00,01``.
"""

from __future__ import annotations

from pathlib import Path

from coocc.config import ConfigError, CoOccConfig
from coocc.data.datasets import AugConfig, NuScenesOccupancy, SemanticKittiSSC
from coocc.data.errors import DataFormatError
from coocc.data.formats import semantickitti as kitti

KITTI_SPLITS = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "val": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}

Dataset = NuScenesOccupancy | SemanticKittiSSC


def open_dataset(
    data: str | Path, split: str, cfg: CoOccConfig, *, train: bool, require_gt: bool = True
) -> Dataset:
    """The split's dataset; training applies the config's augmentation, evaluation none.
    ``require_gt=False`` (prediction, pictures) accepts nuScenes-layout samples without GT
    (:class:`NuScenesOccupancy`); SemanticKITTI frames always have it."""
    root = Path(data)
    if not root.is_dir():
        raise DataFormatError(root, "data", "directory not found")
    d = cfg.data
    aug = AugConfig(
        image_size=cfg.camera.image_size,
        scale_jitter=d.scale_jitter if train else 0.0,
        image_flip=d.image_flip and train,
        bev_flip=d.bev_flip and train,
    )
    ds: Dataset
    if cfg.grid.dataset == "kitti":
        if split.startswith("seq:"):
            seqs: tuple[str, ...] = tuple(s.strip() for s in split[4:].split(",") if s.strip())
        elif split in KITTI_SPLITS:
            seqs = tuple(s for s in KITTI_SPLITS[split] if (root / "sequences" / s).is_dir())
        else:
            raise ConfigError(f"split {split!r}: choose from {sorted(KITTI_SPLITS)} or seq:NN,NN")
        if not seqs:
            raise DataFormatError(root / "sequences", split, "no sequence of this split found")
        ds = SemanticKittiSSC(root, seqs, aug=aug, seed=cfg.train.seed)
        grid: tuple[int, ...] = kitti.GRID
    else:
        index = root / f"index_{split}.json"
        if not index.is_file():
            found = sorted(p.name for p in root.glob("index_*.json"))
            raise DataFormatError(
                index, "index", f"not found (this directory has {found or 'none'})"
            )
        ds = NuScenesOccupancy(
            index, sweeps=cfg.lidar.sweeps, aug=aug, seed=cfg.train.seed, require_gt=require_gt
        )
        grid = tuple(ds.layout.grid)
    if len(ds) == 0:
        raise DataFormatError(root, split, "the split has no samples")
    if grid != cfg.grid.occ_shape:
        raise ConfigError(
            f"grid: the data's GT grid {tuple(grid)} differs from the config's "
            f"{cfg.grid.occ_shape} (grid.pc_range / grid.occ_voxel_size)"
        )
    return ds
