"""coocc.ops against its peers on the docs/design.md §5 cases, in one process.

Run: ``make bench`` (or ``python -m benchmarks.kernels [--json PATH] [--quick]``).
Every row is a median wall time; ratios are peer time / coocc time measured in this same
run (> 1 means coocc is faster). Each peer's result is checked against coocc's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from benchmarks import cases
from benchmarks.harness import Report, Row, median_ms
from benchmarks.lss import bench_lss
from benchmarks.sparse import bench_sparse
from coocc import _native
from coocc.ops import Voxelizer, knn_radius, ray_samples, raycast, voxelize

console = Console(width=None if sys.stdout.isatty() else 180)


def finite_sorted(d: np.ndarray) -> np.ndarray:
    """Per-query distances as a comparable array (inf for missing)."""
    d = np.where(np.isfinite(d), d, np.inf).astype(np.float64)
    return np.sort(d, axis=1)


def same_distances(a: np.ndarray, b: np.ndarray, *, exact: bool) -> str:
    a, b = finite_sorted(a), finite_sorted(b)
    if a.shape != b.shape:
        return "shape differs"
    if exact:
        return "identical" if np.array_equal(a, b) else f"{int((a != b).sum())} differ"
    both = np.isfinite(a) & np.isfinite(b)
    if not np.array_equal(np.isfinite(a), np.isfinite(b)):
        return f"{int((np.isfinite(a) != np.isfinite(b)).sum())} in/out differ"
    close = np.allclose(a[both], b[both], rtol=1e-5, atol=1e-6)
    return "same (1e-5)" if close else "values differ"


# --- peers -------------------------------------------------------------------------------


def pykdtree_knn(q: np.ndarray, r: np.ndarray, k: int, radius: float) -> np.ndarray:
    from pykdtree.kdtree import KDTree

    dist, _ = KDTree(r).query(q, k=k, distance_upper_bound=radius * (1 + 1e-6))
    return dist.reshape(len(q), k)


def scipy_knn(q: np.ndarray, r: np.ndarray, k: int, radius: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(r).query(q, k=k, distance_upper_bound=radius * (1 + 1e-6), workers=-1)
    return np.asarray(dist).reshape(len(q), k)


def torch_brute_knn(q: np.ndarray, r: np.ndarray, k: int, radius: float) -> np.ndarray:
    """cdist + topk in query chunks; distances recomputed the kernels' way for checking."""
    tq, tr = torch.from_numpy(q), torch.from_numpy(r)
    out = []
    step = max(1, (1 << 26) // max(1, len(r)))  # keep each distance block near 256 MB
    for s in range(0, len(q), step):
        d = torch.cdist(tq[s : s + step], tr)
        vals, _ = torch.topk(d, k, dim=1, largest=False)
        out.append(torch.where(vals <= radius * (1 + 1e-6), vals, torch.inf))
    return torch.cat(out).numpy()


def numpy_dense_grid_knn(q: np.ndarray, r: np.ndarray, k: int, radius: float) -> np.ndarray:
    """The field's numpy approach for unique integer voxel coordinates: a dense table of
    ref ids and a gather over integer offsets in order of distance."""
    lo = np.minimum(q.min(0), r.min(0)).astype(np.int64)
    hi = np.maximum(q.max(0), r.max(0)).astype(np.int64)
    rr = int(np.floor(radius))
    shape = tuple(int(v) for v in (hi - lo + 1 + 2 * rr))
    table = np.full(shape, -1, dtype=np.int64)
    ri = r.astype(np.int64) - lo + rr
    table[ri[:, 0], ri[:, 1], ri[:, 2]] = np.arange(len(r))
    g = np.arange(-rr, rr + 1)
    off = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    od = np.sqrt((off.astype(np.float32) ** 2).sum(1))
    keep = od <= radius
    off, od = off[keep], od[keep]
    order = np.argsort(od, kind="stable")
    off, od = off[order], od[order]
    qi = q.astype(np.int64) - lo + rr
    hits = table[
        qi[:, None, 0] + off[None, :, 0],
        qi[:, None, 1] + off[None, :, 1],
        qi[:, None, 2] + off[None, :, 2],
    ]
    found = hits >= 0
    rank = np.cumsum(found, axis=1)
    dist = np.where(found & (rank <= k), od[None, :], np.inf)
    return np.sort(dist, axis=1)[:, :k].astype(np.float32)


def torch_unique_voxelize(points: torch.Tensor, vs: float, rng: list[float], dims):
    lo = torch.tensor(rng[:3])
    idx = torch.floor((points[:, :3] - lo) / vs).long()
    ok = ((idx >= 0) & (idx < torch.tensor(dims))).all(1)
    key = (idx[ok, 0] * dims[1] + idx[ok, 1]) * dims[2] + idx[ok, 2]
    uniq, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    sums = torch.zeros(len(uniq), points.shape[1]).index_add_(0, inverse, points[ok])
    return uniq, sums / counts[:, None]


def spconv_generator(vs: float, rng: list[float], f: int, max_points: int, max_voxels: int):
    from spconv.pytorch.utils import PointToVoxel

    return PointToVoxel(
        vsize_xyz=[vs] * 3,
        coors_range_xyz=rng,
        num_point_features=f,
        max_num_voxels=max_voxels,
        max_num_points_per_voxel=max_points,
        device=torch.device("cpu"),
    )


# --- jobs --------------------------------------------------------------------------------


def bench_knn(report: Report, repeat: int, quick: bool) -> None:
    for case in cases.KNN_CASES[:1] if quick else cases.KNN_CASES:
        bench_knn_case(report, case, repeat)


def bench_knn_case(report: Report, case: cases.KnnCase, repeat: int) -> None:
    q, r = cases.knn_inputs(case)
    k, rad = case.k, case.radius
    ours = knn_radius(q, r, k, rad)
    t_ours = median_ms(lambda: knn_radius(q, r, k, rad), repeat)
    base = report.add(Row("knn_radius", case.name, "coocc (auto → grid)", t_ours, 1.0, "reference"))
    ref_dist = ours.distances

    def add(
        impl: str,
        fn: Callable[[], np.ndarray],
        *,
        exact: bool,
        reps: int,
        scale: float = 1.0,
        n_q: int | None = None,
        note: str = "",
    ) -> Row:
        res = fn()
        t = median_ms(fn, reps) * scale
        expect = ref_dist if n_q is None else ref_dist[:n_q]
        return report.add(
            Row(
                "knn_radius",
                case.name,
                impl,
                t,
                t / base.median_ms,
                same_distances(res, expect, exact=exact),
                note,
            )
        )

    add(
        "coocc kdtree backend",
        lambda: knn_radius(q, r, k, rad, backend="kdtree").distances,
        exact=True,
        reps=repeat,
    )
    qs, rs = cases.knn_inputs(case, shuffled=True)
    shuffled = knn_radius(qs, rs, k, rad)
    t_sh = median_ms(lambda: knn_radius(qs, rs, k, rad), repeat)
    report.add(
        Row(
            "knn_radius",
            case.name,
            "coocc (shuffled input order)",
            t_sh,
            t_sh / base.median_ms,
            "n/a",
            f"{len(shuffled.indices)} queries",
        )
    )
    # The shuffled sets against pykdtree on the same sets: coocc sorts them first.
    pyk_sh_dist = pykdtree_knn(qs, rs, k, rad)
    t_pyk_sh = median_ms(lambda: pykdtree_knn(qs, rs, k, rad), max(1, repeat // 2))
    pyk_sh = report.add(
        Row(
            "knn_radius",
            case.name,
            "pykdtree build+query (shuffled input order)",
            t_pyk_sh,
            t_pyk_sh / t_sh,
            same_distances(pyk_sh_dist, shuffled.distances, exact=False),
            "ratio vs coocc on the shuffled order",
        )
    )
    tq, tr = torch.from_numpy(q), torch.from_numpy(r)
    add(
        "coocc torch twin (CPU)",
        lambda: knn_radius(tq, tr, k, rad, engine="torch").distances.numpy(),
        exact=True,
        reps=max(1, repeat // 3),
    )
    pyk = add(
        "pykdtree build+query",
        lambda: pykdtree_knn(q, r, k, rad),
        exact=False,
        reps=max(1, repeat // 2),
    )
    add(
        "scipy cKDTree(workers=-1)",
        lambda: scipy_knn(q, r, k, rad),
        exact=False,
        reps=max(1, repeat // 3),
    )
    add(
        "numpy dense grid",
        lambda: numpy_dense_grid_knn(q, r, k, rad),
        exact=False,
        reps=max(1, repeat // 3),
    )
    n_sub = min(len(q), 2000 if len(r) <= 100_000 else 200)
    scale = len(q) / n_sub
    add(
        "torch cdist brute force",
        lambda: torch_brute_knn(q[:n_sub], r, k, rad),
        exact=False,
        reps=1,
        scale=scale,
        n_q=n_sub,
        note="" if scale == 1 else f"extrapolated from {n_sub} queries",
    )
    report.targets.append(
        {
            "target": f"knn {case.name}: >= 5x pykdtree",
            "value": pyk.ratio,
            "met": bool(pyk.ratio and pyk.ratio >= 5),
        }
    )
    report.targets.append(
        {
            "target": f"knn {case.name}, shuffled order: >= 5x pykdtree",
            "value": pyk_sh.ratio,
            "met": bool(pyk_sh.ratio and pyk_sh.ratio >= 5),
        }
    )


def bench_knn_kdtree(report: Report, repeat: int, quick: bool) -> None:
    n_refs, n_q = (200_000, 50_000) if quick else (1_000_000, 200_000)
    q, r, rad = cases.uniform_points(n_refs, n_q, 12.0)
    k = 8
    name = f"{n_refs // 1000}k uniform refs, {n_q // 1000}k queries, k=8, r≈12 nbrs"
    ours = knn_radius(q, r, k, rad, backend="kdtree")
    t = median_ms(lambda: knn_radius(q, r, k, rad, backend="kdtree"), max(1, repeat // 2))
    report.add(
        Row(
            "knn_radius kdtree",
            name,
            "coocc kdtree backend",
            t,
            1.0,
            "reference",
            f"mean found {float(ours.mask.sum(1).mean()):.1f}",
        )
    )
    res = {}
    for impl, fn in [
        ("pykdtree build+query", lambda: pykdtree_knn(q, r, k, rad)),
        ("scipy cKDTree(workers=-1)", lambda: scipy_knn(q, r, k, rad)),
    ]:
        out = fn()
        tp = median_ms(fn, max(1, repeat // 3))
        res[impl] = report.add(
            Row(
                "knn_radius kdtree",
                name,
                impl,
                tp,
                tp / t,
                same_distances(out, ours.distances, exact=False),
            )
        )
    report.targets.append(
        {
            "target": "kdtree backend >= pykdtree speed",
            "value": res["pykdtree build+query"].ratio,
            "met": res["pykdtree build+query"].ratio >= 1,
        }
    )
    report.targets.append(
        {
            "target": "kdtree backend >= 2x scipy cKDTree(workers=-1)",
            "value": res["scipy cKDTree(workers=-1)"].ratio,
            "met": res["scipy cKDTree(workers=-1)"].ratio >= 2,
        }
    )


VOXEL_RANGE = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
VOXEL_SIZE, VOXEL_DIMS = 0.2, (512, 512, 40)


def bench_voxelize(report: Report, repeat: int, quick: bool) -> None:
    n = 100_000 if quick else 340_000
    pts = cases.lidar_sweeps(n)
    scattered = cases.random_points(n)
    # Each point order against torch: the pipeline's, none at all, and a sensor's sweep.
    orders = [
        ("pipeline order (10 sweeps)", pts, True),
        ("uniform random order, box beyond the range", scattered, False),
        ("uniform random, sorted by azimuth", cases.azimuth_sorted(scattered), False),
    ]
    for label, points, with_twin in orders:
        bench_voxelize_dynamic(report, repeat, points, label, with_twin=with_twin)
    bench_voxelize_hard(report, repeat, pts)


def bench_voxelize_dynamic(
    report: Report, repeat: int, pts: np.ndarray, order: str, *, with_twin: bool
) -> None:
    rng, vs, dims = VOXEL_RANGE, VOXEL_SIZE, VOXEL_DIMS
    name = f"{len(pts) // 1000}k points, {order}, 0.2 m, 512x512x40"
    dyn = voxelize(pts, vs, rng)
    t_dyn = median_ms(lambda: voxelize(pts, vs, rng), repeat)
    report.add(
        Row(
            "voxelize dynamic mean",
            name,
            "coocc",
            t_dyn,
            1.0,
            "reference",
            f"{len(dyn.counts)} voxels, {int((dyn.point_voxel >= 0).sum())} points inside",
        )
    )
    tp = torch.from_numpy(pts)
    uniq, mean = torch_unique_voxelize(tp, vs, rng, dims)
    ours_key = (dyn.coords[:, 0].astype(np.int64) * dims[1] + dyn.coords[:, 1]) * dims[
        2
    ] + dyn.coords[:, 2]
    agree = (
        "same voxels, means 1e-6"
        if np.array_equal(uniq.numpy(), ours_key) and np.allclose(mean.numpy(), dyn.mean, atol=1e-5)
        else "differ"
    )
    t_t = median_ms(lambda: torch_unique_voxelize(tp, vs, rng, dims), repeat)
    tu = report.add(
        Row("voxelize dynamic mean", name, "torch unique+index_add", t_t, t_t / t_dyn, agree)
    )
    if with_twin:
        tw = voxelize(tp, vs, rng, engine="torch")
        t_tw = median_ms(lambda: voxelize(tp, vs, rng, engine="torch"), max(1, repeat // 2))
        report.add(
            Row(
                "voxelize dynamic mean",
                name,
                "coocc torch twin (CPU)",
                t_tw,
                t_tw / t_dyn,
                "identical"
                if np.array_equal(tw.coords.numpy(), dyn.coords)
                and np.array_equal(tw.mean.numpy(), dyn.mean)
                else "differ",
            )
        )
    report.targets.append(
        {
            "target": f"voxelize dynamic ({order}) >= 4x torch unique+index_add",
            "value": tu.ratio,
            "met": tu.ratio >= 4,
        }
    )


def same_voxels(a: Any, b: Any) -> bool:
    """Every output of two coocc voxelizations is identical."""
    fields = ("point_voxel", "coords", "batch", "counts", "mean", "voxels")
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in fields)


def bench_voxelize_hard(report: Report, repeat: int, pts: np.ndarray) -> None:
    rng, vs = VOXEL_RANGE, VOXEL_SIZE
    name = f"{len(pts) // 1000}k LiDAR points (10 sweeps), 0.2 m, 512x512x40"
    job = "voxelize hard (10 pts, 120k voxels)"
    mp, mv = 10, 120_000
    hard = voxelize(pts, vs, rng, max_points=mp, max_voxels=mv)
    t_h = median_ms(lambda: voxelize(pts, vs, rng, max_points=mp, max_voxels=mv), repeat)
    report.add(Row(job, name, "coocc voxelize (one-shot)", t_h, 1.0, "reference"))
    vox = Voxelizer(vs, rng, max_points=mp, max_voxels=mv)
    reused = vox(pts)
    same = same_voxels(reused, hard)
    del reused  # let the timed calls reuse its buffers
    t_r = median_ms(lambda: vox(pts), repeat)
    report.add(
        Row(
            job,
            name,
            "coocc Voxelizer (buffers reused)",
            t_r,
            t_r / t_h,
            "identical" if same else "differ",
        )
    )
    tp = torch.from_numpy(pts)
    try:
        gen = spconv_generator(vs, rng, pts.shape[1], mp, mv)
    except ImportError:
        report.add(
            Row(
                job,
                name,
                "spconv PointToVoxel (CPU)",
                float("nan"),
                None,
                "",
                "spconv not installed",
            )
        )
        return
    vox_sp, idx_zyx, num = gen(tp)
    sp_coords = idx_zyx.numpy()[:, ::-1].astype(np.int32)
    sp_mean = (vox_sp.sum(1) / num[:, None]).numpy()
    order = np.lexsort(sp_coords.T[::-1])
    agree = np.array_equal(sp_coords[order], hard.coords) and np.allclose(
        sp_mean[order], hard.mean, atol=1e-5
    )
    t_sp = median_ms(lambda: gen(tp), repeat)
    report.add(
        Row(
            job,
            name,
            "spconv PointToVoxel (CPU)",
            t_sp,
            t_sp / t_h,
            "same voxels, means 1e-5" if agree else "differ",
            f"{t_sp / t_r:.2f}x the reused Voxelizer",
        )
    )
    report.targets.append(
        {
            "target": "voxelize hard, reused Voxelizer >= 6x spconv PointToVoxel",
            "value": t_sp / t_r,
            "met": t_sp / t_r >= 6,
        }
    )
    report.targets.append(
        {
            "target": "voxelize hard, one-shot voxelize >= 6x spconv PointToVoxel",
            "value": t_sp / t_h,
            "met": t_sp / t_h >= 6,
        }
    )


def bench_rays(report: Report, repeat: int, quick: bool) -> None:
    k, t = cases.nuscenes_like_rig()
    hw = (448, 800) if quick else (896, 1600)
    rng = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
    n_points = 6 * (hw[0] // 16) * (hw[1] // 16) * 112
    name = f"6 cams, {hw[0]}x{hw[1]}/16, n_s=112 ({n_points / 1e6:.2f} M points)"
    ours = ray_samples(k, t, hw, pc_range=rng)
    t_o = median_ms(lambda: ray_samples(k, t, hw, pc_range=rng), repeat)
    report.add(Row("ray_samples (+valid, grid)", name, "coocc", t_o, 1.0, "reference"))
    tk, tt = torch.from_numpy(k), torch.from_numpy(t)
    twin = ray_samples(tk, tt, hw, pc_range=rng, engine="torch")
    same = all(
        np.allclose(getattr(ours, f), getattr(twin, f).numpy(), rtol=1e-6, atol=1e-6)
        for f in ("points", "deltas", "grid")
    ) and np.array_equal(ours.valid, twin.valid.numpy())
    t_t = median_ms(
        lambda: ray_samples(tk, tt, hw, pc_range=rng, engine="torch"), max(1, repeat // 2)
    )
    tw = report.add(
        Row(
            "ray_samples (+valid, grid)",
            name,
            "torch twin (CPU)",
            t_t,
            t_t / t_o,
            "same (1e-6)" if same else "differ",
        )
    )
    report.targets.append(
        {"target": "ray_samples >= 4x torch twin", "value": tw.ratio, "met": tw.ratio >= 4}
    )


def bench_raycast(report: Report, repeat: int, quick: bool) -> None:
    """Synthetic-camera rendering: every pixel ray of a six-camera rig into a scene volume."""
    labels, vs, rng = cases.street_volume()
    k, t = cases.nuscenes_like_rig()
    hw = (112, 200) if quick else (225, 400)
    rays = ray_samples(k, t, hw, downsample=1, n_samples=2, near=1.0, far=2.0)
    origins = rays.origins.reshape(-1, 3).copy()
    dirs = rays.directions.reshape(-1, 3).copy()
    name = f"{len(dirs) / 1e3:.0f}k rays, {labels.shape} volume at {vs} m"
    ours = raycast(labels, origins, dirs, voxel_size=vs, pc_range=rng, max_distance=80.0)
    t_o = median_ms(
        lambda: raycast(labels, origins, dirs, voxel_size=vs, pc_range=rng, max_distance=80.0),
        repeat,
    )
    report.add(
        Row(
            "raycast (DDA)",
            name,
            "coocc",
            t_o,
            1.0,
            "reference",
            f"{float(ours.hit.mean()) * 100:.0f}% hit",
        )
    )
    tl, to_, td = (torch.from_numpy(x) for x in (labels, origins, dirs))

    def twin():
        return raycast(tl, to_, td, voxel_size=vs, pc_range=rng, max_distance=80.0, engine="torch")

    tw = twin()
    same = all(
        np.array_equal(getattr(ours, f), getattr(tw, f).numpy())
        for f in ("distance", "label", "voxel", "face")
    )
    t_t = median_ms(twin, max(1, repeat // 3))
    report.add(
        Row(
            "raycast (DDA)",
            name,
            "torch twin (CPU)",
            t_t,
            t_t / t_o,
            "identical" if same else "differ",
        )
    )


def bench_synth(report: Report, repeat: int, quick: bool) -> None:
    """The synthetic generator at the demo preset: one six-camera sample and its parts."""
    from coocc.synth.presets import preset
    from coocc.synth.sample import downsample_labels, make_sample
    from coocc.synth.scene import generate_scene_and_markings
    from coocc.synth.sensors import render, scan

    cfg = preset("nusc-tiny")
    rng = np.random.default_rng(0)
    name = "nusc-tiny: 0.25 m scene, 6 cams 320x180, 3 sweeps, 200x200x16 GT"
    reps = max(1, repeat // 3)
    total = median_ms(lambda: make_sample(1, cfg), reps)
    report.add(
        Row("synth sample", name, "coocc make_sample (all)", total, None, "", "target <= 1000 ms")
    )
    scene, marks = generate_scene_and_markings(1, cfg.scene)
    parts = {
        "scene generation": lambda: generate_scene_and_markings(1, cfg.scene),
        "LiDAR sweep (x1)": lambda: scan(scene, cfg.scene, cfg.lidar, rng),
        "camera render (x1)": lambda: render(scene, cfg.scene, cfg.cameras[0], rng, markings=marks),
        "GT majority vote": lambda: downsample_labels(scene, 2),
    }
    for part, fn in parts.items():
        report.add(Row("synth sample", name, part, median_ms(fn, reps), None, ""))
    report.targets.append(
        {"target": "six-camera demo sample <= 1 s", "value": 1000.0 / total, "met": total <= 1000.0}
    )


THREAD_PROBE = """
import json, sys
from benchmarks import cases
from benchmarks.sparse import bench_sparse
from benchmarks.harness import median_ms
from coocc.ops import knn_radius
out = {}
for case in cases.KNN_CASES[: int(sys.argv[1])]:
    q, r = cases.knn_inputs(case)
    out[case.name] = median_ms(lambda: knn_radius(q, r, case.k, case.radius), int(sys.argv[2]))
print(json.dumps(out))
"""


def bench_ray_iou(report: Report, repeat: int, quick: bool) -> None:
    """RayIoU of one Occ3D-sized sample: SparseOcc's full query set (14040 rays from each
    of 8 origins) through the GT and a prediction, against the per-ray Python marcher
    (benchmarks/marcher.py, the tests' reference) (timed on a subset, reported per ray)."""
    from benchmarks.marcher import first_hit_loop
    from coocc.metrics import RayIoU, query_directions

    gt, vs, rng = cases.occ3d_volume()
    pred = np.roll(gt, 1, axis=0)
    dirs = query_directions()
    # A drive along x, off the grid's planes (from an origin on one, diagonal rays pass
    # exactly through voxel edges, where casters may break the tie either way).
    drive = np.linspace(-19.93, 20.07, 8)
    origins = np.stack([drive, np.full(8, 0.13), np.full(8, 1.84)], axis=1).astype(np.float32)
    if quick:
        dirs = dirs[::8]
    casts = 2 * len(dirs) * len(origins)  # every ray through both volumes

    def ours() -> RayIoU:
        m = RayIoU(17)
        m.update(pred, gt, origins, voxel_size=vs, pc_range=rng, directions=dirs)
        return m

    t_o = median_ms(ours, max(1, repeat // 3))
    name = f"{len(origins)} origins x {len(dirs)} rays, 2 volumes {gt.shape}"
    report.add(Row("RayIoU", name, "coocc", t_o, 1.0, "reference",
                   f"{casts / t_o * 1e3 / 1e6:.2f} M rays/s"))  # fmt: skip
    subset = np.random.default_rng(0).choice(len(dirs), 150 if quick else 400, replace=False)
    from coocc.metrics.ray_iou import first_hits

    label, depth = first_hits(gt, origins[:1], dirs[subset], voxel_size=vs, pc_range=rng)
    start = time.perf_counter()
    naive = [first_hit_loop(gt, origins[0], dirs[r], vs, rng) for r in subset]
    per_ray = (time.perf_counter() - start) / len(subset)
    agrees = all(
        int(label[k]) == lab and (lab == 0 or abs(float(depth[k]) - t) < 1e-4)
        for k, (lab, t) in enumerate(naive)
    )
    t_n = per_ray * casts * 1e3
    report.add(Row("RayIoU", name, "naive Python marcher (per ray, on a subset)", t_n,
                   t_n / t_o, "same hits" if agrees else "differ",
                   f"{1 / per_ray / 1e3:.1f} k rays/s"))  # fmt: skip
    report.targets.append(
        {"target": "RayIoU >= 100x the naive marcher", "value": t_n / t_o, "met": t_n / t_o >= 100}
    )


def bench_threads(report: Report, repeat: int, quick: bool) -> None:
    """KNN with 1 and 2 rayon threads (a pool is sized once per process: subprocesses)."""
    n_cases = 1 if quick else len(cases.KNN_CASES)
    times = {}
    for n in (1, 2):
        env = dict(os.environ, RAYON_NUM_THREADS=str(n))
        out = subprocess.run(
            [sys.executable, "-c", THREAD_PROBE, str(n_cases), str(repeat)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        times[n] = json.loads(out.stdout)
    for name in times[1]:
        one, two = times[1][name], times[2][name]
        report.add(
            Row(
                "knn_radius threads",
                name,
                "coocc, 1 thread",
                one,
                one / two,
                "",
                "ratio = 1 thread / 2 threads",
            )
        )
        report.add(Row("knn_radius threads", name, "coocc, 2 threads", two, 1.0, ""))
        report.targets.append(
            {
                "target": f"knn {name}: 2 threads >= 1.6x 1 thread",
                "value": one / two,
                "met": one / two >= 1.6,
            }
        )


def print_report(report: Report) -> None:
    table = Table(title="coocc.ops vs peers (median ms; ratio = impl time / coocc time)")
    for col in ("job", "case", "impl", "median ms", "ratio", "agrees", "note"):
        table.add_column(col, overflow="fold")
    last_case = None
    for row in report.rows:
        if last_case is not None and (row.job, row.case) != last_case:
            table.add_section()
        last_case = (row.job, row.case)
        ratio = "" if row.ratio is None else f"{row.ratio:.2f}x"
        table.add_row(
            row.job, row.case, row.impl, f"{row.median_ms:.2f}", ratio, row.agrees, row.note
        )
    console.print(table)
    targets = Table(title="targets")
    for col in ("target", "measured", "met"):
        targets.add_column(col)
    for t in report.targets:
        targets.add_row(t["target"], f"{t['value']:.2f}x", "yes" if t["met"] else "NO")
    console.print(targets)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=Path, help="also write the rows and targets here")
    parser.add_argument("--repeat", type=int, default=15, help="timed repetitions per row")
    parser.add_argument("--quick", action="store_true", help="small cases only (smoke test)")
    parser.add_argument(
        "--only",
        choices=[
            "knn",
            "kdtree",
            "voxelize",
            "rays",
            "raycast",
            "ray_iou",
            "synth",
            "threads",
            "sparse",
            "lss",
        ],
        action="append",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(os.cpu_count() or 1)
    report = Report()
    jobs = {
        "knn": bench_knn,
        "kdtree": bench_knn_kdtree,
        "voxelize": bench_voxelize,
        "rays": bench_rays,
        "raycast": bench_raycast,
        "ray_iou": bench_ray_iou,
        "synth": bench_synth,
        "threads": bench_threads,
        "sparse": bench_sparse,
        "lss": bench_lss,
    }
    for name, job in jobs.items():
        if args.only and name not in args.only:
            continue
        console.print(f"[bold]{name}[/bold] …")
        job(report, args.repeat, args.quick)
    print_report(report)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "machine": platform.platform(),
            "cpus": os.cpu_count(),
            "rayon_threads": _native.num_threads(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
        }
        args.json.write_text(
            json.dumps(
                {"meta": meta, "rows": [asdict(r) for r in report.rows], "targets": report.targets},
                indent=2,
            )
        )
        console.print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
