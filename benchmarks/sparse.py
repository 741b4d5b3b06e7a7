"""Sparse convolution against spconv's CPU build and dense conv3d, in one process
(part of ``make bench``; ``python -m benchmarks.kernels --only sparse``).

Input: the voxels of 10 synthetic LiDAR sweeps at 0.125 m on the nuScenes range
(800×800×64), about 120k sites. Rows: kernel-map build (coocc Rust vs spconv's
``get_indice_pairs``), SubM 3³ 16→16 and stride-2 3³ 32→64 forward+backward (coocc) vs
spconv's forward (its backward needs CUDA), and the dense conv3d on the same grid where it
fits (its memory is computed, not allocated, when it does not).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from benchmarks import cases, memory
from coocc.ops import kernel_map, voxelize
from coocc.sparse import SparseConv3d, SparseTensor, SubMConv3d

if TYPE_CHECKING:
    from benchmarks.harness import Report

RANGE = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
VOXEL = 0.125


def lidar_sites(n_points: int) -> tuple[np.ndarray, tuple[int, int, int]]:
    pts = cases.lidar_sweeps(n_points)
    v = voxelize(pts, VOXEL, RANGE, max_points=10, max_voxels=120_000)
    sites = np.concatenate([np.zeros((len(v.coords), 1), np.int32), v.coords], 1)
    return np.ascontiguousarray(sites), tuple(int(d) for d in v.grid_shape)  # type: ignore[return-value]


_MEMORY_PROBE = """
import sys, torch
from benchmarks.memory import report, reset_peak
from benchmarks.sparse import lidar_sites
from coocc.sparse import SparseConv3d, SparseTensor, SubMConv3d
n, cin, cout, stride = map(int, sys.argv[1:])
sites, shape = lidar_sites(n)
feats = torch.randn(len(sites), cin, requires_grad=True)
conv = SubMConv3d(cin, cout, 3) if stride == 1 else SparseConv3d(cin, cout, 3, stride=2, padding=1)
before = reset_peak()
conv(SparseTensor(feats, torch.from_numpy(sites), shape, 1)).features.sum().backward()
report(before)
"""


def bench_sparse(report: Report, repeat: int, quick: bool) -> None:
    from benchmarks.harness import Row, median_ms

    n_points = 60_000 if quick else 340_000
    sites, shape = lidar_sites(n_points)
    name = f"{len(sites) // 1000}k LiDAR voxels, 0.125 m, {shape[0]}x{shape[1]}x{shape[2]}"
    st = torch.from_numpy(sites)
    t_map = median_ms(lambda: kernel_map(sites, 1, shape, kernel_size=3, subm=True), repeat)
    report.add(Row("kernel map SubM 3^3", name, "coocc", t_map, 1.0, "reference"))
    twin = kernel_map(st, 1, shape, kernel_size=3, subm=True, engine="torch")
    ours = kernel_map(sites, 1, shape, kernel_size=3, subm=True)
    t_twin = median_ms(
        lambda: kernel_map(st, 1, shape, kernel_size=3, subm=True, engine="torch"),
        max(1, repeat // 3),
    )
    same_twin = np.array_equal(twin.in_rows.numpy(), ours.in_rows)
    report.add(
        Row(
            "kernel map SubM 3^3",
            name,
            "coocc torch twin (CPU)",
            t_twin,
            t_twin / t_map,
            "identical" if same_twin else "differ",
        )
    )
    spconv = _spconv()
    if spconv is None:
        report.add(Row("kernel map SubM 3^3", name, "spconv", float("nan"), None, "", "no spconv"))
        return
    ops, algo = spconv
    zyx = torch.from_numpy(sites[:, [0, 3, 2, 1]].copy())
    sp_shape = list(shape[::-1])

    def sp_pairs(subm: bool, stride: int, padding: int):  # type: ignore[no-untyped-def]
        return ops.get_indice_pairs(
            zyx,
            1,
            sp_shape,
            algo,
            [3, 3, 3],
            [stride] * 3,
            [padding] * 3,
            [1] * 3,
            [0] * 3,
            subm=subm,
        )

    t_sp = median_ms(lambda: sp_pairs(True, 1, 1), repeat)
    pairs = int(ours.starts[-1])
    sp_row = report.add(
        Row(
            "kernel map SubM 3^3",
            name,
            "spconv get_indice_pairs (CPU)",
            t_sp,
            t_sp / t_map,
            f"{pairs} pairs",
        )
    )
    t_map2 = median_ms(
        lambda: kernel_map(sites, 1, shape, kernel_size=3, stride=2, padding=1), repeat
    )
    report.add(Row("kernel map conv 3^3 /2", name, "coocc", t_map2, 1.0, "reference"))
    t_sp2 = median_ms(lambda: sp_pairs(False, 2, 1), repeat)
    report.add(
        Row("kernel map conv 3^3 /2", name, "spconv get_indice_pairs (CPU)", t_sp2, t_sp2 / t_map2)
    )
    report.targets.append(
        {
            "target": "kernel map >= 3x spconv CPU index generation",
            "value": sp_row.ratio,
            "met": bool(sp_row.ratio and sp_row.ratio >= 3),
        }
    )
    for label, cin, cout, stride in (
        ("SubM 3^3 16->16", 16, 16, 1),
        ("conv 3^3 /2 32->64", 32, 64, 2),
    ):
        _bench_conv(report, repeat, name, n_points, label, (cin, cout, stride))


def _bench_conv(
    report: Report,
    repeat: int,
    name: str,
    n_points: int,
    label: str,
    conv_args: tuple[int, int, int],
) -> None:
    """coocc's forward+backward, its forward next to spconv's, and its peak memory next to
    the dense conv3d's lower bound, for one convolution on the LiDAR sites."""
    import spconv.pytorch as sp

    from benchmarks.harness import Row, median_ms

    cin, cout, stride = conv_args
    sites, shape = lidar_sites(n_points)
    st = torch.from_numpy(sites)
    zyx = torch.from_numpy(sites[:, [0, 3, 2, 1]].copy())
    torch.manual_seed(0)
    feats = torch.randn(len(sites), cin)
    conv = (
        SubMConv3d(cin, cout, 3, indice_key="k")
        if stride == 1
        else SparseConv3d(cin, cout, 3, stride=2, padding=1)
    )

    def fwd_bwd() -> None:
        f = feats.clone().requires_grad_(True)
        conv(SparseTensor(f, st, shape, 1)).features.sum().backward()

    reps = max(1, repeat // 3)
    t_ours = median_ms(fwd_bwd, reps)
    report.add(Row(f"sparse {label} fwd+bwd", name, "coocc", t_ours, 1.0, "reference"))
    theirs = (
        sp.SubMConv3d(cin, cout, 3, indice_key="k")
        if stride == 1
        else sp.SparseConv3d(cin, cout, 3, stride=2, padding=1)
    )
    x_sp = sp.SparseConvTensor(feats, zyx, list(shape[::-1]), 1)
    with torch.no_grad():
        t_sp_f = median_ms(lambda: theirs(x_sp), reps)
        t_ours_f = median_ms(lambda: conv(SparseTensor(feats, st, shape, 1)), reps)
    report.add(Row(f"sparse {label} fwd", name, "coocc", t_ours_f, 1.0, "reference"))
    report.add(
        Row(f"sparse {label} fwd", name, "spconv (CPU, forward only)", t_sp_f, t_sp_f / t_ours_f)
    )
    mem_sparse = memory.probe(_MEMORY_PROBE, *map(str, (n_points, cin, cout, stride)))
    dense_mb = 4 * (cin + cout) * float(np.prod(shape)) * 2 / 2**20  # in, out and their grads
    report.add(
        Row(
            f"sparse {label} memory",
            name,
            "coocc peak RSS added (MB)",
            mem_sparse,
            None,
            "",
            f"dense conv3d needs >= {dense_mb:.0f} MB on this grid",
        )
    )
    report.targets.append(
        {
            "target": f"sparse {label}: < 1/10 of the dense memory",
            "value": mem_sparse / dense_mb,
            "met": mem_sparse < dense_mb / 10,
        }
    )


def _spconv():  # type: ignore[no-untyped-def]
    try:
        import spconv.pytorch.ops as ops
        from spconv.core import ConvAlgo
    except ImportError:
        return None
    return ops, ConvAlgo.Native
