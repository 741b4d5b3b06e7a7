"""The demo's CPU training step, side by side: allocator, competing load, code version.

Run: ``make bench-step`` (or ``python -m benchmarks.step [--baseline DIR] [--json PATH]``).
Every row is the median of ``--steps`` optimiser steps of ``configs/demo.toml`` on the
demo data (after two warm-up steps) in a fresh process with the same seeds:

- ``glibc defaults`` / ``coocc's malloc tunables`` (:mod:`coocc.runtime`, what the
  ``coocc`` command runs under);
- idle, or beside one busy process at nice 19 (a second job on a 2-core machine);
- ``--baseline DIR``: also the coocc package in DIR (a build of an earlier commit,
  ``python/`` with its native module), under the same conditions.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

console = Console(width=None if sys.stdout.isatty() else 160)

_PROBE = """
import json, resource, statistics, sys, tempfile, time
import torch
from benchmarks.profile import DEMO_DATA, train_step
from coocc.config import load_config
from coocc.training.trainer import Trainer
steps = int(sys.argv[1])
with tempfile.TemporaryDirectory() as out:
    trainer = Trainer(load_config("configs/demo.toml"), DEMO_DATA, out, val_split=None,
                      progress=False)
    trainer.network.train()
    batches = iter(trainer._batches())
    for _ in range(2):
        train_step(trainer, batches)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        train_step(trainer, batches)
        times.append(time.perf_counter() - t)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / steps
    trainer.close()
print(json.dumps({"median_s": statistics.median(times), "faults": faults,
                  "threads": torch.get_num_threads()}))
"""

_BUSY = "while True: pass"


def run_probe(steps: int, *, tuned: bool, busy: bool, baseline: Path | None) -> dict[str, Any]:
    from coocc.runtime import tuned_environment

    env = dict(os.environ)
    env.pop("GLIBC_TUNABLES", None)
    if tuned:
        env = tuned_environment(env) or env
    root = str(Path.cwd())
    env["PYTHONPATH"] = os.pathsep.join([str(baseline), root] if baseline else [root])
    competitor = (
        subprocess.Popen(["nice", "-n", "19", sys.executable, "-c", _BUSY]) if busy else None
    )
    try:
        time.sleep(0.5 if busy else 0.0)
        out = subprocess.run(
            [sys.executable, "-c", _PROBE, str(steps)],
            capture_output=True,
            text=True,
            check=True,
            env=env,
        )
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=5, help="timed steps per row")
    parser.add_argument("--baseline", type=Path, help="an earlier coocc's python/ folder")
    parser.add_argument("--no-busy", action="store_true", help="skip the competing-load rows")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    from benchmarks.profile import DEMO_DATA, ensure_demo_data

    ensure_demo_data(DEMO_DATA)
    versions: list[tuple[str, Path | None]] = [("this tree", None)]
    if args.baseline:
        versions.append((f"baseline {args.baseline}", args.baseline))
    rows = []
    for busy in (False,) if args.no_busy else (False, True):
        for name, tree in versions:
            for tuned in (False, True):
                r = run_probe(args.steps, tuned=tuned, busy=busy, baseline=tree)
                rows.append(
                    {
                        "code": name,
                        "malloc": "coocc tunables" if tuned else "glibc defaults",
                        "load": "1 busy process (nice 19)" if busy else "idle",
                        **r,
                    }
                )
                console.print(rows[-1])
    best = next(r["median_s"] for r in rows if r["code"] == "this tree" and r["load"] == "idle"
                and r["malloc"] == "coocc tunables")  # fmt: skip
    table = Table(title="demo training step (median s; ratio = row / this tree, tunables, idle)")
    for col in ("code", "malloc", "load", "step s", "ratio", "faults/step", "threads"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["code"], r["malloc"], r["load"], f"{r['median_s']:.2f}",
            f"{r['median_s'] / best:.2f}x", f"{r['faults']:,.0f}", str(r["threads"]),
        )  # fmt: skip
    console.print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows}, indent=2))
        console.print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
