"""One CPU training step, profiled: where the time and the memory go.

Run: ``make profile`` (or ``python -m benchmarks.profile [--config C ...] [--md PATH]``).
For each config a :class:`coocc.training.trainer.Trainer` is built on ``--data`` (default
the demo's synthetic data, ``data/demo``, written by ``coocc synth`` when missing; another
config's data, e.g. ``make openocc``'s ``data/openocc``, must exist), warmed up for two steps,
then ``--steps`` steps run under ``torch.profiler``. Reported per step: wall time by phase
(data, forward by model part, loss, backward, optimiser), the top ops by self CPU time,
and the minor page faults (memory the allocator hands back to the OS and touches again).
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from torch.profiler import ProfilerActivity, profile, record_function

console = Console(width=None if sys.stdout.isatty() else 160)
DEMO_DATA = Path("data/demo")
PARTS = ("camera", "lidar", "fusion", "adapt", "decoder")


def ensure_demo_data(root: Path) -> None:
    """The demo's training split (``make demo``'s first command) when it is missing."""
    if (root / "index_train.json").exists():
        return
    subprocess.run(
        ["coocc", "synth", "--out", str(root), "--samples", "40", "--seed", "1000",
         "--split", "train"],
        check=True,
    )  # fmt: skip


@contextlib.contextmanager
def labelled_parts(model: torch.nn.Module) -> Iterator[None]:
    """Wraps the forward of each model part in a profiler range named after it."""
    handles = []
    for name in PARTS:
        part = getattr(model, name, None)
        if part is None:
            continue
        ranges: list[Any] = []

        def enter(_m: Any, _a: Any, n: str = name, r: list[Any] = ranges) -> None:
            r.append(record_function(f"forward/{n}"))
            r[-1].__enter__()

        def leave(_m: Any, _a: Any, _o: Any, r: list[Any] = ranges) -> None:
            r.pop().__exit__(None, None, None)

        handles += [part.register_forward_pre_hook(enter), part.register_forward_hook(leave)]
    try:
        yield
    finally:
        for h in handles:
            h.remove()


def train_step(trainer: Any, batches: Iterator[Any]) -> None:
    """One optimiser step of ``trainer`` (micro-batch accumulation as the trainer does)."""
    from coocc.data.batch import to_device

    for _ in range(trainer.accumulate):
        with record_function("phase/data"):
            batch = to_device(next(batches), trainer.info.device)
        with record_function("phase/forward+loss"):
            out = trainer.network(batch)
        with record_function("phase/backward"):
            (out["loss"] / trainer.accumulate).backward()
    with record_function("phase/optimiser"):
        torch.nn.utils.clip_grad_norm_(trainer.model.parameters(), trainer.cfg.optim.grad_clip)
        trainer.optimizer.step()
        trainer.optimizer.zero_grad(set_to_none=True)


def profile_config(config: str, steps: int, data: Path = DEMO_DATA) -> dict[str, Any]:
    from coocc.config import load_config
    from coocc.training.trainer import Trainer

    cfg = load_config(config)
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(cfg, data, out, val_split=None, progress=False)
        try:
            trainer.network.train()
            batches = iter(trainer._batches())
            for _ in range(2):  # warm-up: allocator pools, thread pools, lazy inits
                train_step(trainer, batches)
            faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = time.perf_counter()
            for _ in range(steps):
                train_step(trainer, batches)
            wall = (time.perf_counter() - t0) / steps
            faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0) / steps
            with (
                labelled_parts(trainer.model),
                profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof,
            ):
                for _ in range(steps):
                    train_step(trainer, batches)
        finally:
            trainer.close()
    events = prof.key_averages()
    total_us = sum(e.self_cpu_time_total for e in events)
    ranges = {
        e.key: e.cpu_time_total / steps / 1e3
        for e in events
        if e.key.startswith(("phase/", "forward/"))
    }
    ops = sorted(
        (e for e in events if not e.key.startswith(("phase/", "forward/"))),
        key=lambda e: e.self_cpu_time_total,
        reverse=True,
    )
    top = [
        {
            "op": e.key,
            "self_ms": e.self_cpu_time_total / steps / 1e3,
            "share": e.self_cpu_time_total / max(total_us, 1),
            "calls": e.count // steps,
            "alloc_mb": max(e.self_cpu_memory_usage, 0) / steps / 2**20,
        }
        for e in ops[:15]
    ]
    return {
        "config": config,
        "step_s": wall,
        "minor_faults": faults,
        "threads": torch.get_num_threads(),
        "ranges_ms": ranges,
        "top": top,
    }


def markdown(results: list[dict[str, Any]]) -> str:
    lines = []
    for r in results:
        lines += [
            f"### `{r['config']}`",
            "",
            f"Step (unprofiled): **{r['step_s']:.2f} s**, {r['minor_faults']:,.0f} minor "
            f"page faults per step, {r['threads']} torch threads.",
            "",
            "| range | ms per step |",
            "|---|---:|",
        ]
        lines += [f"| {k} | {v:.0f} |" for k, v in sorted(r["ranges_ms"].items())]
        lines += [
            "",
            "| op | self ms | share | calls | MB allocated |",
            "|---|---:|---:|---:|---:|",
        ]
        lines += [
            f"| `{t['op']}` | {t['self_ms']:.0f} | {100 * t['share']:.1f} % | {t['calls']} "
            f"| {t['alloc_mb']:.0f} |"
            for t in r["top"]
        ]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--config", action="append", help="config file or preset (repeatable)")
    parser.add_argument("--steps", type=int, default=2, help="profiled steps per config")
    parser.add_argument("--md", type=Path, help="also write the tables (markdown) here")
    parser.add_argument(
        "--data", type=Path, default=DEMO_DATA, help=f"dataset root (default {DEMO_DATA})"
    )
    args = parser.parse_args(argv)
    # Profile the process the ``coocc`` command runs in (COOCC_MALLOC=system: glibc's).
    try:
        from coocc.runtime import reexec_with_tuned_malloc
    except ImportError:  # an earlier coocc on PYTHONPATH, profiled as it ran
        pass
    else:
        reexec_with_tuned_malloc()
    if args.data == DEMO_DATA:
        ensure_demo_data(DEMO_DATA)
    elif not (args.data / "index_train.json").exists():
        parser.error(f"argument --data: no index_train.json in {args.data}")
    configs = args.config or ["configs/demo.toml"]
    results = [profile_config(c, args.steps, args.data) for c in configs]
    text = markdown(results)
    console.print(text)
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(text + "\n")
        console.print(f"wrote {args.md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
