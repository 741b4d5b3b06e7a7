"""Scoring: confusion matrices over a dataset (whole grid and the paper's range boxes) and
RayIoU, under a test-time :class:`~coocc.evaluation.condition.Condition`.

Range boxes: the paper reports 25 m, 50 m and 100 m boxes around the ego on the
100 m × 100 m nuScenes grid; on any grid we keep the same fractions (¼, ½, 1) of the
range, shrunk towards the ego at the origin, over the full height.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import nullcontext
from typing import Any

import numpy as np
import torch
from torch import nn

from coocc.config import CoOccConfig, GridConfig
from coocc.data.batch import Batch, collate, to_device
from coocc.data.build import Dataset
from coocc.data.datasets import NuScenesOccupancy
from coocc.distributed import DistInfo, all_sum
from coocc.evaluation.condition import CLEAN, Condition
from coocc.evaluation.perturbations import generator
from coocc.evaluation.scores import BoxScores, RayScores, Scores
from coocc.labels import IGNORE, class_names
from coocc.metrics import ConfusionMatrix, RayIoU, query_origins
from coocc.models.camera import reusing_image_features
from coocc.models.decoder import refinement_gate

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

    def results(self, info: DistInfo | None = None, names: Sequence[str] = ()) -> Scores:
        """The accumulated :class:`Scores`, the counts summed over ranks under DDP
        (``info``); ``names``: the class names (default "1".."N")."""
        labels = list(names) or [str(i) for i in range(1, self.num_classes + 1)]

        def reduced(cm: ConfusionMatrix) -> ConfusionMatrix:
            out = ConfusionMatrix(self.num_classes)
            out.counts = all_sum(cm.counts, info) if info is not None else cm.counts
            return out

        whole = reduced(self.matrices["all"])
        per_class = {
            n: (None if np.isnan(v) else float(v))
            for n, v in zip(labels, whole.iou()[1:], strict=True)
        }
        boxes = {}
        for key in self.masks:
            cm = reduced(self.matrices[key])
            boxes[key] = BoxScores(cm.miou(), cm.geometry_iou())
        return Scores(
            whole.miou(), whole.geometry_iou(), per_class, int(whole.counts.sum()), boxes,
            None if self.rays is None else self._ray_scores(info, labels),
        )  # fmt: skip

    def _ray_scores(self, info: DistInfo | None, labels: list[str]) -> RayScores:
        assert self.rays is not None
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
        return RayScores.from_json(r.result(labels))


@torch.no_grad()
def evaluate(
    model: nn.Module,
    batches: Iterable[Batch],
    evaluator: Evaluator,
    device: torch.device,
    *,
    condition: Condition = CLEAN,
    seed: int = 0,
    amp: bool = False,
) -> Evaluator:
    """Runs the model in eval mode over the batches, accumulating into ``evaluator``;
    every batch is first changed by the ``condition``'s perturbations in order, each
    drawing from its own stream of ``seed``
    (:func:`coocc.evaluation.perturbations.generator`), and the model runs with the
    condition's refinement gate when it names one. The model is given the whole batch: in
    eval mode it does not look at the GT."""
    evaluate_conditions(model, batches, [(condition, evaluator)], device, seed=seed, amp=amp)
    return evaluator


@torch.no_grad()
def evaluate_conditions(
    model: nn.Module,
    batches: Iterable[Batch],
    scoring: Sequence[tuple[Condition, Evaluator]],
    device: torch.device,
    *,
    seed: int = 0,
    amp: bool = False,
) -> None:
    """:func:`evaluate` of every (condition, evaluator) pair in one pass: each batch is
    read once and given to the model under each condition in turn, and the camera
    encoder's features are reused where a condition leaves the images as they are
    (:func:`coocc.models.camera.reusing_image_features`). Each condition's perturbations
    draw from their own streams, so every evaluator ends as :func:`evaluate` alone would
    leave it."""
    was_training = model.training
    model.eval()
    rngs = [[generator(p, seed) for p in c.perturbations] for c, _ in scoring]
    try:
        # One entry per condition: the images of a sample are compared only with the
        # same sample's (cleared between samples), each encoded once.
        with reusing_image_features(model, capacity=len(scoring)) as memo:
            for batch in batches:
                memo.clear()
                for (condition, evaluator), streams in zip(scoring, rngs, strict=True):
                    gate = condition.refine_threshold
                    with refinement_gate(model, gate) if gate is not None else nullcontext():
                        _score(model, batch, evaluator, device, condition, streams, amp)
    finally:
        model.train(was_training)


def _score(
    model: nn.Module,
    batch: Batch,
    evaluator: Evaluator,
    device: torch.device,
    condition: Condition,
    rngs: list[np.random.Generator],
    amp: bool,
) -> None:
    for p, rng in zip(condition.perturbations, rngs, strict=True):
        batch = p.apply(batch, rng)
    target = batch["occupancy"]
    with torch.autocast(device.type, enabled=amp and device.type == "cuda"):
        logits = model(to_device(batch, device)).logits
    evaluator.update(logits.argmax(1), target, batch["meta"])


def score_model(
    model: nn.Module,
    ds: Dataset,
    cfg: CoOccConfig,
    device: torch.device,
    condition: Condition = CLEAN,
    *,
    seed: int = 0,
    info: DistInfo | None = None,
    ray_iou: bool = False,
    on_sample: Callable[[], None] | None = None,
) -> Scores:
    """The :class:`Scores` of ``model`` over ``ds`` under ``condition``, one sample a
    batch. The condition is checked against the model first (a PerturbationError names
    a perturbation that cannot apply). Under DDP (``info``) each rank takes every
    ``world_size``-th sample and the counts are summed. ``ds`` must require GT
    (:func:`coocc.data.build.open_dataset`'s default): a sample without it would be
    skipped, not scored. ``ray_iou``: also RayIoU (nuScenes-layout data), cast from the
    LiDAR positions of each sample's scene frames through its unmasked GT. ``on_sample``
    is called after each sample is scored (a progress bar)."""
    (scores,) = score_conditions(
        model, ds, cfg, device, [condition], seed=seed, info=info, ray_iou=ray_iou,
        on_sample=on_sample,
    )  # fmt: skip
    return scores


def score_conditions(
    model: nn.Module,
    ds: Dataset,
    cfg: CoOccConfig,
    device: torch.device,
    conditions: Sequence[Condition],
    *,
    seed: int = 0,
    info: DistInfo | None = None,
    ray_iou: bool = False,
    on_sample: Callable[[], None] | None = None,
) -> list[Scores]:
    """:func:`score_model` under each of ``conditions`` (in their order), from one pass
    over ``ds`` (:func:`evaluate_conditions`): each sample is loaded once, and its images
    are encoded once for the conditions that do not change them (calibration errors,
    LiDAR degradations). Equal to scoring the conditions one by one. Every condition is
    checked first (the first PerturbationError is raised before anything is scored);
    ``on_sample`` is called once a sample is scored under all of them."""
    if not ds.require_gt:
        raise ValueError("argument 'ds': opened with require_gt=False; evaluation needs GT")
    for condition in conditions:
        condition.check(cfg)
    if ray_iou and not isinstance(ds, NuScenesOccupancy):
        raise ValueError("argument 'ray_iou': RayIoU needs a nuScenes-layout dataset (poses)")
    evaluators = [Evaluator.for_grid(cfg.grid, ray_iou=ray_iou) for _ in conditions]
    rank, world = (info.rank, info.world_size) if info is not None else (0, 1)

    def batches() -> Iterator[Batch]:
        for i in range(rank, len(ds), world):
            yield collate([_with_rays(ds, i, cfg) if ray_iou else ds[i]])
            if on_sample is not None:  # the sample above has been scored by now
                on_sample()

    evaluate_conditions(
        model, batches(), list(zip(conditions, evaluators, strict=True)), device, seed=seed,
        amp=cfg.optim.amp,
    )  # fmt: skip
    names = class_names(cfg.grid.dataset)
    return [e.results(info, names) for e in evaluators]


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
