"""The sparse convolution's torch path (what runs on CUDA): its kernel-map twin and its
gather–GEMM–scatter, before and after they were batched, on CPU.

Run: ``python -m benchmarks.sparse_twin [--baseline DIR] [--device cuda] [--json PATH]``
(``make bench-gpu`` runs it on CUDA, where the twin is what runs); ``DIR`` is an
earlier coocc's ``python/`` folder (e.g. ``git worktree add /tmp/old 921c4d7`` then
``--baseline /tmp/old/python``, the build whose twin looped over the offsets in Python).
Each version is timed in its own fresh process, alternating, ``--rounds`` times; a row is
the median over rounds of each round's median of ``--repeat`` calls.

Input: the §5 case of ``make bench``'s sparse rows, the voxels of 10 synthetic LiDAR
sweeps at 0.125 m on the nuScenes range (800×800×64, about 120k sites). Rows:

- kernel map, torch twin: SubM 3³ and regular 3³ stride 2 (``kernel_map(engine="torch")``).
- convolution forward+backward on the twin's SubM map, 16→16 and 64→64:
  ``grouping="bucket"`` (offsets of similar pair count in one ``bmm``) and ``"offset"``
  (one gather–mm–scatter per offset, the earlier code) — the current build only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def probe(repeat: int, with_grouping: bool, device: str) -> dict[str, float]:
    """This process's version of coocc on the case: row → median ms."""
    import torch

    from benchmarks.harness import median_ms
    from benchmarks.sparse import lidar_sites
    from coocc.ops import kernel_map

    torch.set_num_threads(os.cpu_count() or 1)
    dev = torch.device(device)
    sites, shape = lidar_sites(340_000)
    st = torch.from_numpy(sites).to(dev)

    def _median_ms(fn: Callable[[], Any], repeat: int) -> float:
        def synced() -> None:
            fn()
            if dev.type == "cuda":
                torch.cuda.synchronize()

        return median_ms(synced, repeat)

    out = {
        "kernel map twin, SubM 3^3": _median_ms(
            lambda: kernel_map(st, 1, shape, padding=1, subm=True, engine="torch"), repeat
        ),
        "kernel map twin, conv 3^3 /2": _median_ms(
            lambda: kernel_map(st, 1, shape, stride=2, padding=1, engine="torch"), repeat
        ),
    }
    if not with_grouping:
        return out
    from coocc.sparse.conv import sparse_conv

    kmap = kernel_map(st, 1, shape, padding=1, subm=True, engine="torch")
    torch.manual_seed(0)
    for c in (16, 64):
        feats = torch.randn(len(sites), c, device=dev)
        weight = torch.randn(c, 3, 3, 3, c, device=dev) * 0.1
        for grouping in ("bucket", "offset"):

            def fwd_bwd(
                g: str = grouping, f0: torch.Tensor = feats, w0: torch.Tensor = weight
            ) -> None:
                f = f0.clone().requires_grad_(True)
                w = w0.clone().requires_grad_(True)
                sparse_conv(f, w, kmap, len(sites), grouping=g).sum().backward()

            out[f"conv {c}->{c} fwd+bwd, grouping={grouping}"] = _median_ms(fwd_bwd, repeat)
    return out


def _run_probe(python_dir: Path, repeat: int, with_grouping: bool, device: str) -> dict[str, float]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(python_dir), str(ROOT)])
    cmd = [sys.executable, "-m", "benchmarks.sparse_twin", "--probe", str(repeat), "--device",
           device]  # fmt: skip
    if with_grouping:
        cmd.append("--grouping")
    res = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, help="an earlier coocc's python/ folder")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", type=Path, default=Path("bench-results/sparse_twin.json"))
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--probe", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--grouping", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe is not None:
        print(json.dumps(probe(args.probe, args.grouping, args.device)))
        return 0
    versions = {"now": ROOT / "python"}
    if args.baseline:
        if not (args.baseline / "coocc").is_dir():
            raise SystemExit(f"--baseline: {args.baseline} holds no coocc package")
        versions["baseline"] = args.baseline
    rounds: dict[str, list[dict[str, float]]] = {v: [] for v in versions}
    for r in range(args.rounds):
        for name, tree in versions.items():
            rounds[name].append(_run_probe(tree, args.repeat, name == "now", args.device))
            print(f"round {r + 1}/{args.rounds}: {name} done", flush=True)
    table = {
        name: {row: statistics.median(x[row] for x in runs) for row in runs[0]}
        for name, runs in rounds.items()
    }
    print(f"{'row':<40}" + "".join(f"{v:>12}" for v in versions))
    for row in table["now"]:
        cells = "".join(
            f"{table[v][row]:>10.0f}ms" if row in table[v] else f"{'':>12}" for v in versions
        )
        print(f"{row:<40}{cells}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    meta = {"device": args.device, "versions": {k: str(v) for k, v in versions.items()}}
    args.json.write_text(json.dumps({**meta, "rows_ms": table}, indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
