"""Model-side measurements: parameter counts per preset, CPU forward+backward time and
peak memory of tiny-synth with each LiDAR encoder (pooled, sparse), the nusc-r50 LiDAR
branch with each encoder on 10 synthetic sweeps, and the rendering head's memory with and
without applying its first layers before the trilinear lookup.

Run: ``python -m benchmarks.model [--json PATH]``. Peak memory is the resident-set high
water mark of a fresh subprocess per measurement.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
from pathlib import Path

from rich.console import Console
from rich.table import Table

console = Console(width=None if sys.stdout.isatty() else 160)

_PROBE = textwrap.dedent(
    """
    import json, resource, sys, time, torch
    sys.path.insert(0, ".")
    kind = sys.argv[1]
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if kind in ("reordered", "direct"):
        from coocc.models.render import RenderHead
        torch.manual_seed(0)
        head = RenderHead(128, hidden=32)
        volume = torch.randn(1, 128, 100, 100, 8)
        grid = torch.rand(1, 6 * 56 * 100, 112, 3) * 2 - 1  # paper: 6 cams, 1/16, n_s = 112
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        with torch.no_grad():
            fn = head.sample_heads if kind == "reordered" else head.sample_heads_direct
            out = fn(volume, grid)
        elapsed = time.perf_counter() - t
    elif kind.startswith("lidar:"):
        from benchmarks.cases import lidar_sweeps
        from coocc.config import load_config
        from coocc.models.coocc import CoOcc
        cfg = load_config("nusc-r50-256x704", ["lidar.encoder=" + kind.split(":")[1]])
        model = CoOcc(cfg, load_pretrained=False).train()
        branch, voxelize = model.lidar, model.lidar_input
        pts = torch.from_numpy(lidar_sweeps(340_000))
        ids = torch.zeros(len(pts), dtype=torch.int64)
        branch(voxelize(pts, ids, 1))[0].square().mean().backward()  # warm-up
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        for _ in range(2):
            branch.zero_grad()
            branch(voxelize(pts, ids, 1))[0].square().mean().backward()
        elapsed = (time.perf_counter() - t) / 2
    else:
        from coocc.config import load_config
        from coocc.models.coocc import CoOcc
        from benchmarks.batches import random_batch
        cfg = load_config("tiny-synth", ["lidar.encoder=" + kind.split(":")[1]])
        model = CoOcc(cfg).train()
        batch = random_batch(cfg, 2, (128, 224))
        model.loss(model(batch), batch)["loss"].backward()  # warm-up
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        for _ in range(2):
            model.zero_grad()
            model.loss(model(batch), batch)["loss"].backward()
        elapsed = (time.perf_counter() - t) / 2
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"seconds": elapsed, "peak_gb": peak / 1e6, "added_gb": (peak - base) / 1e6}))
    """
)


def probe(kind: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, kind], capture_output=True, text=True, check=True
    )
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    from coocc.config import PRESETS, load_config
    from coocc.models.coocc import CoOcc

    params = {
        p: sum(x.numel() for x in CoOcc(load_config(p), load_pretrained=False).parameters())
        for p in PRESETS
    }
    table = Table(title="parameters per preset")
    table.add_column("preset")
    table.add_column("parameters")
    for p, n in params.items():
        table.add_row(p, f"{n / 1e6:.1f} M")
    console.print(table)
    steps = {}
    for encoder in ("pooled", "sparse"):
        steps[f"tiny-synth:{encoder}"] = step = probe(f"train-step:{encoder}")
        console.print(
            f"tiny-synth ({encoder} LiDAR encoder), batch 2, 6 cams 128x224, CPU "
            f"forward+backward: {step['seconds']:.2f} s per step, peak RSS {step['peak_gb']:.2f} GB"
        )
    for encoder in ("pooled", "sparse"):
        steps[f"nusc-r50 lidar:{encoder}"] = step = probe(f"lidar:{encoder}")
        console.print(
            f"nusc-r50-256x704 LiDAR branch ({encoder}), 340k points of 10 sweeps, CPU "
            f"forward+backward: {step['seconds']:.2f} s, memory added {step['added_gb']:.2f} GB"
        )
    reordered, direct = probe("reordered"), probe("direct")
    render = Table(title="render heads on 3.76 M samples, C = 128, 100x100x8 volume")
    for col in ("form", "seconds", "memory added (GB)"):
        render.add_column(col)
    render.add_row(
        "first layers before lookup", f"{reordered['seconds']:.2f}", f"{reordered['added_gb']:.2f}"
    )
    render.add_row(
        "lookup of the C-channel volume", f"{direct['seconds']:.2f}", f"{direct['added_gb']:.2f}"
    )
    console.print(render)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "params": params,
                    "steps": steps,
                    "render_reordered": reordered,
                    "render_direct": direct,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
