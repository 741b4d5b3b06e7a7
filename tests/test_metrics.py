"""Metrics against an independent naive computation (ignore handling, empty classes)."""

import numpy as np
import pytest

from coocc.metrics import ConfusionMatrix


def naive(pred, gt, n):
    valid = gt != 255
    ious = []
    for c in range(1, n + 1):
        inter = np.sum((pred == c) & (gt == c) & valid)
        union = np.sum(((pred == c) | (gt == c)) & valid)
        if union:
            ious.append(inter / union)
    occ_p, occ_g = (pred > 0) & valid, (gt > 0) & valid
    geo = np.sum(occ_p & occ_g) / np.sum(occ_p | occ_g)
    return float(np.mean(ious)), float(geo)


def test_matches_naive_over_several_updates():
    rng = np.random.default_rng(0)
    cm = ConfusionMatrix(5)
    preds, gts = [], []
    for _ in range(3):
        gt = rng.integers(0, 5, (8, 8, 4))  # class 5 never appears: it is left out
        gt[rng.random(gt.shape) < 0.1] = 255
        pred = rng.integers(0, 5, (8, 8, 4))
        cm.update(pred, gt)
        preds.append(pred)
        gts.append(gt)
    miou, geo = naive(np.concatenate(preds), np.concatenate(gts), 5)
    assert cm.miou() == pytest.approx(miou) and cm.geometry_iou() == pytest.approx(geo)
    assert np.isnan(cm.iou()[5])


def test_ignored_voxels_do_not_count_and_bad_labels_are_refused():
    cm = ConfusionMatrix(2)
    cm.update(np.array([1, 2, 2]), np.array([1, 255, 2]))
    assert cm.miou() == 1.0 and cm.geometry_iou() == 1.0
    with pytest.raises(ValueError, match="labels outside"):
        cm.update(np.array([3]), np.array([1]))
    with pytest.raises(ValueError, match="'prediction'"):
        cm.update(np.array([1, 2]), np.array([1]))
