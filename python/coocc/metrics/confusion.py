"""Occupancy metrics from an accumulated confusion matrix (docs/design.md §3): label 255 is
ignored, mIoU averages classes 1..N (free excluded), geometry IoU is occupied (≥ 1) vs free.
"""

from __future__ import annotations

import numpy as np
import torch

from coocc.labels import IGNORE


class ConfusionMatrix:
    """(K, K) counts, rows = ground truth, columns = prediction, K = num_classes + 1."""

    def __init__(self, num_classes: int) -> None:
        self.k = num_classes + 1
        self.counts = np.zeros((self.k, self.k), dtype=np.int64)

    def update(
        self, prediction: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray
    ) -> None:
        p = np.asarray(prediction.cpu() if isinstance(prediction, torch.Tensor) else prediction)
        t = np.asarray(target.cpu() if isinstance(target, torch.Tensor) else target)
        if p.shape != t.shape:
            raise ValueError(f"argument 'prediction': shape {p.shape} != target {t.shape}")
        keep = t != IGNORE
        p, t = p[keep].astype(np.int64), t[keep].astype(np.int64)
        if p.size and (p.max() >= self.k or t.max() >= self.k or p.min() < 0 or t.min() < 0):
            raise ValueError(f"labels outside 0..{self.k - 1}")
        self.counts += np.bincount(t * self.k + p, minlength=self.k * self.k).reshape(
            self.k, self.k
        )

    def iou(self) -> np.ndarray:
        """(K,) IoU per class; NaN for a class absent from both GT and prediction."""
        tp = np.diag(self.counts).astype(np.float64)
        union = self.counts.sum(0) + self.counts.sum(1) - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, tp / union, np.nan)

    def miou(self) -> float:
        """Mean IoU over classes 1..N that appear (in GT or prediction)."""
        vals = self.iou()[1:]
        return float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")

    def geometry_iou(self) -> float:
        occ_tp = self.counts[1:, 1:].sum()
        fp = self.counts[0, 1:].sum()
        fn = self.counts[1:, 0].sum()
        denom = occ_tp + fp + fn
        return float(occ_tp / denom) if denom else float("nan")
