"""RayIoU (SparseOcc, Liu et al. 2024): occupancy scored along query rays instead of per
voxel, so a thick surface is not rewarded (docs/design.md §9).

Query rays leave the LiDAR origins of the current frame and of up to 7 other frames of the
same scene (expressed in the current grid frame) in a fixed LiDAR-like pattern: 360
azimuths (1° apart) × 39 pitches from −45° to about +12.5°. Each ray is cast through the
ground truth and through the prediction to the first occupied voxel; its depth is the
distance to where the ray *leaves* that voxel (as SparseOcc's caster reports it), its class
that voxel's label. Only rays whose GT hit is a class count (free or an IGNORE voxel: the
ray is dropped). For a threshold τ a ray is a true positive of class c when both hits are c
and their depths differ by less than τ; per class ``IoU = TP / (GT rays + predicted rays −
TP)`` accumulated over the whole data set, RayIoU@τ the mean over the classes that appear,
RayIoU the mean over τ ∈ {1, 2, 4} m.

Volumes are coocc labels: (X, Y, Z) uint8, 0 free, 1..N classes, 255 ignore. The casting
is :func:`coocc.ops.raycast`: Rust for numpy arrays and CPU tensors, its torch twin for
CUDA tensors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from coocc.labels import FREE, IGNORE
from coocc.ops import raycast

THRESHOLDS = (1.0, 2.0, 4.0)
MAX_ORIGINS = 8
ORIGIN_MARGIN = 1.0  # metres inside the grid's x/y bounds (SparseOcc: |x|, |y| < 39 on ±40)


def query_directions() -> np.ndarray:
    """(14040, 3) float32 unit directions, pitch-major (39 pitches × 360 azimuths).

    The pitches are SparseOcc's: −atan(1 / n) for n = 1..10 (−45° … −5.7°), then steps of
    the last spacing while below 0.21 rad (the nuScenes LiDAR's upper field of view).
    """
    pitch = [-(math.pi / 2 - math.atan(k + 1)) for k in range(10)]
    step = pitch[-1] - pitch[-2]
    while pitch[-1] < 0.21:
        pitch.append(pitch[-1] + step)
    p = np.asarray(pitch, np.float64)[:, None]
    a = np.deg2rad(np.arange(0, 360, 1, dtype=np.float64))[None, :]
    d = np.stack(
        [np.cos(p) * np.cos(a), np.cos(p) * np.sin(a), np.sin(p) * np.ones_like(a)], axis=-1
    )
    return d.reshape(-1, 3).astype(np.float32)


def query_origins(
    frame_origins: np.ndarray,
    pc_range: Sequence[float],
    *,
    max_origins: int = MAX_ORIGINS,
    margin: float = ORIGIN_MARGIN,
) -> np.ndarray:
    """The ray origins of one sample: (T, 3) LiDAR positions of the scene's frames in the
    current grid frame, in time order (the current frame's among them), kept when their x
    and y lie more than ``margin`` inside the grid, then at most ``max_origins`` of them
    chosen evenly over that order (first and last included), as SparseOcc does.

    Returns (K, 3) float32, K ≤ max_origins.
    """
    o = np.asarray(frame_origins, np.float64).reshape(-1, 3)
    lo, hi = np.asarray(pc_range[:2], np.float64), np.asarray(pc_range[3:5], np.float64)
    keep = ((o[:, :2] > lo + margin) & (o[:, :2] < hi - margin)).all(axis=1)
    o = o[keep]
    if len(o) > max_origins:
        o = o[np.round(np.linspace(0, len(o) - 1, max_origins)).astype(np.int64)]
    return o.astype(np.float32)


def first_hits(
    volume: np.ndarray | torch.Tensor,
    origins: np.ndarray | torch.Tensor,
    directions: np.ndarray | torch.Tensor,
    *,
    voxel_size: Sequence[float] | float,
    pc_range: Sequence[float],
    engine: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """Every direction cast from every origin (origin-major) to its first non-free voxel.

    The rays are cast where ``volume`` lives (Rust for numpy and CPU tensors, the torch
    twin on CUDA; ``engine`` as in :func:`coocc.ops.raycast`); the hits come back to the
    CPU. Returns ``(label, depth)``: (K·R,) int64 label (0 when the ray leaves the grid)
    and float64 metres to the hit voxel's exit face (+inf on a miss).
    """
    o = np.asarray(torch.as_tensor(origins).cpu(), np.float32).reshape(-1, 3)
    d = np.asarray(torch.as_tensor(directions).cpu(), np.float32).reshape(-1, 3)
    ray_o = np.repeat(o, len(d), axis=0)
    ray_d = np.tile(d, (len(o), 1))
    if isinstance(volume, torch.Tensor):  # cast where it lives
        on = volume.device
        hits = raycast(
            volume, torch.from_numpy(ray_o).to(on), torch.from_numpy(ray_d).to(on),
            voxel_size=voxel_size, pc_range=pc_range, engine=engine,
        )  # fmt: skip
        label, voxel = hits.label.cpu().numpy(), hits.voxel.cpu().numpy()
    else:
        found = raycast(
            np.asarray(volume), ray_o, ray_d, voxel_size=voxel_size, pc_range=pc_range,
            engine=engine,
        )  # fmt: skip
        label, voxel = found.label, found.voxel
    vs = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,))
    lo = np.asarray(pc_range[:3], np.float64)
    unit = ray_d.astype(np.float64)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    far_face = lo + (voxel.astype(np.float64) + (unit > 0)) * vs
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = np.where(unit == 0, np.inf, (far_face - ray_o.astype(np.float64)) / unit)
    hit = label != 0
    depth = np.where(hit, t_axis.min(axis=1), np.inf)
    return label.astype(np.int64), depth


class RayIoU:
    """Accumulates RayIoU over samples (classes 1..``num_classes``); ``engine`` picks the
    ray caster as in :func:`coocc.ops.raycast`."""

    def __init__(
        self, num_classes: int, thresholds: Sequence[float] = THRESHOLDS, engine: str = "auto"
    ) -> None:
        if num_classes < 1:
            raise ValueError(f"argument 'num_classes': expected >= 1, got {num_classes}")
        if not thresholds or any(not t > 0 for t in thresholds):
            raise ValueError(f"argument 'thresholds': expected positive metres, got {thresholds}")
        self.num_classes = num_classes
        self.engine = engine
        self.thresholds = tuple(float(t) for t in thresholds)
        k = num_classes + 1
        self.gt_rays = np.zeros(k, np.int64)
        self.pred_rays = np.zeros(k, np.int64)
        self.true_positive = np.zeros((len(self.thresholds), k), np.int64)
        self.rays = 0
        self.pred_missed = 0
        self.depth_error_sum = 0.0
        self.depth_error_count = 0
        self._directions = query_directions()

    def update(
        self,
        prediction: np.ndarray | torch.Tensor,
        target: np.ndarray | torch.Tensor,
        origins: np.ndarray | torch.Tensor,
        *,
        voxel_size: Sequence[float] | float,
        pc_range: Sequence[float],
        directions: np.ndarray | None = None,
    ) -> None:
        """Adds one sample: (X, Y, Z) uint8 prediction and GT on the grid of ``voxel_size``
        and ``pc_range``, (K, 3) origins in that grid's frame (:func:`query_origins`)."""
        if tuple(prediction.shape) != tuple(target.shape):
            raise ValueError(
                f"argument 'prediction': shape {tuple(prediction.shape)} != target "
                f"{tuple(target.shape)}"
            )
        dirs = self._directions if directions is None else directions
        for name, volume in (("prediction", prediction), ("target", target)):
            if volume.dtype not in (np.uint8, torch.uint8):
                raise TypeError(f"argument '{name}': expected a uint8 label volume")
        top = int(prediction.max())
        if top > self.num_classes and top != IGNORE:
            raise ValueError(f"argument 'prediction': label {top} above {self.num_classes}")
        gt_label, gt_depth = first_hits(
            target, origins, dirs, voxel_size=voxel_size, pc_range=pc_range, engine=self.engine
        )
        pred_label, pred_depth = first_hits(
            prediction, origins, dirs, voxel_size=voxel_size, pc_range=pc_range, engine=self.engine
        )
        valid = (gt_label != FREE) & (gt_label != IGNORE) & (gt_label <= self.num_classes)
        g, p, gd, pd = gt_label[valid], pred_label[valid], gt_depth[valid], pred_depth[valid]
        p = np.where(p > self.num_classes, FREE, p)  # an IGNORE prediction hits no class
        k = self.num_classes + 1
        self.gt_rays += np.bincount(g, minlength=k)[:k]
        self.pred_rays += np.bincount(p, minlength=k)[:k]
        same = g == p
        error = np.abs(pd - gd)
        for i, tau in enumerate(self.thresholds):
            self.true_positive[i] += np.bincount(g[same & (error < tau)], minlength=k)[:k]
        self.rays += int(valid.sum())
        predicted = p != FREE
        self.pred_missed += int((~predicted).sum())
        self.depth_error_sum += float(error[predicted].sum())
        self.depth_error_count += int(predicted.sum())

    def iou(self) -> np.ndarray:
        """(T, N) IoU per threshold and class 1..N; NaN for a class no ray saw in the GT
        or the prediction."""
        tp = self.true_positive[:, 1:].astype(np.float64)
        union = (self.gt_rays + self.pred_rays)[1:][None, :] - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, tp / union, np.nan)

    def result(self, class_names: Sequence[str] | None = None) -> dict[str, Any]:
        """``ray_iou`` (mean over thresholds), ``ray_iou@τ`` per threshold, ``per_class``
        (name → IoU per threshold), ``depth_error`` (mean |depth_pred − depth_gt| in metres
        over the counted rays whose prediction hits a class), ``rays`` and
        ``pred_missed`` (counted rays the prediction lets through). Values are fractions."""
        iou = self.iou()

        def mean(values: np.ndarray) -> float:
            return float(np.nanmean(values)) if np.isfinite(values).any() else math.nan

        names = list(class_names) if class_names is not None else [
            str(c) for c in range(1, self.num_classes + 1)
        ]  # fmt: skip
        if len(names) != self.num_classes:
            raise ValueError(
                f"argument 'class_names': {len(names)} names for {self.num_classes} classes"
            )
        out: dict[str, Any] = {"ray_iou": mean(iou)}
        for i, tau in enumerate(self.thresholds):
            out[f"ray_iou@{tau:g}"] = mean(iou[i])
        out["per_class"] = {
            name: [None if math.isnan(v) else float(v) for v in iou[:, c]]
            for c, name in enumerate(names)
        }
        out["depth_error"] = (
            self.depth_error_sum / self.depth_error_count if self.depth_error_count else math.nan
        )
        out["rays"] = self.rays
        out["pred_missed"] = self.pred_missed
        return out
