"""Evaluation pieces against independent naive computations: range boxes, the per-box
confusion matrices, the trivial baseline, calibration noise."""

import numpy as np
import pytest
import torch

from coocc.config import GridConfig
from coocc.evaluation import CalibrationError, ColumnModeBaseline, Evaluator, range_masks
from coocc.labels import IGNORE


def naive_iou(pred, gt, k, mask):
    """(miou over 1..K-1 present classes, geometry IoU) by explicit loops."""
    ious = []
    for c in range(1, k):
        tp = fp = fn = 0
        for p, g, m in zip(pred.ravel(), gt.ravel(), mask.ravel(), strict=True):
            if not m or g == IGNORE:
                continue
            tp += p == c and g == c
            fp += p == c and g != c
            fn += p != c and g == c
        if tp + fp + fn:
            ious.append(tp / (tp + fp + fn))
    occ_tp = occ_fp = occ_fn = 0
    for p, g, m in zip(pred.ravel(), gt.ravel(), mask.ravel(), strict=True):
        if not m or g == IGNORE:
            continue
        occ_tp += p > 0 and g > 0
        occ_fp += p > 0 and g == 0
        occ_fn += p == 0 and g > 0
    return float(np.mean(ious)), occ_tp / (occ_tp + occ_fp + occ_fn)


def test_range_boxes_are_the_paper_boxes_on_the_nuscenes_grid():
    masks = range_masks((200, 200, 16), 0.5, (-50, -50, -5, 50, 50, 3))
    assert list(masks) == ["25m", "50m", "100m"]
    # 25 m box: centres within ±12.5 m → 25 voxels each side of the ego.
    assert masks["25m"][:, :, 0].sum() == 50 * 50
    assert masks["50m"][:, :, 0].sum() == 100 * 100
    assert masks["100m"].all()
    assert masks["25m"][75, 75, 3] and not masks["25m"][74, 100, 3]
    # KITTI: the ego sits on the x = 0 edge; boxes shrink towards it.
    k = range_masks((256, 256, 32), 0.2, (0.0, -25.6, -2.0, 51.2, 25.6, 4.4))
    assert list(k) == ["12.8m", "25.6m", "51.2m"]
    assert k["12.8m"][:64, 96:160].all() and not k["12.8m"][64:].any()


def test_evaluator_matches_naive_loops_with_ignore_and_boxes():
    rng = np.random.default_rng(3)
    shape = (12, 10, 4)
    gt = rng.integers(0, 5, (2, *shape)).astype(np.uint8)
    gt[rng.random(gt.shape) < 0.1] = IGNORE
    pred = np.where(rng.random(gt.shape) < 0.6, gt, rng.integers(0, 5, gt.shape)).astype(np.uint8)
    pred[gt == IGNORE] = rng.integers(0, 5, int((gt == IGNORE).sum()))  # never counted
    ev = Evaluator(4, shape, 1.0, (-6, -5, 0, 6, 5, 4))
    ev.update(torch.from_numpy(pred), torch.from_numpy(gt))
    res = ev.results()
    for name, mask in [("all", np.ones(shape, bool)), *ev.masks.items()]:
        m = np.broadcast_to(mask, gt.shape)
        miou, iou = naive_iou(pred, gt, 5, m)
        box = res.box(name)
        assert box is not None
        assert box.miou == pytest.approx(miou)
        assert box.geometry_iou == pytest.approx(iou)
    assert res.voxels == int((gt != IGNORE).sum())


def test_evaluator_for_grid_takes_the_config_grid():
    grid = GridConfig(pc_range=(0.0, -4.0, -1.0, 8.0, 4.0, 1.0), occ_voxel_size=1.0, num_classes=3)
    ev = Evaluator.for_grid(grid)
    ref = Evaluator(3, (8, 8, 2), 1.0, grid.pc_range)
    assert ev.num_classes == 3 and list(ev.masks) == list(ref.masks) == ["2m", "4m", "8m"]
    for name, mask in ref.masks.items():
        np.testing.assert_array_equal(ev.masks[name], mask)


def test_empty_classes_are_left_out_of_the_mean():
    gt = np.zeros((1, 4, 4, 2), np.uint8)
    gt[0, :2] = 1
    pred = gt.copy()
    ev = Evaluator(3, (4, 4, 2), 1.0, (0, 0, 0, 4, 4, 2))
    ev.update(pred, gt)
    res = ev.results(names=("a", "b", "c"))
    assert res.miou == 1.0  # only class 1 is present
    assert res.per_class == {"a": 1.0, "b": None, "c": None}


def test_column_mode_baseline_is_the_per_voxel_mode():
    rng = np.random.default_rng(0)
    grids = [rng.integers(0, 4, (5, 4, 3)).astype(np.uint8) for _ in range(7)]
    grids[0][0, 0, 0] = IGNORE
    base = ColumnModeBaseline(3, (5, 4, 3))
    for g in grids:
        base.add(g)
    got = base.prediction()
    stack = np.stack(grids)
    for idx in np.ndindex(5, 4, 3):
        values = [v for v in stack[(slice(None), *idx)] if v != IGNORE]
        counts = np.bincount(values, minlength=4)
        assert got[idx] == int(np.argmax(counts))  # ties → the lower label


def test_calibration_noise_moves_only_the_poses():
    poses = torch.eye(4).repeat(2, 3, 1, 1)
    batch = {"cam_to_lidar": poses, "images": torch.zeros(2, 3, 3, 4, 4)}
    noisy = CalibrationError(2.0, 10.0).apply(batch, np.random.default_rng(0))  # type: ignore[arg-type]
    assert noisy["images"] is batch["images"]
    assert torch.equal(batch["cam_to_lidar"], poses)  # the input batch is untouched
    d = noisy["cam_to_lidar"] - poses
    assert d[..., :3, 3].abs().max() > 0.01 and d[..., :3, :3].abs().max() > 1e-3
    rot = noisy["cam_to_lidar"][..., :3, :3]
    eye = torch.eye(3).expand_as(rot)
    torch.testing.assert_close(rot @ rot.transpose(-1, -2), eye, atol=1e-5, rtol=0)
