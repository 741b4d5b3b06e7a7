"""Naive reference implementations the kernels are tested against: loops written for
obviousness, not speed."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
from benchmarks.marcher import first_hit_loop


def f32_distance(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The documented distance: float32 x, y, z sum of squares, correctly rounded sqrt."""
    d = q[None, :].astype(np.float32) - r.astype(np.float32)
    s = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    return np.sqrt(s.astype(np.float64)).astype(np.float32)


def knn_brute_force(queries, refs, k, radius, query_batch=None, ref_batch=None):
    """For each query: all refs within radius, sorted by (distance, index), first k."""
    r32 = np.float32(radius)
    idx = np.full((len(queries), k), -1, dtype=np.int64)
    dist = np.full((len(queries), k), np.inf, dtype=np.float32)
    for i, q in enumerate(queries):
        d = f32_distance(q, refs) if len(refs) else np.zeros(0, np.float32)
        ok = d <= r32
        if query_batch is not None:
            ok &= ref_batch == query_batch[i]
        cand = np.nonzero(ok)[0]
        order = sorted(cand.tolist(), key=lambda j: (d[j], j))[:k]
        idx[i, : len(order)] = order
        dist[i, : len(order)] = d[order]
    return idx, dist


def voxelize_loop(points, voxel_size, pc_range, batch=None, max_points=None, max_voxels=None):
    """Per-point loop: voxel index in float32 arithmetic, dict of members in input order."""
    lo = np.asarray(pc_range[:3], dtype=np.float32)
    vs = np.asarray(voxel_size, dtype=np.float32)
    dims = [math.floor((pc_range[a + 3] - pc_range[a]) / voxel_size[a] + 0.5) for a in range(3)]
    members: dict[tuple[int, int, int, int], list[int]] = defaultdict(list)
    for i, p in enumerate(points):
        f = np.floor((p[:3].astype(np.float32) - lo) / vs)
        if all(0 <= f[a] < dims[a] for a in range(3)):
            b = 0 if batch is None else int(batch[i])
            members[(b, int(f[0]), int(f[1]), int(f[2]))].append(i)
    keys = sorted(members)
    if max_voxels is not None and len(keys) > max_voxels:
        by_first = sorted(keys, key=lambda key: members[key][0])[:max_voxels]
        keys = sorted(by_first)
    out = []
    for key in keys:
        m = members[key]
        if max_points is not None:
            m = m[:max_points]
        feats = points[m].astype(np.float64)
        out.append(
            {
                "batch": key[0],
                "coords": key[1:],
                "members": m,
                "mean": (feats.sum(0) / len(m)).astype(np.float32),
                "max": points[m].max(0),
            }
        )
    return out, dims


def ray_loop(intrinsics, cam_to_lidar, image_size, downsample, n_samples, near, far, post=None):
    """Per-pixel ray maths in float64: pixel centre → camera ray → LiDAR-frame samples."""
    n = intrinsics.shape[0]
    hd, wd = image_size[0] // downsample, image_size[1] // downsample
    depths = near + (far - near) * np.arange(n_samples) / (n_samples - 1)
    pts = np.zeros((n, hd, wd, n_samples, 3))
    deltas = np.zeros((n, hd, wd, n_samples))
    for c in range(n):
        proj = intrinsics[c].astype(np.float64)
        if post is not None:
            proj = post[c].astype(np.float64) @ proj
        inv = np.linalg.inv(proj)
        rot = cam_to_lidar[c, :3, :3].astype(np.float64)
        t = cam_to_lidar[c, :3, 3].astype(np.float64)
        for i in range(hd):
            for j in range(wd):
                u = j * downsample + (downsample - 1) / 2
                v = i * downsample + (downsample - 1) / 2
                ray = inv @ np.array([u, v, 1.0])
                ray = ray / ray[2]
                for s, z in enumerate(depths):
                    pts[c, i, j, s] = t + rot @ (ray * z)
                step = (far - near) / (n_samples - 1)
                deltas[c, i, j] = step * np.linalg.norm(rot @ ray)
    return depths, pts, deltas


def ray_iou_loop(pairs, num_classes, thresholds, directions, voxel_size, pc_range):
    """RayIoU over (prediction, gt, origins) triples, every ray marched by
    :func:`first_hit_loop`. Returns (T, num_classes) IoU (NaN where a class is absent)."""
    gt_n = np.zeros(num_classes + 1)
    pred_n = np.zeros(num_classes + 1)
    tp = np.zeros((len(thresholds), num_classes + 1))
    for pred, gt, origins in pairs:
        for o in origins:
            for d in directions:
                g, gd = first_hit_loop(gt, o, d, voxel_size, pc_range)
                if g == 0 or g > num_classes:
                    continue
                p, pd = first_hit_loop(pred, o, d, voxel_size, pc_range)
                p = 0 if p > num_classes else p
                gt_n[g] += 1
                pred_n[p] += 1
                for i, tau in enumerate(thresholds):
                    if p == g and abs(pd - gd) < tau:
                        tp[i, g] += 1
    union = (gt_n + pred_n)[None, 1:] - tp[:, 1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp[:, 1:] / union, np.nan)
