"""The contests of ``benchmarks.protocol``: every ``make bench`` row with a target, each
a case's inputs (built in the probe's own process), coocc's call and its peers' calls.

The calls are the ones ``benchmarks.kernels`` times and checks for agreement in one
process; here they are only timed, each in a fresh process.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
import torch

from benchmarks import cases

Impls = dict[str, Callable[[], Any]]


@dataclass(frozen=True)
class Contest:
    """One case, its implementations and what coocc must reach against them.

    Attributes:
        name: the case's label (unique; ``--only`` takes a substring).
        setup: quick → {impl name: a zero-argument call to time}; builds the inputs.
        reference: the impl every ratio divides by (coocc's).
        targets: peer impl → the ratio (peer / reference) coocc must reach (None: the
            ratio is reported, nothing is required).
        repeat: timed calls per process (the probe's median).
        env: impl → environment variables of its process (e.g. a thread count).
        absolute_ms: the reference's own time limit (ms), for a contest without a peer.
    """

    name: str
    setup: Callable[[bool], Impls]
    reference: str
    targets: dict[str, float | None] = field(default_factory=dict)
    repeat: int = 9
    env: dict[str, dict[str, str]] = field(default_factory=dict)
    absolute_ms: float | None = None


def _knn(case: cases.KnnCase, shuffled: bool, quick: bool) -> Impls:
    from benchmarks.kernels import pykdtree_knn
    from coocc.ops import knn_radius

    if quick:
        case = cases.KNN_CASES[0]
    q, r = cases.knn_inputs(case, shuffled=shuffled)
    return {
        "coocc": lambda: knn_radius(q, r, case.k, case.radius),
        "pykdtree": lambda: pykdtree_knn(q, r, case.k, case.radius),
    }


def _knn_threads(case: cases.KnnCase, quick: bool) -> Impls:
    """One call under the process's rayon pool (sized by RAYON_NUM_THREADS at start)."""
    from coocc.ops import knn_radius

    if quick:
        case = cases.KNN_CASES[0]
    q, r = cases.knn_inputs(case)
    call = partial(knn_radius, q, r, case.k, case.radius)
    return {"2 threads": call, "1 thread": call}


def _kdtree(quick: bool) -> Impls:
    from benchmarks.kernels import pykdtree_knn, scipy_knn
    from coocc.ops import knn_radius

    n_refs, n_q = (200_000, 50_000) if quick else (1_000_000, 200_000)
    q, r, rad = cases.uniform_points(n_refs, n_q, 12.0)
    return {
        "coocc kdtree": lambda: knn_radius(q, r, 8, rad, backend="kdtree"),
        "pykdtree": lambda: pykdtree_knn(q, r, 8, rad),
        "scipy cKDTree(workers=-1)": lambda: scipy_knn(q, r, 8, rad),
    }


def _voxelize_points(order: str, quick: bool) -> np.ndarray:
    n = 100_000 if quick else 340_000
    if order == "pipeline":
        return cases.lidar_sweeps(n)
    scattered = cases.random_points(n)
    return scattered if order == "random" else cases.azimuth_sorted(scattered)


def _voxelize_dynamic(order: str, quick: bool) -> Impls:
    from benchmarks.kernels import VOXEL_DIMS, VOXEL_RANGE, VOXEL_SIZE, torch_unique_voxelize
    from coocc.ops import voxelize

    pts = _voxelize_points(order, quick)
    tp = torch.from_numpy(pts)
    return {
        "coocc": lambda: voxelize(pts, VOXEL_SIZE, VOXEL_RANGE),
        "torch unique+index_add": lambda: torch_unique_voxelize(
            tp, VOXEL_SIZE, VOXEL_RANGE, VOXEL_DIMS
        ),
    }


def _voxelize_hard(quick: bool) -> Impls:
    from benchmarks.kernels import VOXEL_RANGE, VOXEL_SIZE, spconv_generator
    from coocc.ops import Voxelizer, voxelize

    pts = _voxelize_points("pipeline", quick)
    tp = torch.from_numpy(pts)
    mp, mv = 10, 120_000
    reused = Voxelizer(VOXEL_SIZE, VOXEL_RANGE, max_points=mp, max_voxels=mv)
    gen = spconv_generator(VOXEL_SIZE, VOXEL_RANGE, pts.shape[1], mp, mv)
    return {
        "coocc Voxelizer (buffers reused)": lambda: reused(pts),
        "coocc voxelize (one-shot)": lambda: voxelize(
            pts, VOXEL_SIZE, VOXEL_RANGE, max_points=mp, max_voxels=mv
        ),
        "spconv PointToVoxel (CPU)": lambda: gen(tp),
    }


def _rays(quick: bool) -> Impls:
    from coocc.ops import ray_samples

    k, t = cases.nuscenes_like_rig()
    hw = (448, 800) if quick else (896, 1600)
    rng = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
    tk, tt = torch.from_numpy(k), torch.from_numpy(t)
    return {
        "coocc": lambda: ray_samples(k, t, hw, pc_range=rng),
        "torch twin (CPU)": lambda: ray_samples(tk, tt, hw, pc_range=rng, engine="torch"),
    }


def _sparse_map(strided: bool, quick: bool) -> Impls:
    from benchmarks.sparse import _spconv, lidar_sites
    from coocc.ops import kernel_map

    sites, shape = lidar_sites(60_000 if quick else 340_000)
    spconv = _spconv()
    assert spconv is not None, "spconv's CPU build is a dev dependency"
    ops, algo = spconv
    zyx = torch.from_numpy(sites[:, [0, 3, 2, 1]].copy())
    stride, padding = (2, 1) if strided else (1, 1)
    st = torch.from_numpy(sites)
    args = {"kernel_size": 3, "stride": stride, "padding": padding, "subm": not strided}
    return {
        "coocc": lambda: kernel_map(sites, 1, shape, **args),
        "coocc torch twin (CPU)": lambda: kernel_map(st, 1, shape, engine="torch", **args),
        "spconv get_indice_pairs (CPU)": lambda: ops.get_indice_pairs(
            zyx,
            1,
            list(shape[::-1]),
            algo,
            [3] * 3,
            [stride] * 3,
            [padding] * 3,
            [1] * 3,
            [0] * 3,
            subm=not strided,
        ),
    }


def _lss(setting: str, quick: bool) -> Impls:
    from benchmarks.lss import inputs, step

    args = inputs("256x704" if quick else setting)
    return {
        "coocc frustum_pool": lambda: step("frustum_pool", *args),
        "outer product + index_add": lambda: step("outer product", *args),
    }


def _synth(quick: bool) -> Impls:
    from coocc.synth.presets import preset
    from coocc.synth.sample import make_sample

    cfg = preset("nusc-tiny")
    return {"coocc make_sample": lambda: make_sample(1, cfg)}


def _build() -> list[Contest]:
    out: list[Contest] = []
    for case in cases.KNN_CASES:
        size = case.name.split(" grid")[0]
        for shuffled in (False, True):
            order = "shuffled order" if shuffled else "pipeline order"
            out.append(
                Contest(
                    f"knn {size}, {order}",
                    partial(_knn, case, shuffled),
                    "coocc",
                    {"pykdtree": 5.0},
                )
            )
        out.append(
            Contest(
                f"knn {size}, 2 threads vs 1",
                partial(_knn_threads, case),
                "2 threads",
                {"1 thread": 1.6},
                env={
                    "2 threads": {"RAYON_NUM_THREADS": "2"},
                    "1 thread": {"RAYON_NUM_THREADS": "1"},
                },
            )
        )
    out.append(
        Contest(
            "knn kdtree backend, 1M uniform refs",
            _kdtree,
            "coocc kdtree",
            {"pykdtree": 1.0, "scipy cKDTree(workers=-1)": 2.0},
            repeat=3,
        )
    )
    for order in ("pipeline", "random", "azimuth"):
        out.append(
            Contest(
                f"voxelize dynamic, {order} order",
                partial(_voxelize_dynamic, order),
                "coocc",
                {"torch unique+index_add": 4.0},
            )
        )
    for ref in ("coocc Voxelizer (buffers reused)", "coocc voxelize (one-shot)"):
        out.append(
            Contest(
                f"voxelize hard, {ref.removeprefix('coocc ')}",
                _voxelize_hard,
                ref,
                {"spconv PointToVoxel (CPU)": 6.0},
            )
        )
    out.append(Contest("ray_samples 896x1600", _rays, "coocc", {"torch twin (CPU)": 4.0}))
    for strided in (False, True):
        label = "conv 3^3 /2" if strided else "SubM 3^3"
        out.append(
            Contest(
                f"sparse kernel map {label}",
                partial(_sparse_map, strided),
                "coocc",
                {"spconv get_indice_pairs (CPU)": 3.0, "coocc torch twin (CPU)": None},
            )
        )
    for setting in ("256x704", "896x1600"):
        out.append(
            Contest(
                f"lss splat fwd+bwd {setting}",
                partial(_lss, setting),
                "coocc frustum_pool",
                {"outer product + index_add": 2.0},
                repeat=3,
            )
        )
    out.append(
        Contest("synth six-camera demo sample", _synth, "coocc make_sample", repeat=3,
                absolute_ms=1000.0)
    )  # fmt: skip
    return out


CONTESTS = _build()
