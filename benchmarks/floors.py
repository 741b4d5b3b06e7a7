"""Floors under the kernel rows whose speed targets the protocol misses: what this
machine's memory and threads allow, measured in one process next to the kernel and its
peer, so a row's miss can be read as "at a floor" or "above it, by this much".

Run: ``python -m benchmarks.floors [--repeat N] [--json PATH] [--md PATH]`` on an idle
machine (the ``make bench`` conditions). Measured here, per run:

- memory: write (``fill_``) and copy (``copy_``, read + write) bandwidth of a 256 MiB
  float32 tensor with one torch thread and with all of them;
- fork-join: the fixed cost of one native call, a KNN of one query against one ref
  (binding, checks and rayon's dispatch), with the process's pool;
- sort: the native LSD radix sort the grouping kernels use, at the sizes and key widths
  the rows sort (:func:`sort_ms`).

Then per missed row: its budget (the peer's median / the target: what coocc would have
to take to meet it), coocc's median, and the floor the measurements give for the work
the row cannot avoid:

- hard voxelize: the sort by voxel (coocc's voxels come sorted) and writing its outputs,
  the padded (M, max_points, F) array the bulk of them, at the write bandwidth;
- dynamic voxelize: sorting the N points by voxel, plus reading the points and writing
  the (N,) point → voxel map at the copy bandwidth;
- strided kernel map: sorting its (input, output) pairs by output site (which finds the
  distinct outputs, in order), plus writing the pairs and sites at the write bandwidth;
- KNN, small case, two threads against one: one thread's time halved plus one
  fork-join, the best two threads can do.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks import cases
from benchmarks.contests import _sparse_map, _voxelize_dynamic, _voxelize_hard
from benchmarks.harness import median_ms
from coocc.ops import argsort_descending, kernel_map, knn_radius, voxelize


def bandwidth_gbs(repeat: int) -> dict[str, float]:
    """GB/s (1e9 bytes moved per second) of fill and copy, 1 thread and all threads."""
    n = 256 * (1 << 20) // 4
    src = torch.ones(n)
    dst = torch.empty(n)
    dst.fill_(0.0)  # touch every page first
    out: dict[str, float] = {}
    threads = torch.get_num_threads()
    try:
        for t in sorted({1, threads}):
            torch.set_num_threads(t)
            fill = median_ms(lambda: dst.fill_(1.0), repeat) / 1e3
            copy = median_ms(lambda: dst.copy_(src), repeat) / 1e3
            out[f"write, {t} thread{'s' if t > 1 else ''}"] = 4 * n / fill / 1e9
            out[f"copy (read + write), {t} thread{'s' if t > 1 else ''}"] = 2 * 4 * n / copy / 1e9
    finally:
        torch.set_num_threads(threads)
    return out


def fork_join_ms(repeat: int) -> float:
    """One native call on a one-point problem: the fixed cost every call pays."""
    one = np.zeros((1, 3), np.float32)
    return median_ms(lambda: knn_radius(one, one, 1, 1.0), max(repeat, 50))


RADIX_BITS = 12  # the native LSD sort's widest digit (rust/coocc-kernels/src/sort.rs)


def sort_ms(n: int, key_bits: int, repeat: int) -> float:
    """The native radix sort of ``n`` keys of ``key_bits`` bits (with their indices):
    measured on 32-bit keys (``argsort_descending``, whose float keys take every pass)
    and scaled by the passes ``key_bits`` need, ⌈bits / 12⌉ of its 3 (its packing and
    unpacking passes scaled down with them, so this errs low, as a floor may)."""
    keys = np.random.default_rng(0).random((1, n), dtype=np.float32)
    full = median_ms(lambda: argsort_descending(keys), repeat)
    return full * math.ceil(key_bits / RADIX_BITS) / math.ceil(32 / RADIX_BITS)


def bits_below(bound: int) -> int:
    return max(1, (bound - 1).bit_length())


def knn_single_thread_ms(repeat: int) -> float:
    """The small KNN case with a one-thread rayon pool (a fresh process: the pool's size
    is fixed at start)."""
    import subprocess
    import sys

    code = (
        "import numpy as np, time\n"
        "from benchmarks import cases\n"
        "from benchmarks.harness import median_ms\n"
        "from coocc.ops import knn_radius\n"
        "c = cases.KNN_CASES[0]\n"
        "q, r = cases.knn_inputs(c)\n"
        f"print(median_ms(lambda: knn_radius(q, r, c.k, c.radius), {repeat}))\n"
    )
    env = {**os.environ, "RAYON_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)  # fmt: skip
    return float(out.stdout.strip().splitlines()[-1])


def rows(bw: dict[str, float], fork_ms: float, repeat: int) -> list[dict[str, Any]]:
    threads = torch.get_num_threads()
    write = bw[f"write, {threads} thread{'s' if threads > 1 else ''}"] * 1e9
    copy = bw[f"copy (read + write), {threads} thread{'s' if threads > 1 else ''}"] * 1e9 / 2
    out: list[dict[str, Any]] = []

    # Hard voxelize: the padded output is the bulk of what must be written.
    hard = _voxelize_hard(False)
    pts = cases.lidar_sweeps(340_000)
    v = voxelize(pts, 0.2, [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0], max_points=10, max_voxels=120_000)
    assert v.voxels is not None
    m, f = len(v.coords), pts.shape[1]
    spconv_bytes = m * 10 * f * 4 + m * 3 * 4 + m * 4
    coocc_bytes = spconv_bytes + m * f * 4 + m * 4 + len(pts) * 8  # + mean, batch, point_voxel
    key_bits = bits_below(math.prod(v.grid_shape))
    s_ms = sort_ms(len(pts), key_bits, repeat)
    peer = median_ms(hard["spconv PointToVoxel (CPU)"], repeat)
    ours = median_ms(hard["coocc Voxelizer (buffers reused)"], repeat)
    out.append({
        "row": "voxelize hard, Voxelizer (buffers reused)", "target": 6.0,
        "coocc_ms": ours, "peer_ms": peer, "budget_ms": peer / 6.0,
        "floor_ms": s_ms + coocc_bytes / write * 1e3,
        "floor": f"the radix sort of {len(pts)} {key_bits}-bit keys ({s_ms:.2f} ms; coocc's "
                 f"voxels come sorted, spconv's in hash order) + writing coocc's outputs "
                 f"({m} voxels × 10 × {f} float32 padded, coords, counts, mean, point → voxel: "
                 f"{coocc_bytes / 1e6:.1f} MB, of which spconv's outputs are "
                 f"{spconv_bytes / 1e6:.1f} MB)",
    })  # fmt: skip

    # Dynamic voxelize, each order: the sort by voxel and one pass over the points.
    for order in ("pipeline", "random", "azimuth"):
        dyn = _voxelize_dynamic(order, False)
        peer = median_ms(dyn["torch unique+index_add"], repeat)
        ours = median_ms(dyn["coocc"], repeat)
        moved = len(pts) * (f * 4 + 8)
        out.append({
            "row": f"voxelize dynamic, {order} order", "target": 4.0,
            "coocc_ms": ours, "peer_ms": peer, "budget_ms": peer / 4.0,
            "floor_ms": s_ms + moved / copy * 1e3,
            "floor": f"the radix sort of {len(pts)} {key_bits}-bit keys ({s_ms:.2f} ms) + "
                     f"reading the points "
                     f"and writing the point → voxel map ({moved / 1e6:.1f} MB)",
        })  # fmt: skip

    # Strided kernel map: the candidate output sites are sorted to find the outputs.
    sm = _sparse_map(True, False)
    sites, shape = _strided_inputs()
    km = kernel_map(sites, 1, shape, kernel_size=3, stride=2, padding=1, subm=False)
    n_out, pairs = int(km.out_coords.shape[0]), int(km.in_rows.shape[0])
    out_bits = bits_below(math.prod(km.out_shape))
    c_ms = sort_ms(pairs, out_bits, repeat)
    map_bytes = pairs * 16 + n_out * 16  # (P,) int64 in and out rows, (M, 4) int32 sites
    peer = median_ms(sm["spconv get_indice_pairs (CPU)"], repeat)
    ours = median_ms(sm["coocc"], repeat)
    out.append({
        "row": "sparse kernel map conv 3^3 /2", "target": 3.0,
        "coocc_ms": ours, "peer_ms": peer, "budget_ms": peer / 3.0,
        "floor_ms": c_ms + map_bytes / write * 1e3,
        "floor": f"the radix sort of its {pairs} (input, output) pairs by {out_bits}-bit output "
                 f"key ({c_ms:.2f} ms), which finds the {n_out} outputs, + writing the pairs "
                 "and sites",
    })  # fmt: skip

    # Two threads against one on the small KNN case.
    case = cases.KNN_CASES[0]
    q, r = cases.knn_inputs(case)
    two = median_ms(lambda: knn_radius(q, r, case.k, case.radius), repeat)
    one = knn_single_thread_ms(repeat)
    best = one / 2 + fork_ms
    out.append({
        "row": "knn 100x100x8, 2 threads vs 1", "target": 1.6,
        "coocc_ms": two, "peer_ms": one, "budget_ms": one / 1.6,
        "floor_ms": best,
        "floor": f"one thread's {one:.2f} ms halved + one fork-join ({fork_ms * 1e3:.0f} µs): "
                 f"at most {one / best:.2f}× from two threads",
    })  # fmt: skip
    return out


def _strided_inputs() -> tuple[np.ndarray, tuple[int, int, int]]:
    from benchmarks.sparse import lidar_sites

    return lidar_sites(340_000)


def render_md(result: dict[str, Any]) -> str:
    lines = ["| memory | GB/s |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in result["bandwidth_gbs"].items()]
    lines += ["", f"One native call's fixed cost: {result['fork_join_ms'] * 1e3:.0f} µs.", ""]
    lines += [
        "| row | target | peer ms | budget ms (peer / target) | coocc ms | floor ms | "
        "floor / budget | the floor |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['row']} | ≥ {r['target']:g}× | {r['peer_ms']:.1f} | {r['budget_ms']:.2f} | "
            f"{r['coocc_ms']:.2f} | {r['floor_ms']:.2f} | {r['floor_ms'] / r['budget_ms']:.2f} | "
            f"{r['floor']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--json", type=Path, default=Path("bench-results/floors.json"))
    parser.add_argument("--md", type=Path, help="also write the tables (markdown) here")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    bw = bandwidth_gbs(args.repeat)
    fork = fork_join_ms(args.repeat)
    result = {
        "meta": {
            "machine": platform.platform(),
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
        },
        "bandwidth_gbs": bw,
        "fork_join_ms": fork,
        "rows": rows(bw, fork, args.repeat),
    }
    md = render_md(result)
    print(md)
    print(f"({time.perf_counter() - start:.0f} s)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    if args.md:
        args.md.write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
