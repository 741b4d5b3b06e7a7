"""Running a table: every row × seed trained once and scored under the table's
conditions, resumably.

The run store (``--runs``, default ``OUT/runs``) holds one folder per trained model,
named by a digest of its resolved configuration and training data, so rows of different
tables with the same configuration share one model::

    RUNS/.lock                  held by the experiment using the store
    RUNS/<digest>/              a `coocc train` run directory (config.json, last.pt, ...)
                  train.json    written when training finished: steps, seconds, loss terms
                  evals-<e>.json condition name → its Scores on evaluation set e
                  diagnosis-<e>.json what the model does with what its sensors see there
                  error.txt, error.log  the last error of this run (removed on success)
    RUNS/baseline-<digest>.json the trivial baseline on the evaluation split

``e`` is a digest of the evaluation data's path and split, so scoring the same models on
another split or dataset never reads the scores of the first.

A finished step is never redone: a run with ``train.json`` is not retrained, a condition
in ``evals.json`` not rescored; a run interrupted after its first checkpoint continues
from ``last.pt`` (the trainer's exact resume), one interrupted before it starts again.
A run that fails (a bad row, a non-finite loss, a full disk) records its one-line error
and the table goes on with the other runs; the next invocation tries it again.

The store is scratch; a table's ``results.json`` is the lasting record. ``--reuse FILE``
fills the store's absent folders from one (its runs' ``train.json`` and scores, no model),
so a fresh checkout extends committed tables without training their models again.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import statistics
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from rich.console import Console

from coocc.atomic import write_text_atomic
from coocc.config import CoOccConfig, config_keys, dump_config, load_config
from coocc.data.build import open_dataset
from coocc.data.errors import error_line
from coocc.distributed import resolve_device
from coocc.evaluation import (
    Condition,
    Metric,
    NotApplicable,
    Outcome,
    PerturbationError,
    Scores,
    score_baseline,
    score_conditions,
)
from coocc.evaluation.scores import outcomes_from_json, outcomes_to_json
from coocc.experiments.diagnose import model_statistics
from coocc.experiments.effects import PairedEffect, seeds_for_mde
from coocc.experiments.results_file import load_results
from coocc.experiments.tables import Row, Table
from coocc.json_fields import FieldError
from coocc.training.run_dir import RunDirLock, read_jsonl
from coocc.training.trainer import Trainer

EVAL_SEED = 0
"""Seed of every test-time perturbation: each model sees the same calibration errors and
the same dropped points."""

SCORING_GROUP = 6
"""Conditions scored in one pass over the evaluation split (the work a stop can lose)."""


@dataclass(frozen=True)
class Experiment:
    """What every row of a table shares: base config, data, seeds, budget, evaluation."""

    base: str
    data: Path
    out: Path
    runs: Path
    seeds: int = 3
    budget_steps: int | None = None
    budget_minutes: float | None = None
    sets: tuple[str, ...] = ()
    data_miscalib: Path | None = None
    train_split: str = "train"
    val_split: str = "val"
    device: str = "auto"
    target_mde: float | None = None
    """mIoU points: the rows of a table's headline comparisons get seeds beyond ``seeds``
    until each comparison's MDE is at most this (None: ``seeds`` for every row)."""
    max_seeds: int = 20  # the most seeds a headline row gets

    def budget_overrides(self) -> list[str]:
        out = []
        if self.budget_steps is not None:
            out.append(f"train.max_steps={self.budget_steps}")
        if self.budget_minutes is not None:
            out.append(f"train.time_limit_s={60 * self.budget_minutes}")
        return out

    def config(self, row: Row, seed: int) -> CoOccConfig:
        """The row's resolved configuration for ``seed`` (a ConfigError names a bad key)."""
        halved = []
        if row.halved_keys:
            base = json.loads(dump_config(load_config(self.base, self.sets)))
            for key in row.halved_keys:
                halved.append(f"{key}={int(key.of_dict(base)) // 2}")
        # Scored once, after training, unless the row asks for a learning curve.
        overrides = ["train.eval_every=0", *self.sets, *halved, *row.overrides]
        overrides += [*self.budget_overrides(), f"train.seed={seed}"]
        return load_config(self.base, overrides)

    @property
    def eval_key(self) -> str:
        """Names the evaluation set (data path and split) in a run's score files."""
        return eval_key(self.data, self.val_split)

    def train_data(self, row: Row) -> Path:
        if row.data == "main":
            return self.data
        if self.data_miscalib is None:
            raise ValueError(
                f"row {row.label!r} trains on miscalibrated data: pass --data-miscalib DIR "
                "(a dataset written by `coocc synth --miscalib-rot/--miscalib-trans`)"
            )
        return self.data_miscalib


# Options added to the configuration after a run store was first filled. While one holds
# its default it stays out of the key: the stored models were trained as that default
# behaves, so a new option does not orphan them; set to anything else it is part of the key.
KEYS_ADDED_WITH_NEUTRAL_DEFAULTS = config_keys(
    "data.train_mask", "data.kitti_pre2020_voxels", "camera.depth_topk", "camera.input",
    "camera.image_scale", "camera.channel_order", "camera.frozen_stem",
    "lidar.point_features", "fusion.shared_gate", "render.head_width",
    "render.density_hidden_layers", "render.colour_hidden_layers", "render.xavier_init",
    "optim.norm_decay", "data.kitti_cameras", "optim.schedule", "optim.min_lr_ratio",
    "optim.warmup_steps", "optim.warmup_ratio", "optim.backbone_lr_mult", "loss.depth_kind",
    "loss.depth_sigma", "data.image_rotation_deg", "camera.neck_norm",
    "render.depth_loss", "lidar.encoder_backend", "data.image_decode",
    "decoder.refine_threshold",
)  # fmt: skip


def learning_curve(run_dir: Path) -> list[dict[str, Any]]:
    """The validation scores the trainer logged (``metrics.jsonl``): one {"step", "eval"}
    per evaluation (``eval`` a :class:`~coocc.evaluation.Scores` JSON), in step order,
    the last one kept where a resumed run scored a step twice."""
    points: dict[int, dict[str, Any]] = {}
    for entry in read_jsonl(run_dir / "metrics.jsonl"):
        scores, step = entry.get("eval"), entry.get("step")
        if isinstance(scores, dict) and isinstance(step, int):
            points[step] = {"step": step, "eval": Scores.from_json(scores).to_json()}
    return [points[s] for s in sorted(points)]


def learning_curve_points(record: RunRecord) -> list[tuple[int, Scores]]:
    """A run's learning curve (its ``train.json``'s ``curve``) as (step, scores)."""
    curve = (record.train or {}).get("curve") or []
    return [(int(p["step"]), Scores.from_json(p["eval"])) for p in curve]


def percent(scores: Scores | None, key: Metric = "miou", box: str = "all") -> float | None:
    """A metric of ``scores`` in percent, or None (no scores, no such box, NaN)."""
    region = None if scores is None else scores.box(box)
    if region is None or math.isnan(region.metric(key)):
        return None
    return 100 * region.metric(key)


def metric(
    record: RunRecord, condition: str, key: Metric = "miou", box: str = "all"
) -> float | None:
    """A run's metric in percent under ``condition``, or None (not run, failed, n/a)."""
    return percent(record.scores(condition), key, box)


def run_digest(cfg: CoOccConfig, data: Path) -> str:
    """The run store's key: the resolved configuration and the training data's path."""
    resolved = json.loads(dump_config(cfg))
    defaults = json.loads(dump_config(CoOccConfig()))
    for key in KEYS_ADDED_WITH_NEUTRAL_DEFAULTS:
        if key.of_dict(resolved) == key.of_dict(defaults):
            key.remove_from(resolved)
    text = json.dumps(resolved, indent=2) + "\n" + os.path.realpath(data)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def eval_key(data: str | Path, split: str) -> str:
    """The evaluation set's name: a digest of its data's real path and its split."""
    text = json.dumps([os.path.realpath(data), split])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


@dataclass
class RunRecord:
    """One row × seed: where its model lives and what is known about it."""

    row: str
    seed: int
    run: str | None = None
    config: dict[str, Any] | None = None
    train: dict[str, Any] | None = None
    evals: dict[str, Outcome] = field(default_factory=dict)
    diagnosis: dict[str, Any] | None = None
    error: str | None = None

    def scores(self, condition: str) -> Scores | None:
        """The run's scores under ``condition``, or None (not run, failed, n/a)."""
        outcome = self.evals.get(condition)
        return outcome if isinstance(outcome, Scores) else None

    def as_json(self) -> dict[str, Any]:
        return {
            "row": self.row, "seed": self.seed, "run": self.run, "config": self.config,
            "train": self.train, "evals": outcomes_to_json(self.evals),
            "diagnosis": self.diagnosis, "error": self.error,
        }  # fmt: skip


@dataclass(frozen=True)
class BaselineFailure:
    """The trivial baseline could not be scored; a table shows why."""

    message: str


Baseline = Scores | BaselineFailure | None
"""The trivial baseline of a table's evaluation set (None: not computed)."""


def loss_summary(run_dir: Path, tail: float = 0.25) -> dict[str, float]:
    """Each logged loss term averaged over the last ``tail`` of the run's steps."""
    records = [r for r in read_jsonl(run_dir / "metrics.jsonl") if "loss" in r]
    if not records:
        return {}
    last = records[-max(1, math.ceil(tail * len(records))) :]
    keys = sorted({k for r in last for k in r if k.startswith("loss")})
    return {k: statistics.fmean(r[k] for r in last if k in r) for k in keys}


RunState = Literal["done", "score", "resume", "train", "error"]


@dataclass(frozen=True)
class PlannedRun:
    """What running the table would do for one row × seed: ``done`` (nothing), ``score``
    (trained; ``scorings`` conditions to score, a pending diagnosis counted as one),
    ``resume`` (a checkpoint, not finished), ``train`` (from scratch), ``error`` (its
    config fails: ``detail``)."""

    row: str
    seed: int
    run: str | None
    state: RunState
    scorings: int = 0
    detail: str = ""


@dataclass(frozen=True)
class Plan:
    """A table's pending work and its training time, estimated from finished runs."""

    runs: tuple[PlannedRun, ...]
    measured: tuple[float, ...]
    """Training seconds of the store's finished runs (the table's own where it has some,
    else every run in the store; a run reused from a results file counts with the time it
    took where it was trained). They include whatever else ran on the machine meanwhile,
    so the estimate is a range: from the fastest to the median."""

    def count(self, state: RunState) -> int:
        return sum(1 for r in self.runs if r.state == state)

    @property
    def to_train(self) -> int:
        """Runs to train, a resumed one counted whole (the part it has done is not known
        without reading its checkpoint)."""
        return self.count("train") + self.count("resume")

    def per_run(self) -> tuple[float, float] | None:
        """The fastest and the median finished run's training seconds (None: none)."""
        if not self.measured:
            return None
        return min(self.measured), statistics.median(self.measured)

    def summary(self) -> list[str]:
        """Two lines: the runs by state, and the training time left."""
        counts = ", ".join(f"{self.count(s)} {s}" for s in ("done", "score", "resume", "train"))
        lines = [f"{len(self.runs)} runs: {counts}"]
        rates = self.per_run()
        if rates is None:
            return [*lines, "training time: not known (the store holds no finished run)"]
        fast, typical = rates
        n = self.to_train
        return [
            *lines,
            f"training ≈ {format_clock(n * fast)}–{format_clock(n * typical)} for {n} run(s), "
            f"at the fastest / the median of {len(self.measured)} finished run(s) "
            f"({format_clock(fast)} / {format_clock(typical)} a run); scoring not included",
        ]


class TableRunner:
    """Trains and scores one table's rows × seeds in ``experiment.runs``; ``reuse`` names
    committed ``results.json`` files whose finished runs fill the store's absent folders."""

    def __init__(
        self, experiment: Experiment, table: Table, console: Console,
        reuse: tuple[Path, ...] = (),
    ) -> None:  # fmt: skip
        self.experiment, self.table, self.console = experiment, table, console
        self.reuse = reuse
        self.device = resolve_device(experiment.device)

    def run(self) -> tuple[list[RunRecord], Baseline]:
        """Every row × seed (seed-major: the first seed of every row before the second),
        then the trivial baseline; returns the records and the baseline's scores."""
        self.experiment.runs.mkdir(parents=True, exist_ok=True)
        lock = RunDirLock(self.experiment.runs, option="--runs")
        try:
            for path in self.reuse:
                count = reuse_results(path, self.experiment)
                self.console.print(f"reused {count} finished run(s) from {path}", soft_wrap=True)
            for line in self.plan().summary():  # the ETA before the first run has one
                self.console.print(line, soft_wrap=True)
            tasks = [
                (row, seed) for seed in range(self.experiment.seeds) for row in self.table.rows
            ]
            records, durations = [], []
            started = time.perf_counter()
            while tasks:
                for i, (row, seed) in enumerate(tasks, 1):
                    t0 = time.perf_counter()
                    record, worked = self._run_one(row, seed, f"[{i}/{len(tasks)}]")
                    records.append(record)
                    if worked:
                        durations.append(time.perf_counter() - t0)
                        left = sum(1 for r, s in tasks[i:] if not self._finished(r, s))
                        eta = statistics.fmean(durations) * left
                        self.console.print(
                            f"  done in {format_clock(durations[-1])}; elapsed "
                            f"{format_clock(time.perf_counter() - started)}, "
                            f"ETA {format_clock(eta)} ({left} run(s) to go)"
                        )
                tasks = self.more_seeds(records)
                if tasks:
                    seeds = sorted({s for _, s in tasks})
                    self.console.print(
                        f"headline comparisons above MDE {self.experiment.target_mde}: seeds "
                        f"{seeds[0]}–{seeds[-1]} of {len({r.label for r, _ in tasks})} row(s)",
                        soft_wrap=True,
                    )
            baseline = self._baseline(records)
        finally:
            lock.release()
        return records, baseline

    def collect(self) -> tuple[list[RunRecord], Baseline]:
        """What the store already holds for every row × seed, training and scoring
        nothing and taking no lock (a report while another table runs); the baseline
        only if it was computed."""
        records: list[RunRecord] = []
        tasks = [(row, seed) for seed in range(self.experiment.seeds) for row in self.table.rows]
        while tasks:
            for row, seed in tasks:
                record = RunRecord(row.label, seed)
                try:
                    cfg = self.experiment.config(row, seed)
                    digest = run_digest(cfg, self.experiment.train_data(row))
                except ValueError as e:
                    record.error = str(e)
                else:
                    record.run, record.config = digest, json.loads(dump_config(cfg))
                    self._load(record, self.experiment.runs / digest)
                records.append(record)
            # The seeds a run added, as far as the store holds them.
            tasks = [
                (row, seed) for row, seed in self.more_seeds(records) if self._finished(row, seed)
            ]
        configs = [r.config for r in records if r.config is not None]
        return records, self._cached_baseline(configs[0]) if configs else None

    def plan(self) -> Plan:
        """What :meth:`run` would do now, training and scoring nothing: every row × seed
        the store holds or the table asks for, with the headline seeds a target MDE adds
        (estimated from the scores so far, as :meth:`run` does after its first pass)."""
        records, _ = self.collect()
        by_label = {row.label: row for row in self.table.rows}
        tasks = [(by_label[r.row], r.seed) for r in records]
        tasks += self.more_seeds(records)
        planned, own = [], []
        for row, seed in tasks:
            try:
                cfg = self.experiment.config(row, seed)
                run_dir = self.experiment.runs / run_digest(cfg, self.experiment.train_data(row))
            except ValueError as e:
                planned.append(PlannedRun(row.label, seed, None, "error", detail=str(e)))
                continue
            train = _read_json(run_dir / "train.json")
            pending = len(self._pending(cfg, run_dir)) + int(self._wants_diagnosis(run_dir))
            state: RunState
            if isinstance(train, dict):
                state = "score" if pending else "done"
                seconds = _train_seconds(train)
                own += [] if seconds is None else [seconds]
            else:
                state = "resume" if (run_dir / "last.pt").is_file() else "train"
            planned.append(PlannedRun(row.label, seed, run_dir.name, state, pending))
        measured = own or self._store_seconds()
        return Plan(tuple(planned), tuple(measured))

    def _store_seconds(self) -> list[float]:
        """Training seconds of every finished run in the store."""
        found = (
            _train_seconds(_read_json(p)) for p in sorted(self.experiment.runs.glob("*/train.json"))
        )
        return [s for s in found if s is not None]

    def more_seeds(self, records: list[RunRecord]) -> list[tuple[Row, int]]:
        """With a target MDE: the (row, seed) runs to add so that every headline
        comparison reaches it, as :func:`~coocc.experiments.effects.seeds_for_mde`
        estimates from the seeds so far (at most ``max_seeds``); none when each has."""
        x = self.experiment
        if x.target_mde is None or not self.table.headline:
            return []
        have = {(r.row, r.seed) for r in records}
        wanted: dict[str, int] = {}
        clean: dict[str, dict[int, float | None]] = {}
        for r in records:
            clean.setdefault(r.row, {})[r.seed] = metric(r, "clean")
        for a, b in self.table.headline:
            effect = PairedEffect.by_seed(clean.get(a, {}), clean.get(b, {}))
            seeds = max((s for label, s in have if label in (a, b)), default=-1) + 1
            if effect.testable and effect.mde() <= x.target_mde:
                continue
            n = seeds_for_mde(effect, x.target_mde, limit=x.max_seeds) or x.max_seeds
            if n > seeds:
                for label in (a, b):
                    wanted[label] = max(wanted.get(label, 0), n)
        rows = {row.label: row for row in self.table.rows}
        return [
            (rows[label], seed)
            for seed in range(x.max_seeds)
            for label in rows
            if seed < wanted.get(label, 0) and (label, seed) not in have
        ]

    # --- one row × seed ----------------------------------------------------------------

    def _run_one(self, row: Row, seed: int, tag: str) -> tuple[RunRecord, bool]:
        record = RunRecord(row.label, seed)
        where = f"{tag} {self.table.name} · {row.label} · seed {seed}"
        try:
            cfg = self.experiment.config(row, seed)
            data = self.experiment.train_data(row)
        except ValueError as e:  # ConfigError included
            record.error = str(e)
            self.console.print(f"{where}: [red]error[/] {record.error}", soft_wrap=True)
            return record, False
        digest = run_digest(cfg, data)
        run_dir = self.experiment.runs / digest
        record.run, record.config = digest, json.loads(dump_config(cfg))
        todo = self._pending(cfg, run_dir)
        trained = (run_dir / "train.json").is_file()
        if self._is_done(cfg, run_dir):
            self.console.print(f"{where}: done ({run_dir})", soft_wrap=True)
            self._load(record, run_dir)
            return record, False
        step = "evaluate" if trained else "train"
        self.console.print(f"{where}: {step} → {run_dir}", soft_wrap=True)
        try:
            if not trained:
                self._train(cfg, data, run_dir)
            self._evaluate(cfg, run_dir, todo)
            (run_dir / "error.txt").unlink(missing_ok=True)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as e:  # a broken run must not lose the others
            record.error = error_line(e) or type(e).__name__
            run_dir.mkdir(parents=True, exist_ok=True)
            write_text_atomic(run_dir / "error.txt", record.error + "\n")
            write_text_atomic(run_dir / "error.log", traceback.format_exc())
            self.console.print(
                f"{where}: [red]error[/] {record.error} (see {run_dir}/error.log)", soft_wrap=True
            )
        self._load(record, run_dir)
        return record, True

    def _finished(self, row: Row, seed: int) -> bool:
        try:
            cfg = self.experiment.config(row, seed)
            run_dir = self.experiment.runs / run_digest(cfg, self.experiment.train_data(row))
        except ValueError:
            return True  # it fails at once
        return self._is_done(cfg, run_dir)

    def _is_done(self, cfg: CoOccConfig, run_dir: Path) -> bool:
        """Trained, scored under every condition of this table, diagnosed if it asks."""
        return (
            (run_dir / "train.json").is_file()
            and not self._pending(cfg, run_dir)
            and not self._wants_diagnosis(run_dir)
        )

    def _evals_path(self, run_dir: Path) -> Path:
        return run_dir / f"evals-{self.experiment.eval_key}.json"

    def _diagnosis_path(self, run_dir: Path) -> Path:
        return run_dir / f"diagnosis-{self.experiment.eval_key}.json"

    def _wants_diagnosis(self, run_dir: Path) -> bool:
        """A diagnosis this table asks for and can make: a run whose scores were reused
        without its model has none (the report lists it as not diagnosed)."""
        return (
            self.table.diagnose
            and not self._diagnosis_path(run_dir).is_file()
            and not self._model_missing(run_dir)
        )

    @staticmethod
    def _model_missing(run_dir: Path) -> bool:
        train = _read_json(run_dir / "train.json")
        return (
            isinstance(train, dict)
            and "reused_from" in train
            and not (run_dir / "last.pt").is_file()
        )

    def _pending(self, cfg: CoOccConfig, run_dir: Path) -> list[Condition]:
        done = self._read_evals(self._evals_path(run_dir))
        branches = (cfg.camera.enabled, cfg.lidar.enabled)
        return [c for c in self.table.conditions if c.applies(*branches) and c.name not in done]

    def _load(self, record: RunRecord, run_dir: Path) -> None:
        """What the run dir holds for this table (its own error, if any, is set already:
        an error file left by another table sharing the model is not this table's)."""
        record.train = _read_json(run_dir / "train.json")
        record.evals = self._read_evals(self._evals_path(run_dir))
        record.diagnosis = _read_json(self._diagnosis_path(run_dir))

    def _train(self, cfg: CoOccConfig, data: Path, run_dir: Path) -> None:
        resume = (run_dir / "last.pt").is_file()
        if run_dir.exists() and not resume:
            shutil.rmtree(run_dir)  # killed before its first checkpoint: start again
        curve = bool(cfg.train.eval_every)
        trainer = Trainer(
            cfg, data, run_dir, resume=resume, device=self.experiment.device,
            train_split=self.experiment.train_split,
            val_split=self.experiment.val_split if curve else None, console=self.console,
            progress=False,
        )  # fmt: skip
        trainer.fit()
        summary: dict[str, Any] = {
            "steps": trainer.step,
            "seconds": trainer.train_seconds,  # over every resume, not the last part only
            "resumed": resume,
            "loss_terms": loss_summary(run_dir),
            "data": str(data),
        }
        if curve:
            summary["curve"] = learning_curve(run_dir)
        write_text_atomic(run_dir / "train.json", json.dumps(summary, indent=2))

    def _evaluate(self, cfg: CoOccConfig, run_dir: Path, todo: list[Condition]) -> None:
        """Scores the pending conditions (each written as it finishes), then diagnoses."""
        diagnose = self._wants_diagnosis(run_dir)
        if not todo and not diagnose:
            return
        from coocc.predict import load_model

        if self._model_missing(run_dir):
            reused = (_read_json(run_dir / "train.json") or {})["reused_from"]
            raise ValueError(
                f"{run_dir}: its scores were reused from {reused} without its "
                "model; remove the folder to train it again"
            )
        cfg, model = load_model(run_dir / "last.pt", device=self.device)
        ds = open_dataset(self.experiment.data, self.experiment.val_split, cfg, train=False)
        path = self._evals_path(run_dir)
        evals = self._read_evals(path)
        applicable = []
        for condition in todo:
            try:
                condition.check(cfg)
                applicable.append(condition)
            except PerturbationError as e:  # e.g. 'cameras' on a one-camera dataset
                evals[condition.name] = NotApplicable(e.reason)
        # One pass per group (each sample read, and its images encoded, once per group);
        # each group's scores are written when it ends, so a stop loses one group at most.
        if len(applicable) < len(todo):
            write_text_atomic(path, json.dumps(outcomes_to_json(evals), indent=2))
        for i in range(0, len(applicable), SCORING_GROUP):
            group = applicable[i : i + SCORING_GROUP]
            scores = score_conditions(model, ds, cfg, self.device, group, seed=EVAL_SEED)
            evals |= {c.name: s for c, s in zip(group, scores, strict=True)}
            write_text_atomic(path, json.dumps(outcomes_to_json(evals), indent=2))
        if diagnose:
            try:
                stats = model_statistics(model, ds, cfg, self.device)
            except Exception as e:  # the scores stand without it; the table says why
                stats = {"error": error_line(e) or type(e).__name__}
            write_text_atomic(self._diagnosis_path(run_dir), json.dumps(stats, indent=2))
        del model
        if self.device.type == "cuda":
            torch.cuda.empty_cache()

    def _baseline_path(self, config: dict[str, Any]) -> Path:
        """The cached baseline of this grid, data and pair of splits."""
        key = json.dumps([config["grid"], os.path.realpath(self.experiment.data),
                          self.experiment.train_split, self.experiment.val_split])  # fmt: skip
        return (
            self.experiment.runs / f"baseline-{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"
        )

    def _read_evals(self, path: Path) -> dict[str, Outcome]:
        """A run's scores on this evaluation set; an unreadable file holds none (the store
        is scratch: its conditions are scored again)."""
        try:
            return outcomes_from_json(_read_json(path) or {}, str(path))
        except FieldError:
            return {}

    def _cached_baseline(self, config: dict[str, Any]) -> Scores | None:
        try:
            stored = _read_json(self._baseline_path(config))
            return None if stored is None else Scores.from_json(stored)
        except FieldError:
            return None

    def _baseline(self, records: list[RunRecord]) -> Baseline:
        """The trivial baseline on the evaluation split, fitted on the training split."""
        configs = [r.config for r in records if r.config is not None]
        if not configs:
            return None
        cached = self._cached_baseline(configs[0])
        if cached is not None:
            return cached
        cfg = CoOccConfig.model_validate(configs[0])
        try:
            scores = score_baseline(
                self.experiment.data, self.experiment.train_split, self.experiment.val_split, cfg
            )
        except Exception as e:  # the runs' results are written without it
            message = error_line(e) or type(e).__name__
            self.console.print(f"trivial baseline: [red]error[/] {message}", soft_wrap=True)
            return BaselineFailure(message)
        write_text_atomic(self._baseline_path(configs[0]), json.dumps(scores.to_json(), indent=2))
        return scores


def reuse_results(path: Path, x: Experiment) -> int:
    """Writes the finished runs of the table results ``path`` into ``x.runs`` and returns
    how many folders gained scores. A run is taken when its key, recomputed here from its
    config and data, is its stored key (the same model on the same data) and its scores
    are on ``x``'s evaluation set; it fills an absent folder or adds the conditions a
    folder reused from another file lacks. A folder trained here, or a training in
    progress, is never written."""
    results = load_results(path)
    if eval_key(results.get("data", ""), results.get("val_split", "")) != x.eval_key:
        return 0  # scored on another evaluation set
    count = 0
    for run in results["runs"]:
        train, evals, config = run.get("train"), run.get("evals"), run.get("config")
        if run.get("error") or not (train and evals and config and run.get("run")):
            continue
        try:
            digest = run_digest(CoOccConfig.model_validate(config), Path(train["data"]))
        except (KeyError, TypeError, ValueError):
            continue
        run_dir = x.runs / digest
        held = _read_json(run_dir / "train.json")
        if digest != run["run"] or (run_dir.exists() and not (held and "reused_from" in held)):
            continue
        evals_path = run_dir / f"evals-{x.eval_key}.json"
        diagnosis_path = run_dir / f"diagnosis-{x.eval_key}.json"
        try:
            known = outcomes_from_json(_read_json(evals_path) or {}, str(evals_path))
        except FieldError:
            known = {}
        new_diagnosis = bool(run.get("diagnosis")) and not diagnosis_path.is_file()
        if held and set(evals) <= set(known) and not new_diagnosis:
            continue
        run_dir.mkdir(parents=True, exist_ok=True)
        # load_results checked the file: its scores read; a condition once scored keeps
        # its first scores
        scores = {**outcomes_from_json(evals, str(path)), **known}
        write_text_atomic(evals_path, json.dumps(outcomes_to_json(scores), indent=2))
        if new_diagnosis:
            write_text_atomic(diagnosis_path, json.dumps(run["diagnosis"], indent=2))
        if not held:
            summary = {**train, "reused_from": str(path)}
            write_text_atomic(run_dir / "train.json", json.dumps(summary, indent=2))  # done
        count += 1
    return count


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _train_seconds(train: Any) -> float | None:
    """A ``train.json``'s training seconds (None: unreadable or without them)."""
    seconds = train.get("seconds") if isinstance(train, dict) else None
    return float(seconds) if isinstance(seconds, (int, float)) else None


def format_clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
