"""Evaluation: confusion matrices over a dataset (whole grid and the paper's range boxes),
the per-class table, robustness to miscalibration, and the trivial baseline.

Range boxes: the paper reports 25 m, 50 m and 100 m boxes around the ego on the
100 m × 100 m nuScenes grid; on any grid we keep the same fractions (¼, ½, 1) of the
range, shrunk towards the ego at the origin, over the full height.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.table import Table
from torch import nn

from coocc.config import CoOccConfig, GridConfig
from coocc.data.batch import Batch, collate, to_device
from coocc.data.build import Dataset, open_dataset
from coocc.data.geometry import perturb_pose
from coocc.data.labels import IGNORE, KITTI_CLASSES, NUSCENES_CLASSES
from coocc.distributed import DistInfo, all_sum
from coocc.metrics import ConfusionMatrix

RANGE_FRACTIONS = (0.25, 0.5, 1.0)


def class_names(dataset: str) -> tuple[str, ...]:
    return KITTI_CLASSES if dataset == "kitti" else NUSCENES_CLASSES


def range_masks(
    shape: Sequence[int], voxel_size: float, pc_range: Sequence[float]
) -> dict[str, np.ndarray]:
    """{"25m": (X, Y, Z) bool, ...}: voxels whose centre lies in each box. The name is the
    box's side along x in metres (25 / 50 / 100 on the nuScenes grid)."""
    x0, y0, _, x1, y1, _ = pc_range
    cx = x0 + (np.arange(shape[0]) + 0.5) * voxel_size
    cy = y0 + (np.arange(shape[1]) + 0.5) * voxel_size
    out = {}
    for f in RANGE_FRACTIONS:
        inx = (cx >= f * x0) & (cx <= f * x1)
        iny = (cy >= f * y0) & (cy <= f * y1)
        box = inx[:, None, None] & iny[None, :, None]
        out[f"{f * (x1 - x0):g}m"] = np.broadcast_to(box, tuple(shape)).copy()
    return out


class Evaluator:
    """Accumulates predictions (B, X, Y, Z) against targets over the whole grid and each
    range box; :meth:`results` reduces across ranks."""

    def __init__(
        self, num_classes: int, shape: Sequence[int], voxel_size: float, pc_range: Sequence[float]
    ) -> None:
        self.num_classes = num_classes
        self.masks = range_masks(shape, voxel_size, pc_range)
        self.matrices = {"all": ConfusionMatrix(num_classes)} | {
            k: ConfusionMatrix(num_classes) for k in self.masks
        }

    @classmethod
    def for_grid(cls, grid: GridConfig) -> Evaluator:
        """An evaluator of the config's GT grid (classes, shape, voxel size, range)."""
        return cls(grid.num_classes, grid.occ_shape, grid.occ_voxel_size, grid.pc_range)

    def update(
        self, prediction: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray
    ) -> None:
        p = np.asarray(prediction.cpu() if isinstance(prediction, torch.Tensor) else prediction)
        t = np.asarray(target.cpu() if isinstance(target, torch.Tensor) else target)
        if p.ndim == 3:
            p, t = p[None], t[None]
        self.matrices["all"].update(p, t)
        for name, mask in self.masks.items():
            # Outside the box → ignored, so one confusion matrix per box.
            self.matrices[name].update(p, np.where(mask[None], t, IGNORE))

    def results(self, info: DistInfo | None = None, names: Sequence[str] = ()) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, cm in self.matrices.items():
            counts = all_sum(cm.counts, info) if info is not None else cm.counts
            reduced = ConfusionMatrix(self.num_classes)
            reduced.counts = counts
            entry: dict[str, Any] = {
                "miou": reduced.miou(),
                "geometry_iou": reduced.geometry_iou(),
            }
            if key == "all":
                ious = reduced.iou()[1:]
                labels = names or [str(i) for i in range(1, self.num_classes + 1)]
                entry["per_class"] = {
                    n: (None if np.isnan(v) else float(v))
                    for n, v in zip(labels, ious, strict=True)
                }
                entry["voxels"] = int(counts.sum())
            out[key] = entry
        return out


def perturb_batch_calibration(
    batch: Batch, rng: np.random.Generator, rot_deg: float, trans_cm: float
) -> Batch:
    """A copy of the batch whose cam_to_lidar has a random rotation / translation error per
    camera (the images stay as they are): the calibration the model is told is wrong."""
    poses = batch["cam_to_lidar"].numpy()
    noisy = np.stack(
        [[perturb_pose(p, rng, rot_deg, trans_cm) for p in sample] for sample in poses]
    )
    return {**batch, "cam_to_lidar": torch.from_numpy(noisy)}


@torch.no_grad()
def evaluate(
    model: nn.Module,
    batches: Iterable[Batch],
    evaluator: Evaluator,
    device: torch.device,
    *,
    amp: bool = False,
    miscalib: tuple[float, float] = (0.0, 0.0),
    seed: int = 0,
) -> Evaluator:
    """Runs the model in eval mode over the batches, accumulating into ``evaluator``.
    ``miscalib`` = (rotation deg, translation cm) noise on the calibration at test time.
    The model is given the whole batch: in eval mode it does not look at the GT."""
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(seed)
    try:
        for batch in batches:
            if miscalib[0] > 0 or miscalib[1] > 0:
                batch = perturb_batch_calibration(batch, rng, *miscalib)
            target = batch["occupancy"]
            with torch.autocast(device.type, enabled=amp and device.type == "cuda"):
                logits = model(to_device(batch, device)).logits
            evaluator.update(logits.argmax(1), target)
    finally:
        model.train(was_training)
    return evaluator


def score_model(
    model: nn.Module,
    ds: Dataset,
    cfg: CoOccConfig,
    device: torch.device,
    *,
    miscalib: tuple[float, float] = (0.0, 0.0),
    seed: int = 0,
    info: DistInfo | None = None,
) -> dict[str, Any]:
    """:meth:`Evaluator.results` of ``model`` over ``ds``, one sample a batch. Under DDP
    (``info``) each rank takes every ``world_size``-th sample and the counts are summed.
    ``ds`` must require GT (:func:`coocc.data.build.open_dataset`'s default): a sample
    without it would be skipped, not scored."""
    if not ds.require_gt:
        raise ValueError("argument 'ds': opened with require_gt=False; evaluation needs GT")
    evaluator = Evaluator.for_grid(cfg.grid)
    rank, world = (info.rank, info.world_size) if info is not None else (0, 1)
    batches = (collate([ds[i]]) for i in range(rank, len(ds), world))
    evaluate(model, batches, evaluator, device, amp=cfg.optim.amp, miscalib=miscalib, seed=seed)
    return evaluator.results(info, class_names(cfg.grid.dataset))


class ColumnModeBaseline:
    """The trivial baseline: at every voxel position, the label most frequent there in the
    training set's GT (the ignore label never counts; ties → the lower label)."""

    def __init__(self, num_classes: int, shape: Sequence[int]) -> None:
        self.k = num_classes + 1
        self.counts = np.zeros((*shape, self.k), dtype=np.int32)

    def add(self, occupancy: np.ndarray) -> None:
        valid = occupancy != IGNORE
        flat = np.flatnonzero(valid) * self.k + occupancy[valid].astype(np.int64)
        self.counts.reshape(-1)[:] += np.bincount(flat, minlength=self.counts.size).astype(np.int32)

    def prediction(self) -> np.ndarray:
        labels: np.ndarray = self.counts.argmax(axis=-1).astype(np.uint8)
        return labels


def score_baseline(
    data: str | Path, fit_split: str, eval_split: str, cfg: CoOccConfig
) -> dict[str, Any]:
    """:meth:`Evaluator.results` of the trivial baseline (per-voxel most frequent label of
    ``fit_split``'s GT) on ``eval_split``."""
    fit = open_dataset(data, fit_split, cfg, train=False)
    baseline = ColumnModeBaseline(cfg.grid.num_classes, cfg.grid.occ_shape)
    for i in range(len(fit)):
        baseline.add(fit.occupancy(i))
    guess = baseline.prediction()
    target = open_dataset(data, eval_split, cfg, train=False)
    evaluator = Evaluator.for_grid(cfg.grid)
    for i in range(len(target)):
        evaluator.update(guess, target.occupancy(i))
    return evaluator.results(names=class_names(cfg.grid.dataset))


def results_table(results: dict[str, Any], names: Sequence[str], title: str) -> Table:
    """The per-class IoU table in the dataset's class order, then the summary rows."""
    table = Table(title=title)
    table.add_column("class")
    table.add_column("IoU %", justify="right")
    for name in names:
        v = results["all"]["per_class"].get(name)
        table.add_row(name, "—" if v is None else f"{100 * v:.1f}")
    table.add_section()
    table.add_row("geometry IoU", f"{100 * results['all']['geometry_iou']:.1f}")
    table.add_row("mIoU", f"{100 * results['all']['miou']:.1f}")
    for key, entry in results.items():
        if key != "all":
            table.add_row(
                f"mIoU / IoU @ {key}",
                f"{100 * entry['miou']:.1f} / {100 * entry['geometry_iou']:.1f}",
            )
    return table
