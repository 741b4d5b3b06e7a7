"""A benchmark protocol that decides: coocc and each peer timed alternately in fresh
processes, the median of the per-pair ratios with its interquartile range, and a target
"met" only when the lower quartile clears it.

Run: ``make bench`` (or ``python -m benchmarks.protocol [--pairs N] [--only NAME]
[--json PATH] [--quick]``). One contest is one case: a reference (coocc) and its peers.
A round runs each of them once in its own new Python process (its inputs built there, one
warm-up, then the median of ``repeat`` calls); rounds alternate the order (A B …, then
… B A), so a drift of the VM's speed during a round falls on both sides. The ratio of a
pair is peer time / coocc time in the same round (> 1: coocc is faster).

Why: on a shared 2-core VM one process's median moves 2× between runs minutes apart
(KNN 100×100×8 against pykdtree read 5.8× and then 2.4×); the spread across rounds is the
measurement's own error bar, and only a ratio whose lower quartile clears the target is
reported as met.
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.contests import CONTESTS, Contest


@dataclass
class Outcome:
    """A contest's rounds: per impl its probe times (ms, one per round), and per peer the
    per-pair ratios with their quartiles."""

    contest: str
    reference: str
    times_ms: dict[str, list[float]]
    ratios: dict[str, list[float]]
    targets: list[dict[str, Any]]


def quartiles(values: list[float]) -> tuple[float, float, float]:
    q1, q2, q3 = np.percentile(np.asarray(values, dtype=np.float64), [25, 50, 75])
    return float(q1), float(q2), float(q3)


def verdict(ratios: list[float], target: float | None) -> dict[str, Any]:
    """The target is met when the lower quartile of the per-pair ratios reaches it."""
    q1, q2, q3 = quartiles(ratios)
    met = None if target is None else q1 >= target
    return {"target": target, "median": q2, "q1": q1, "q3": q3, "met": met}


def contests() -> list[Contest]:
    return CONTESTS


def find(name: str) -> Contest:
    for c in contests():
        if c.name == name:
            return c
    raise SystemExit(f"benchmarks.protocol: no contest named {name!r}")


def probe(name: str, impl: str, quick: bool) -> float:
    """In this (fresh) process: ``impl`` of contest ``name``, its median ms."""
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    contest = find(name)
    fn = contest.setup(quick)[impl]
    fn()  # warm-up: first-call costs (allocation, thread pool) are not the kernel's
    times = []
    for _ in range(contest.repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def run_probe(contest: Contest, impl: str, quick: bool) -> float:
    env = dict(os.environ, **contest.env.get(impl, {}))
    cmd = [sys.executable, "-m", "benchmarks.protocol", "--probe", contest.name, impl]
    out = subprocess.run(
        [*cmd, *(["--quick"] if quick else [])],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"probe {contest.name!r} / {impl!r} failed: {last}")
    return float(json.loads(out.stdout.strip().splitlines()[-1])["ms"])


def play(contest: Contest, pairs: int, quick: bool, log: Callable[[str], None]) -> Outcome:
    impls = [contest.reference, *contest.targets]
    times: dict[str, list[float]] = {i: [] for i in impls}
    for r in range(pairs):
        for impl in impls if r % 2 == 0 else impls[::-1]:
            times[impl].append(run_probe(contest, impl, quick))
        log(f"  round {r + 1}/{pairs}: " + ", ".join(f"{i} {times[i][-1]:.1f} ms" for i in impls))
    ref = times[contest.reference]
    ratios = {p: [t / b for t, b in zip(times[p], ref, strict=True)] for p in contest.targets}
    targets = [{"peer": p, **verdict(ratios[p], goal)} for p, goal in contest.targets.items()]
    if contest.absolute_ms is not None:
        q1, q2, q3 = quartiles(ref)
        targets.append(
            {"peer": None, "target_ms": contest.absolute_ms, "median_ms": q2, "q1_ms": q1,
             "q3_ms": q3, "met": q3 <= contest.absolute_ms}
        )  # fmt: skip
    return Outcome(contest.name, contest.reference, times, ratios, targets)


def render(outcomes: list[Outcome], pairs: int) -> str:
    """The outcomes as a markdown table: one line per (contest, peer)."""
    lines = [
        f"| case | coocc ms (median) | peer | peer / coocc, median [IQR] over {pairs} "
        "pairs | target | met (lower quartile) |",
        "|---|---|---|---|---|---|",
    ]
    for o in outcomes:
        ref = quartiles(o.times_ms[o.reference])[1]
        for t in o.targets:
            if t["peer"] is None:
                lines.append(
                    f"| {o.contest} | {t['median_ms']:.1f} [{t['q1_ms']:.1f}, {t['q3_ms']:.1f}] "
                    f"| (absolute) | | ≤ {t['target_ms']:.0f} ms | "
                    f"{'yes' if t['met'] else 'no'} |"
                )
                continue
            goal = "" if t["target"] is None else f"≥ {t['target']:g}×"
            met = "" if t["met"] is None else ("yes" if t["met"] else "no")
            lines.append(
                f"| {o.contest} | {ref:.1f} | {t['peer']} | {t['median']:.2f}× "
                f"[{t['q1']:.2f}, {t['q3']:.2f}] | {goal} | {met} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=7, help="rounds per contest (≥ 7)")
    parser.add_argument("--only", action="append", help="contests whose name contains this")
    parser.add_argument("--quick", action="store_true", help="small inputs (smoke test)")
    parser.add_argument("--json", type=Path, help="write every round and verdict here")
    parser.add_argument("--md", type=Path, help="write the table (markdown) here")
    parser.add_argument("--list", action="store_true", help="print the contests' names")
    parser.add_argument("--probe", nargs=2, metavar=("CONTEST", "IMPL"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe:
        print(json.dumps({"ms": probe(*args.probe, args.quick)}))
        return 0
    chosen = [c for c in contests() if not args.only or any(s in c.name for s in args.only)]
    if args.list:
        print("\n".join(c.name for c in chosen))
        return 0
    if not chosen:
        raise SystemExit(f"benchmarks.protocol: no contest matches --only {args.only}")
    if args.pairs < 1:
        raise SystemExit("benchmarks.protocol: --pairs must be ≥ 1")
    outcomes = []
    for c in chosen:
        print(f"{c.name} ({c.reference} against {', '.join(c.targets) or 'its limit'})")
        outcomes.append(play(c, args.pairs, args.quick, print))
    table = render(outcomes, args.pairs)
    print(table)
    meta = {"machine": platform.platform(), "cpus": os.cpu_count(), "pairs": args.pairs,
            "quick": args.quick}  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"meta": meta, "outcomes": [asdict(o) for o in outcomes]}
        args.json.write_text(json.dumps(payload, indent=2))
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
