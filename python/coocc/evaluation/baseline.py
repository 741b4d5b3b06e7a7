"""The trivial baseline: at every voxel, the label most frequent there in the training
set's GT, scored like a model (it tells what the layout alone scores)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from coocc.config import CoOccConfig
from coocc.data.build import open_dataset
from coocc.evaluation.evaluator import Evaluator
from coocc.evaluation.scores import Scores
from coocc.labels import IGNORE, class_names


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


def score_baseline(data: str | Path, fit_split: str, eval_split: str, cfg: CoOccConfig) -> Scores:
    """The :class:`Scores` of the trivial baseline (per-voxel most frequent label of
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
