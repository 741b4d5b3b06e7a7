"""Datasets for a run: the data directory, a split name and the configuration → a torch
dataset whose grid matches the model's.

- nuScenes layout: ``DIR/index_{split}.json`` (written by ``coocc synth`` or
  ``coocc data nuscenes-index``).
- SemanticKITTI layout: ``DIR/sequences/NN``; ``train`` = 00-07, 09, 10, ``val`` = 08,
  ``test`` = 11-21 (those present; the benchmark gives them without labels, so they open
  only with ``require_gt=False``), or an explicit list ``seq:00,01``.
"""

from __future__ import annotations

import math
from pathlib import Path

from coocc.config import ConfigError, CoOccConfig
from coocc.data.datasets import GT_LAYOUTS, AugConfig, NuScenesOccupancy, SemanticKittiSSC
from coocc.data.errors import DataFormatError
from coocc.data.formats import semantickitti as kitti
from coocc.data.formats.nuscenes_index import load_index
from coocc.data.formats.occupancy import SparseLayout
from coocc.labels import KITTI_CLASSES

KITTI_SPLITS = kitti.SPLITS
"""SemanticKITTI split name → its sequences (the format module's table)."""

KITTI_LAYOUT = SparseLayout(
    "SemanticKITTI", kitti.GRID, kitti.VOXEL_SIZE, kitti.PC_RANGE, False, len(KITTI_CLASSES)
)
"""SemanticKITTI's GT grid, described like the nuScenes layouts (for the config checks)."""

Dataset = NuScenesOccupancy | SemanticKittiSSC


def open_dataset(
    data: str | Path,
    split: str,
    cfg: CoOccConfig,
    *,
    train: bool = False,
    require_gt: bool = True,
    compact: bool = False,
) -> Dataset:
    """The split's dataset; training applies the config's augmentation, evaluation none.
    ``require_gt=False`` (prediction, pictures) accepts nuScenes-layout samples and
    SemanticKITTI sequences without GT (:class:`NuScenesOccupancy`,
    :class:`SemanticKittiSSC`); with the default, data without GT is an error naming it.
    ``compact``: samples in a training loader's transport form (uint8 images, sparse
    depth; :func:`coocc.data.batch.to_device` restores them).

    The config must describe the data: ``grid.dataset`` its kind, ``grid.num_classes``,
    ``grid.occ_voxel_size`` and ``grid.pc_range`` its GT layout; a mismatch is a
    :class:`ConfigError` naming the key and the data, here rather than mid-step."""
    root = Path(data)
    if not root.is_dir():
        raise DataFormatError(root, "data", "directory not found")
    _check_kind(root, cfg)
    d = cfg.data
    aug = AugConfig(
        image_size=cfg.camera.image_size,
        scale_jitter=d.scale_jitter if train else 0.0,
        image_flip=d.image_flip and train,
        bev_flip=d.bev_flip and train,
        image_rotation_deg=d.image_rotation_deg if train else 0.0,
        fast_images=d.image_decode in ("fast", "device"),
        compact=compact,
        encoded_images=d.image_decode == "device" and compact,
    )
    ds: Dataset
    if cfg.grid.dataset == "kitti":
        if cfg.camera.input == "oracle":
            raise ConfigError(
                "camera.input: 'oracle' reads the nusc-sim test bed's class images; "
                "SemanticKITTI has none"
            )
        if split.startswith("seq:"):
            seqs: tuple[str, ...] = tuple(s.strip() for s in split[4:].split(",") if s.strip())
        elif split in KITTI_SPLITS:
            seqs = tuple(s for s in KITTI_SPLITS[split] if (root / "sequences" / s).is_dir())
        else:
            raise ConfigError(f"split {split!r}: choose from {sorted(KITTI_SPLITS)} or seq:NN,NN")
        if not seqs:
            raise DataFormatError(root / "sequences", split, "no sequence of this split found")
        ds = SemanticKittiSSC(
            root, seqs, aug=aug, seed=cfg.train.seed, require_gt=require_gt,
            pre2020_shift=d.kitti_pre2020_voxels, cameras=d.kitti_cameras,
        )  # fmt: skip
        check_layout(cfg, KITTI_LAYOUT, root / "sequences")
    else:
        index = root / f"index_{split}.json"
        if not index.is_file():
            found = sorted(p.name for p in root.glob("index_*.json"))
            raise DataFormatError(
                index, "index", f"not found (this directory has {found or 'none'})"
            )
        ds = NuScenesOccupancy(
            index,
            sweeps=cfg.lidar.sweeps,
            aug=aug,
            seed=cfg.train.seed,
            require_gt=require_gt,
            gt_mask=d.train_mask if train else "camera",
            oracle_classes=cfg.grid.num_classes if cfg.camera.input == "oracle" else 0,
        )
        check_layout(cfg, ds.layout, index)
        if (cfg.grid.dataset == "occ3d") != ds.ego_frame:
            raise ConfigError(
                f"grid.dataset: {cfg.grid.dataset!r} but {index} holds {ds.layout.name} GT "
                f"(use grid.dataset={'occ3d' if ds.ego_frame else 'nuscenes'})"
            )
    if len(ds) == 0:
        raise DataFormatError(root, split, "the split has no samples")
    return ds


def _check_kind(root: Path, cfg: CoOccConfig) -> None:
    """``grid.dataset`` against what ``root`` holds, where that is unambiguous (a folder
    with only nuScenes-layout indexes, or only SemanticKITTI sequences)."""
    indexes = sorted(p.name for p in root.glob("index_*.json"))
    sequences = (root / "sequences").is_dir()
    if cfg.grid.dataset == "kitti" and indexes and not sequences:
        raise ConfigError(
            f"grid.dataset: 'kitti' but {root} holds nuScenes-layout indexes "
            f"({', '.join(indexes)}), not SemanticKITTI sequences/ (use a nuScenes config, "
            "e.g. grid.dataset=nuscenes with its grid)"
        )
    if cfg.grid.dataset != "kitti" and sequences and not indexes:
        raise ConfigError(
            f"grid.dataset: {cfg.grid.dataset!r} but {root} is a SemanticKITTI root (sequences/), "
            "without a nuScenes-layout index_*.json (use a SemanticKITTI config, e.g. the "
            "kitti-r50 preset)"
        )


def _shown(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(f"{v:g}" for v in values) + "]"


def check_layout(cfg: CoOccConfig, layout: SparseLayout, source: Path) -> None:
    """The config's grid must be the GT's: class count, voxel size, range (and so the
    grid shape). ``source`` (the index or the sequences folder) names the data."""
    g = cfg.grid
    held = f"{source} holds {layout.name} GT"
    if g.num_classes != layout.num_classes:
        raise ConfigError(
            f"grid.num_classes: {g.num_classes} but {held} with {layout.num_classes} classes"
        )
    if not math.isclose(g.occ_voxel_size, layout.voxel_size, rel_tol=1e-6):
        raise ConfigError(
            f"grid.occ_voxel_size: {g.occ_voxel_size:g} but {held} in "
            f"{layout.voxel_size:g} m voxels (grid {layout.grid})"
        )
    if not all(
        math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6)
        for a, b in zip(g.pc_range, layout.pc_range, strict=True)
    ):
        raise ConfigError(
            f"grid.pc_range: {_shown(tuple(g.pc_range))} but {held} over "
            f"{_shown(tuple(layout.pc_range))}"
        )
    if tuple(g.occ_shape) != tuple(layout.grid):
        raise ConfigError(
            f"grid: the config's GT grid {g.occ_shape} (grid.pc_range / grid.occ_voxel_size) "
            f"but {held} on a {layout.grid} grid"
        )


def data_grid(data: str | Path, split: str) -> tuple[str, SparseLayout] | None:
    """(``grid.dataset``, GT grid) of the split's data: its index's ``gt_layout``, or
    SemanticKITTI's grid for a sequences/ root; None when the split is not there (the
    dataset's own error names it when it is opened)."""
    root = Path(data)
    index = root / f"index_{split}.json"
    if index.is_file():
        layout = load_index(index).gt_layout
        if layout not in GT_LAYOUTS:
            return None  # the dataset names the unknown layout
        return ("occ3d" if layout == "occ3d" else "nuscenes"), GT_LAYOUTS[layout]
    if (root / "sequences").is_dir():
        return "kitti", KITTI_LAYOUT
    return None


def data_grid_overrides(cfg: CoOccConfig, data: str | Path, split: str) -> list[str]:
    """The ``key=value`` overrides that put ``cfg`` on the grid of the split's GT
    (dataset, classes, voxel size, range), the LiDAR voxel scaled with the GT voxel so the
    model keeps its proportions — or the GT voxel itself where that would make a LiDAR
    grid larger than the config's (SemanticKITTI's 0.2 m from tiny-synth's 0.5 m: 0.1 m
    would be 16.7 M voxels); none when it already fits or the data is not found."""
    found = data_grid(data, split)
    if found is None:
        return []
    dataset, layout = found
    g = cfg.grid
    fits = (
        g.dataset == dataset and g.num_classes == layout.num_classes
        and math.isclose(g.occ_voxel_size, layout.voxel_size, rel_tol=1e-6)
        and all(math.isclose(a, b, abs_tol=1e-6) for a, b in zip(g.pc_range, layout.pc_range,
                                                                   strict=True))
    )  # fmt: skip
    if fits:
        return []
    lidar_voxel = round(cfg.lidar.voxel_size * layout.voxel_size / g.occ_voxel_size, 6)
    if _cells(layout.pc_range, lidar_voxel) > _cells(g.pc_range, cfg.lidar.voxel_size):
        lidar_voxel = layout.voxel_size  # a finer grid than the preset's: the GT voxel
    return [
        f"grid.dataset={dataset}", f"grid.num_classes={layout.num_classes}",
        f"grid.occ_voxel_size={layout.voxel_size:g}",
        f"grid.pc_range=[{','.join(f'{v:g}' for v in layout.pc_range)}]",
        f"lidar.voxel_size={lidar_voxel:g}",
    ]  # fmt: skip


def _cells(pc_range: tuple[float, ...], voxel: float) -> int:
    """Voxels of a grid of ``voxel`` metres over ``pc_range``."""
    return math.prod(round((pc_range[a + 3] - pc_range[a]) / voxel) for a in range(3))
