"""Scoring a model under the robustness table's test-time conditions: each condition in
its own pass over the split, against the experiment runner's grouped passes
(:func:`coocc.evaluation.score_conditions`, each sample read and its unchanged images
encoded once per group), with the scores checked equal.

Run: ``make bench-scoring`` (or ``python -m benchmarks.scoring [--config C] [--data D]
[--samples N] [--ckpt last.pt]``). Without ``--ckpt`` the model is the config's, untrained
(seed 0): the cost of a forward does not depend on the weights beyond how many voxels the
light decoder refines.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from coocc.config import load_config
from coocc.data.build import Dataset, open_dataset
from coocc.evaluation import score_conditions, score_model
from coocc.experiments.runner import SCORING_GROUP
from coocc.experiments.tables import ROBUSTNESS_CONDITIONS
from coocc.models.coocc import CoOcc
from coocc.predict import load_model


class _First(torch.utils.data.Dataset):  # type: ignore[type-arg]
    """The first ``n`` samples of a dataset, still requiring GT (what scoring checks)."""

    def __init__(self, ds: Dataset, n: int) -> None:
        self.ds, self.n, self.require_gt = ds, min(n, len(ds)), True

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> object:
        return self.ds[i]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default="nusc-sim")
    ap.add_argument("--data", default="data/nusc-sim")
    ap.add_argument("--split", default="val")
    ap.add_argument("--samples", type=int, default=3)
    ap.add_argument("--ckpt", type=Path)
    args = ap.parse_args()
    cpu = torch.device("cpu")
    if args.ckpt is not None:
        cfg, model = load_model(args.ckpt, device=cpu)
    else:
        cfg = load_config(args.config)
        torch.manual_seed(0)
        model = CoOcc(cfg).eval()
    ds = _First(open_dataset(args.data, args.split, cfg, train=False), args.samples)
    conditions = [
        c for c in ROBUSTNESS_CONDITIONS if c.applies(cfg.camera.enabled, cfg.lidar.enabled)
    ]
    score_model(model, ds, cfg, cpu, conditions[0])  # warm-up: allocator, pooling plan
    t = time.perf_counter()
    alone = [score_model(model, ds, cfg, cpu, c) for c in conditions]
    one_by_one = time.perf_counter() - t
    t = time.perf_counter()
    grouped = []
    for i in range(0, len(conditions), SCORING_GROUP):
        grouped += score_conditions(model, ds, cfg, cpu, conditions[i : i + SCORING_GROUP])
    in_groups = time.perf_counter() - t
    if [s.to_json() for s in alone] != [s.to_json() for s in grouped]:
        raise SystemExit("the grouped scores differ from the one-by-one scores")
    per = len(conditions) * len(ds)
    print(
        f"{cfg.name}: {len(conditions)} conditions × {len(ds)} samples; one pass per "
        f"condition {one_by_one:.1f} s ({one_by_one / per:.2f} s a scoring), grouped by "
        f"{SCORING_GROUP} {in_groups:.1f} s ({in_groups / per:.2f} s): "
        f"{one_by_one / in_groups:.2f}× (scores equal)"
    )


if __name__ == "__main__":
    main()
