"""Evaluation: confusion matrices over a dataset (whole grid and the paper's range boxes),
the per-class table, robustness to miscalibration, test-time input ablations
(:data:`ABLATIONS`), and the trivial baseline.

Range boxes: the paper reports 25 m, 50 m and 100 m boxes around the ego on the
100 m × 100 m nuScenes grid; on any grid we keep the same fractions (¼, ½, 1) of the
range, shrunk towards the ego at the origin, over the full height.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from rich.table import Table
from torch import nn

from coocc.config import CoOccConfig, GridConfig
from coocc.data.batch import Batch, collate, to_device
from coocc.data.build import Dataset, open_dataset
from coocc.data.datasets import IMAGENET_MEAN, NuScenesOccupancy
from coocc.data.degrade import Degradation
from coocc.data.geometry import perturb_pose
from coocc.data.labels import IGNORE, class_names
from coocc.distributed import DistInfo, all_sum
from coocc.metrics import ConfusionMatrix, RayIoU, query_origins

RANGE_FRACTIONS = (0.25, 0.5, 1.0)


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
    range box, and with ``ray_iou`` RayIoU (:mod:`coocc.metrics.ray_iou`) from each
    sample's ``meta["ray_gt"]`` (unmasked GT) and ``meta["ray_origins"]``; :meth:`results`
    reduces across ranks."""

    def __init__(
        self,
        num_classes: int,
        shape: Sequence[int],
        voxel_size: float,
        pc_range: Sequence[float],
        *,
        ray_iou: bool = False,
    ) -> None:
        self.num_classes = num_classes
        self.voxel_size, self.pc_range = voxel_size, tuple(pc_range)
        self.masks = range_masks(shape, voxel_size, pc_range)
        self.matrices = {"all": ConfusionMatrix(num_classes)} | {
            k: ConfusionMatrix(num_classes) for k in self.masks
        }
        self.rays = RayIoU(num_classes) if ray_iou else None

    @classmethod
    def for_grid(cls, grid: GridConfig, *, ray_iou: bool = False) -> Evaluator:
        """An evaluator of the config's GT grid (classes, shape, voxel size, range)."""
        return cls(
            grid.num_classes, grid.occ_shape, grid.occ_voxel_size, grid.pc_range, ray_iou=ray_iou
        )

    def update(
        self,
        prediction: torch.Tensor | np.ndarray,
        target: torch.Tensor | np.ndarray,
        metas: Sequence[dict[str, Any]] = (),
    ) -> None:
        if self.rays is not None:
            if len(metas) != (1 if prediction.ndim == 3 else len(prediction)):
                raise ValueError("argument 'metas': RayIoU needs each sample's meta")
            volumes = [prediction] if prediction.ndim == 3 else list(prediction)
            for volume, meta in zip(volumes, metas, strict=True):
                self.rays.update(
                    torch.as_tensor(volume).to(torch.uint8), meta["ray_gt"], meta["ray_origins"],
                    voxel_size=self.voxel_size, pc_range=self.pc_range,
                )  # fmt: skip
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
        if self.rays is not None:
            r = self.rays
            if info is not None:  # sum the counts over ranks before dividing
                r = RayIoU(self.num_classes, r.thresholds)
                r.gt_rays = all_sum(self.rays.gt_rays, info)
                r.pred_rays = all_sum(self.rays.pred_rays, info)
                r.true_positive = all_sum(self.rays.true_positive, info)
                sums = all_sum(
                    np.array(
                        [self.rays.depth_error_sum, self.rays.depth_error_count,
                         self.rays.rays, self.rays.pred_missed], np.float64,
                    ), info,
                )  # fmt: skip
                r.depth_error_sum = float(sums[0])
                r.depth_error_count, r.rays, r.pred_missed = (int(v) for v in sums[1:])
            labels = names or [str(i) for i in range(1, self.num_classes + 1)]
            out["ray_iou"] = r.result(labels)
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


ABLATIONS = ("images", "cameras", "lidar")
"""Test-time input ablations (:func:`ablate_batch`, ``coocc eval --ablate``)."""


class AblationError(ValueError):
    """An ablation that cannot apply: it takes away an input the model has no branch for,
    or there are too few cameras to swap images among."""

    def __init__(self, ablate: str, reason: str) -> None:
        self.ablate, self.reason = ablate, reason
        super().__init__(f"ablate {ablate!r}: {reason}")


def _check_name(ablate: str) -> None:
    if ablate not in ABLATIONS:
        raise ValueError(f"argument 'ablate': unknown {ablate!r}; choose from {list(ABLATIONS)}")


def check_ablation(ablate: str, cfg: CoOccConfig) -> None:
    """A ValueError naming 'ablate' unless ``ablate`` is one of :data:`ABLATIONS`; an
    :class:`AblationError` if it takes away an input the model of ``cfg`` does not read,
    or (``cameras``) the data has one camera only."""
    _check_name(ablate)
    if ablate == "lidar" and not cfg.lidar.enabled:
        raise AblationError(
            ablate, "the model has no LiDAR branch (lidar.enabled = false); it reads no points"
        )
    if ablate in ("images", "cameras") and not cfg.camera.enabled:
        raise AblationError(
            ablate, "the model has no camera branch (camera.enabled = false); it reads no images"
        )
    if ablate == "cameras" and cfg.grid.dataset == "kitti":
        raise AblationError(
            ablate, "SemanticKITTI has one camera: there is no other camera's image to give it"
        )


def camera_derangement(n: int, seed: int) -> np.ndarray:
    """(n,) int64 permutation without a fixed point, the same for every call with these
    arguments: under the ``cameras`` ablation camera j is given the image of camera
    ``perm[j]`` != j."""
    if n < 2:
        raise AblationError(
            "cameras", f"swapping images needs at least 2 cameras per sample, got {n}"
        )
    rng = np.random.default_rng([seed, n])
    while True:  # a random permutation is a derangement with probability ~1/e
        perm = rng.permutation(n)
        if (perm != np.arange(n)).all():
            return perm


def ablate_batch(batch: Batch, ablate: str, seed: int = 0) -> Batch:
    """A copy of the (B, N cameras) batch with one input taken away; the input batch is
    not changed.

    - ``images``: ``images`` all zeros (the ImageNet-normalised mean image) and
      ``images_raw`` that mean colour, so the cameras show nothing.
    - ``cameras``: every sample's images permuted among its cameras by
      :func:`camera_derangement` (``images[b, j]`` ← ``images[b, perm[j]]``, also
      ``images_raw``), while the calibration (intrinsics, poses, augmentation) stays: the
      model is told the wrong geometry for every image.
    - ``lidar``: no points (``points`` (0, F), ``points_batch`` and ``points_beam`` (0,),
      dtypes kept), and
      no projected LiDAR ``depth`` (zeros).
    """
    _check_name(ablate)
    out = dict(batch)
    if ablate == "images":
        out["images"] = torch.zeros_like(batch["images"])
        if "images_raw" in batch:
            mean = torch.from_numpy(IMAGENET_MEAN).to(batch["images_raw"])
            out["images_raw"] = mean.view(3, 1, 1).expand_as(batch["images_raw"]).clone()
    elif ablate == "cameras":
        perm = torch.from_numpy(camera_derangement(batch["images"].shape[1], seed))
        out["images"] = batch["images"][:, perm]
        if "images_raw" in batch:
            out["images_raw"] = batch["images_raw"][:, perm]
    else:
        out["points"] = batch["points"][:0]
        out["points_batch"] = batch["points_batch"][:0]
        out["points_beam"] = batch["points_beam"][:0]
        out["depth"] = torch.zeros_like(batch["depth"])
    return cast(Batch, out)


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
    ablate: str | None = None,
    degrade: Degradation | None = None,
) -> Evaluator:
    """Runs the model in eval mode over the batches, accumulating into ``evaluator``.
    ``miscalib`` = (rotation deg, translation cm) noise on the calibration at test time;
    ``ablate`` one of :data:`ABLATIONS` applied to every batch (:func:`ablate_batch`);
    ``degrade`` a sensor degradation (:mod:`coocc.data.degrade`), its noise drawn from a
    generator of its own so the calibration noise is the same with and without it.
    The model is given the whole batch: in eval mode it does not look at the GT."""
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(seed)
    degrade_rng = np.random.default_rng([seed, 1])
    try:
        for batch in batches:
            if miscalib[0] > 0 or miscalib[1] > 0:
                batch = perturb_batch_calibration(batch, rng, *miscalib)
            if ablate is not None:
                batch = ablate_batch(batch, ablate, seed)
            if degrade is not None:
                batch = degrade.apply(batch, degrade_rng)
            target = batch["occupancy"]
            with torch.autocast(device.type, enabled=amp and device.type == "cuda"):
                logits = model(to_device(batch, device)).logits
            evaluator.update(logits.argmax(1), target, batch["meta"])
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
    ablate: str | None = None,
    degrade: Degradation | None = None,
    info: DistInfo | None = None,
    ray_iou: bool = False,
) -> dict[str, Any]:
    """:meth:`Evaluator.results` of ``model`` over ``ds``, one sample a batch. Under DDP
    (``info``) each rank takes every ``world_size``-th sample and the counts are summed.
    ``ds`` must require GT (:func:`coocc.data.build.open_dataset`'s default): a sample
    without it would be skipped, not scored. ``ablate``: one of :data:`ABLATIONS`, checked
    against the model's branches first (:func:`check_ablation`); ``degrade``: a sensor
    degradation (:func:`evaluate`). ``ray_iou``: also RayIoU (nuScenes-layout data), cast
    from the LiDAR positions of each sample's scene frames through its unmasked GT."""
    if not ds.require_gt:
        raise ValueError("argument 'ds': opened with require_gt=False; evaluation needs GT")
    if ablate is not None:
        check_ablation(ablate, cfg)
    if degrade is not None and degrade.sensor == "camera" and cfg.camera.input == "oracle":
        raise AblationError(
            degrade.name, "the oracle camera's input is classes, not an image to darken or noise"
        )
    if ray_iou and not isinstance(ds, NuScenesOccupancy):
        raise ValueError("argument 'ray_iou': RayIoU needs a nuScenes-layout dataset (poses)")
    evaluator = Evaluator.for_grid(cfg.grid, ray_iou=ray_iou)
    rank, world = (info.rank, info.world_size) if info is not None else (0, 1)
    batches = (
        collate([_with_rays(ds, i, cfg) if ray_iou else ds[i]]) for i in range(rank, len(ds), world)
    )
    evaluate(
        model, batches, evaluator, device,
        amp=cfg.optim.amp, miscalib=miscalib, seed=seed, ablate=ablate, degrade=degrade,
    )  # fmt: skip
    return evaluator.results(info, class_names(cfg.grid.dataset))


def _with_rays(ds: Dataset, i: int, cfg: CoOccConfig) -> Any:
    """Sample i with RayIoU's inputs in its meta: the GT without a visibility mask (RayIoU
    uses none) and the ray origins (:func:`coocc.metrics.query_origins`)."""
    assert isinstance(ds, NuScenesOccupancy)  # score_model checked
    sample = ds[i]
    meta = {
        **sample["meta"],
        "ray_gt": ds.occupancy(i, mask="none"),
        "ray_origins": query_origins(ds.frame_origins(i), cfg.grid.pc_range),
    }
    return {**sample, "meta": meta}


def _signed(points: float) -> str:
    """``+1.2`` / ``−1.2`` (a minus sign, not a hyphen), one decimal."""
    shown = round(points, 1)
    return f"{'−' if shown < 0 else '+'}{abs(shown):.1f}"


def ablation_line(ablate: str, ablated: dict[str, Any], reference: dict[str, Any]) -> str:
    """``ablate images: mIoU 12.3 (Δ −4.5) geometry IoU 30.1 (Δ −2.0)``: the ablated
    :meth:`Evaluator.results` beside the unablated ``reference``, in percent."""
    a, r = ablated["all"], reference["all"]
    miou, iou = 100 * a["miou"], 100 * a["geometry_iou"]
    d_miou, d_iou = miou - 100 * r["miou"], iou - 100 * r["geometry_iou"]
    return (
        f"ablate {ablate}: mIoU {miou:.1f} (Δ {_signed(d_miou)}) "
        f"geometry IoU {iou:.1f} (Δ {_signed(d_iou)})"
    )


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
        if key not in ("all", "ray_iou"):
            table.add_row(
                f"mIoU / IoU @ {key}",
                f"{100 * entry['miou']:.1f} / {100 * entry['geometry_iou']:.1f}",
            )
    if "ray_iou" in results:
        r = results["ray_iou"]
        for key in ("ray_iou", *(k for k in r if k.startswith("ray_iou@"))):
            shown = key.replace("ray_iou", "RayIoU").replace("@", " @ ")
            table.add_row(shown + (" m" if "@" in key else ""), f"{100 * r[key]:.1f}")
    return table
