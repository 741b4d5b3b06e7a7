"""The prepared GPU check (one short script): inference latency and peak GPU memory of the
paper's two nuScenes settings, next to the paper's numbers on one A40 (0.45 s / 10.75 GB
at R50 256×704, 0.58 s / 11.78 GB at R101 896×1600), in fp32 and under AMP.

Run on a CUDA machine: ``python -m benchmarks.gpu --json bench-results/gpu.json``, or
``make bench-gpu``, which also runs the ``gpu``-marked tests.
``--device cpu --presets tiny-synth`` runs the same code path on a CPU.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from benchmarks.batches import random_batch
from coocc.config import load_config
from coocc.data.batch import to_device
from coocc.models.coocc import CoOcc

PAPER = {"nusc-r50-256x704": (0.45, 10.75), "nusc-r101-896x1600": (0.58, 11.78)}


def measure(preset: str, device: torch.device, amp: bool, repeats: int) -> dict[str, float]:
    cfg = load_config(preset)
    torch.manual_seed(0)
    model = CoOcc(cfg).to(device).eval()
    batch = random_batch(cfg, 1, cfg.camera.image_size, n_points=34_000)
    batch = to_device(batch, device)

    def run() -> None:
        with torch.no_grad(), torch.autocast(device.type, enabled=amp):
            model(batch).logits.argmax(1)
        if device.type == "cuda":
            torch.cuda.synchronize()

    for _ in range(3):
        run()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        times.append(time.perf_counter() - t)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    return {"seconds": statistics.median(times), "peak_gib": peak}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=list(PAPER))
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("no CUDA device: nothing to measure", file=sys.stderr)
        return 2
    name = torch.cuda.get_device_name() if device.type == "cuda" else "cpu"
    table = Table(title=f"inference, batch 1, {name}")
    for col in ("preset", "precision", "latency s", "peak GiB", "paper (A40) s / GB"):
        table.add_column(col)
    rows = []
    for preset in args.presets:
        for amp in (False, True):
            r = measure(preset, device, amp, args.repeats)
            paper = PAPER.get(preset)
            rows.append({"preset": preset, "amp": amp, "device": name, **r})
            ref = f"{paper[0]} / {paper[1]}" if paper else "—"
            precision = "amp" if amp else "fp32"
            table.add_row(preset, precision, f"{r['seconds']:.3f}", f"{r['peak_gib']:.2f}", ref)
    Console().print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
