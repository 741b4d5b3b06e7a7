"""The training loop behind ``coocc train``.

AdamW, a multi-step schedule over epochs, gradient clipping, AMP on CUDA, gradient
accumulation; a progress bar, TensorBoard events and a JSONL of metrics; evaluation every
``train.eval_every`` epochs; atomic checkpoints (``last.pt`` and ``best.pt``) from which
``resume=True`` continues exactly: model, optimiser, scheduler, scaler, RNG states and
the sampler position are restored, so on CPU the resumed run's losses equal the
uninterrupted run's.

Run directory::

    .lock             held (flock) by the run using the folder: its pid and host
    config.json       the full configuration
    class_counts.json GT label counts of the training split (class weights)
    last.pt best.pt   checkpoints
    metrics.jsonl     one record per logged step and per evaluation
    tb/               TensorBoard event files

One run at a time: the trainer (rank 0) takes an exclusive lock on ``OUT/.lock`` when it
starts and keeps it until :meth:`Trainer.fit` ends (or :meth:`Trainer.close`, or the
process exits); a second run on the same folder stops with a message naming the holder.
``--resume`` may change only :data:`RESUMABLE_KEYS` (they touch neither the model, the
data nor the optimisation); the new values are written to ``config.json``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from coocc.atomic import temp_files, write_text_atomic
from coocc.class_weights import inverse_log_frequency, official_class_weights
from coocc.config import ConfigError, CoOccConfig, OptimConfig, config_keys, dump_config
from coocc.data.batch import Batch, collate, to_device
from coocc.data.build import Dataset, open_dataset
from coocc.distributed import DistInfo, all_sum, any_rank, setup
from coocc.evaluation import Scores, score_model
from coocc.labels import IGNORE
from coocc.models.coocc import CoOcc
from coocc.runtime import intra_op_threads, loader_workers
from coocc.training import checkpoint as ckpt
from coocc.training.param_groups import parameter_groups
from coocc.training.run_dir import JsonlLog, RunDirInUseError, RunDirLock
from coocc.training.sampler import ResumableSampler
from coocc.training.schedule import epoch_scheduler, warmed_up, warmup_factor


class TrainingStoppedError(RuntimeError):
    """Training ended early (non-finite loss); the message says why and which checkpoint
    holds the last good state."""


# Config keys that --resume may change: run length and cadence, not the maths.
RESUMABLE_KEYS = config_keys(
    "train.max_steps",
    "train.time_limit_s",
    "train.log_every",
    "train.checkpoint_every",
    "train.eval_every",
)

# Files the trainer writes atomically; their temp files are removed at start.
_ATOMIC_FILES = (
    "last.pt",
    "best.pt",
    "config.json",
    "class_counts.json",
    "metrics.jsonl",
    "final_metrics.json",
)


def label_counts(ds: Dataset, num_classes: int, info: DistInfo) -> np.ndarray:
    """(num_classes + 1,) GT voxel counts of a split (255 left out), shared across ranks."""
    counts = np.zeros(num_classes + 1, np.int64)
    for i in range(info.rank, len(ds), info.world_size):
        occ = ds.occupancy(i)
        counts += np.bincount(occ[occ != IGNORE].ravel(), minlength=num_classes + 1)[
            : num_classes + 1
        ]
    return all_sum(counts, info)


def batch_plan(optim: OptimConfig, world_size: int) -> tuple[int, int]:
    """(micro-batch per rank, micro-steps per optimiser step) of ``optim`` on ``world_size``
    ranks.

    Without ``optim.global_batch``: ``optim.batch_size`` is split over the ranks and
    ``optim.accumulate`` is taken as given. With it: each rank takes ``global_batch /
    world_size`` samples per step in micro-batches of ``min(batch_size, that)``, so e.g.
    global_batch 8 is 8 ranks × 1, 2 ranks × 4 or 1 rank × 4 micro-steps of 2
    (batch_size 2). Impossible splits are a :class:`ConfigError` naming the key.
    """
    if optim.global_batch is None:
        micro = optim.batch_size // world_size
        if micro * world_size != optim.batch_size:
            raise ConfigError(
                f"optim.batch_size: {optim.batch_size} is not divisible by {world_size} ranks"
            )
        return micro, optim.accumulate
    per_rank, rest = divmod(optim.global_batch, world_size)
    if rest or not per_rank:
        raise ConfigError(
            f"optim.global_batch: {optim.global_batch} samples do not split evenly over "
            f"{world_size} ranks"
        )
    micro = min(optim.batch_size, per_rank)
    accumulate, rest = divmod(per_rank, micro)
    if rest:
        raise ConfigError(
            f"optim.global_batch: {optim.global_batch} over {world_size} ranks is {per_rank} "
            f"samples per rank, not a whole number of micro-batches of optim.batch_size "
            f"{optim.batch_size}"
        )
    return micro, accumulate


class TrainingStep(nn.Module):
    """The model and its loss as one module, so that under DDP the loss's parameters (the
    rendering head's) take part in the wrapped forward like every other parameter."""

    def __init__(self, model: CoOcc) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Batch) -> dict[str, torch.Tensor]:
        terms: dict[str, torch.Tensor] = self.model.loss(self.model(batch), batch)
        return terms


class Trainer:
    def __init__(
        self,
        cfg: CoOccConfig,
        data: str | Path,
        out: str | Path,
        *,
        resume: bool = False,
        device: str = "auto",
        train_split: str = "train",
        val_split: str | None = "val",
        console: Console | None = None,
        progress: bool = True,
    ) -> None:
        self.info = setup(device)
        self.cfg = cfg
        self.out = Path(out)
        self.console = console or Console(stderr=True)
        self.show_progress = progress and self.info.is_main
        self._lock: RunDirLock | None = None
        self.tb: Any = None
        try:
            self._init(data, resume, train_split, val_split)
        except BaseException:
            self.close()
            raise

    def _init(
        self, data: str | Path, resume: bool, train_split: str, val_split: str | None
    ) -> None:
        cfg = self.cfg
        self._prepare_run_dir(resume)
        torch.manual_seed(cfg.train.seed)
        # Compact samples (uint8 images, sparse depth) through the loader; to_device
        # restores them on the device.
        self.train_ds = open_dataset(data, train_split, cfg, train=True, compact=True)
        self.val_ds = open_dataset(data, val_split, cfg, train=False) if val_split else None
        self.model = self._build_model(resume)
        self.network = self._build_network()
        self._build_optimisation()
        self._build_loader()
        self.epoch, self.batch_in_epoch, self.step, self.best = 0, 0, 0, -math.inf
        self._seconds_before: float = 0.0
        self._fit_started: float | None = None
        if resume:
            self._restore(ckpt.load(self.out / "last.pt"))
        # RNG state as of the last optimiser step: what a checkpoint taken later (Ctrl-C in
        # the middle of an accumulation window) must hold for the resume to be exact.
        self._rng_at_boundary = ckpt.rng_state()
        self.log = (
            JsonlLog(self.out / "metrics.jsonl", self.step if resume else None)
            if self.info.is_main
            else None
        )
        if self.log is not None and self.log.dropped:
            self.console.print(
                f"{self.log.path}: dropped {self.log.dropped} incomplete or unreadable line(s)"
            )
        self.tb = self._tensorboard() if self.info.is_main else None

    def close(self) -> None:
        """Closes the TensorBoard writer and releases the run directory (idempotent;
        :meth:`fit` calls it when it ends)."""
        if self.tb is not None:
            self.tb.close()
            self.tb = None
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- set-up ----------------------------------------------------------------------------

    def _prepare_run_dir(self, resume: bool) -> None:
        """Locks ``out`` (rank 0) and removes the temp files of writes a killed run left.
        A new run needs an ``out`` without a run; a resumed one its ``last.pt`` and the
        same config up to :data:`RESUMABLE_KEYS` (the differing keys are named)."""
        config_path = self.out / "config.json"
        if resume and not (self.out / "last.pt").is_file():
            raise ckpt.CheckpointError(f"{self.out / 'last.pt'}: nothing to resume")
        self._lock_run_dir()
        if self.info.is_main:
            self._remove_orphaned_temps()
        if not resume:
            if (self.out / "last.pt").is_file():
                raise ConfigError(
                    f"{self.out}: already holds a run (last.pt); pass --resume or a new --out"
                )
            if self.info.is_main:
                write_text_atomic(config_path, dump_config(self.cfg))
            return
        saved, from_file = self._saved_config(config_path)
        saved = _with_defaults(saved, json.loads(dump_config(CoOccConfig())))
        now = json.loads(dump_config(self.cfg))
        diff = sorted(_diff_keys(saved, now))
        refused = [k for k in diff if k not in {key.path for key in RESUMABLE_KEYS}]
        if refused:
            raise ConfigError(
                f"--resume: the config differs from the run's {config_path} at {refused}; "
                f"only {', '.join(map(str, RESUMABLE_KEYS))} may change on --resume"
            )
        if self.info.is_main and (diff or not from_file):
            write_text_atomic(config_path, dump_config(self.cfg))
            if diff:
                changes = ", ".join(
                    f"{k} {_get_key(saved, k)!r} -> {_get_key(now, k)!r}" for k in diff
                )
                self.console.print(f"--resume: changed {changes}; wrote {config_path}")

    def _lock_run_dir(self) -> None:
        """Rank 0 locks ``out``; if it cannot, every rank stops (the others would wait in
        the first collective)."""
        error: RunDirInUseError | None = None
        if self.info.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            try:
                self._lock = RunDirLock(self.out)
            except RunDirInUseError as e:
                error = e
            except OSError as e:  # a file system without flock (some network mounts)
                self.console.print(
                    f"{self.out / '.lock'}: cannot lock ({e}); nothing stops a second run "
                    "from using this folder at the same time"
                )
        if any_rank(error is not None, self.info):
            raise error or RunDirInUseError(f"{self.out}: rank 0 could not lock the run directory")

    def _remove_orphaned_temps(self) -> None:
        """Temp files of atomic writes that a killed run never renamed (only under the
        lock: a live run's temp files are its own)."""
        for name in _ATOMIC_FILES:
            for tmp in temp_files(self.out / name):
                tmp.unlink(missing_ok=True)

    def _saved_config(self, config_path: Path) -> tuple[Any, bool]:
        """The run's config.json and True or, when that is missing or unreadable, the
        config saved in ``last.pt`` and False."""
        try:
            return json.loads(config_path.read_text()), True
        except (OSError, ValueError):
            state = ckpt.load(self.out / "last.pt")
            if not isinstance(state.get("config"), str):
                raise ckpt.CheckpointError(
                    f"{config_path}: missing or unreadable, and {self.out / 'last.pt'} holds no "
                    "config"
                ) from None
            if self.info.is_main:
                self.console.print(f"{config_path}: missing or unreadable; using last.pt's")
            return json.loads(state["config"]), False

    def _build_model(self, resume: bool) -> CoOcc:
        model = CoOcc(
            self.cfg, class_weights=self._class_weights(resume), load_pretrained=not resume
        ).to(self.info.device)
        if self.info.distributed and self.info.device.type == "cuda":
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)  # type: ignore[no-untyped-call]
        return model

    def _build_network(self) -> nn.Module:
        """What a training step calls: the model with its loss, DDP-wrapped when
        distributed."""
        step = TrainingStep(self.model)
        if not self.info.distributed:
            return step
        return DistributedDataParallel(
            step,
            device_ids=[self.info.device.index] if self.info.device.type == "cuda" else None,
            find_unused_parameters=True,
        )

    def _build_optimisation(self) -> None:
        o = self.cfg.optim
        self.amp = o.amp and self.info.device.type == "cuda"
        groups = parameter_groups(
            self.model, o.weight_decay, o.norm_decay, lr=o.lr,
            backbone=self.model.image_backbone_parameters(), backbone_lr_mult=o.backbone_lr_mult,
        )  # fmt: skip
        self.optimizer = torch.optim.AdamW(groups, lr=o.lr, weight_decay=o.weight_decay)
        self.scheduler = epoch_scheduler(self.optimizer, o)
        self.scaler = torch.amp.grad_scaler.GradScaler("cuda", enabled=self.amp)

    def _build_loader(self) -> None:
        # The single source of the batch arithmetic: everything below and in the loop reads
        # self.micro_batch and self.accumulate, never optim.batch_size / optim.accumulate.
        self.micro_batch, self.accumulate = batch_plan(self.cfg.optim, self.info.world_size)
        self.sampler = ResumableSampler(
            self.train_ds,
            batch_size=self.micro_batch,
            num_replicas=self.info.world_size,
            rank=self.info.rank,
            seed=self.cfg.train.seed,
        )
        workers = loader_workers(self.cfg.data.workers, self.info.device.type)
        if workers and self.info.device.type == "cpu":
            # Each worker runs one torch thread; the step gets the cores that are left.
            torch.set_num_threads(intra_op_threads(workers))
        self.loader = DataLoader(
            self.train_ds,
            batch_size=self.micro_batch,
            sampler=self.sampler,
            collate_fn=collate,
            num_workers=workers,
            # Page-locked batches: the host-to-device copy (non_blocking) overlaps the step.
            pin_memory=self.info.device.type == "cuda",
            # Its own generator, so building an iterator never draws from the global RNG.
            generator=torch.Generator().manual_seed(self.cfg.train.seed),
        )

    def _class_weights(self, resume: bool) -> torch.Tensor | None:
        kind, grid = self.cfg.loss.class_weights, self.cfg.grid
        if kind == "none":
            return None
        if kind == "official":  # published counts: no pass over the training split
            return official_class_weights(grid.dataset, grid.num_classes)
        path = self.out / "class_counts.json"
        counts = _read_counts(path, self.cfg.grid.num_classes) if resume else None
        # Unreadable on a resume (any rank): all recount, which gives the same numbers.
        if any_rank(counts is None, self.info):
            counts = label_counts(self.train_ds, self.cfg.grid.num_classes, self.info)
            if self.info.is_main:
                write_text_atomic(path, json.dumps(counts.tolist()))
        assert counts is not None
        return inverse_log_frequency(torch.from_numpy(counts))

    def _tensorboard(self) -> Any:
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(str(self.out / "tb"), purge_step=self.step + 1 if self.step else None)

    def _restore(self, state: dict[str, Any]) -> None:
        ckpt.load_model_state(self.model, state, self.out / "last.pt")
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        ckpt.set_rng_state(state["rng"])
        p = state["progress"]
        self.epoch, self.batch_in_epoch = int(p["epoch"]), int(p["batch"])
        self.step, self.best = int(p["step"]), float(p["best"])
        self._seconds_before = float(p.get("seconds", 0.0))  # absent before it was recorded

    def _state(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": self._rng_at_boundary,
            "progress": {
                "epoch": self.epoch,
                "batch": self.batch_in_epoch,
                "step": self.step,
                "best": self.best,
                "seconds": self.train_seconds,
            },
            "config": dump_config(self.cfg),
        }

    def save(self, name: str = "last.pt") -> None:
        if self.info.is_main:
            ckpt.save_atomic(self._state(), self.out / name)

    # --- the loop --------------------------------------------------------------------------

    @property
    def steps_per_epoch(self) -> int:
        return -(-self.sampler.batches_per_epoch() // self.accumulate)

    @property
    def total_steps(self) -> int:
        total = self.cfg.optim.epochs * self.steps_per_epoch
        return min(total, self.cfg.train.max_steps) if self.cfg.train.max_steps else total

    @property
    def train_seconds(self) -> float:
        """Seconds spent training this run so far, over every resume (the work of a killed
        run after its last checkpoint is lost with it and not counted)."""
        running = 0.0 if self._fit_started is None else time.perf_counter() - self._fit_started
        return self._seconds_before + running

    def fit(self) -> Scores | None:
        """Trains to the end (or ``train.max_steps`` / ``train.time_limit_s``) and returns the
        last evaluation (None without a validation split); the run directory is released
        when it returns or raises."""
        try:
            return self._fit()
        finally:
            self.close()

    def _fit(self) -> Scores | None:
        started = time.perf_counter()
        self._fit_started = started
        progress = Progress(
            TextColumn("[bold]train[/] epoch {task.fields[epoch]}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} steps"),
            TextColumn("loss {task.fields[loss]}"),
            TextColumn("{task.fields[rate]} samples/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
            disable=not self.show_progress,
        )
        with progress:
            task = progress.add_task(
                "train", total=self.total_steps, completed=self.step, epoch=self.epoch,
                loss="—", rate="—",
            )  # fmt: skip
            try:
                while self.epoch < self.cfg.optim.epochs and not self._done(started):
                    self._train_epoch(progress, task, started)
                    if self._done(started) and self.batch_in_epoch:
                        break  # stopped inside an epoch: the end-of-epoch work has not come
                    self.scheduler.step()
                    self.epoch += 1
                    self.batch_in_epoch = 0
                    every = self.cfg.train.eval_every
                    if every and self.epoch % every == 0 and self.epoch < self.cfg.optim.epochs:
                        self._evaluate()
                    self.save()
            except KeyboardInterrupt:
                self.save()
                if self.info.is_main:
                    self.console.print(
                        f"interrupted: saved {self.out / 'last.pt'} at step {self.step}; "
                        "continue with --resume"
                    )
                raise
        self.save()
        scores = self._evaluate()
        if self.info.is_main:
            final = {} if scores is None else scores.to_json()
            write_text_atomic(self.out / "final_metrics.json", json.dumps(final, indent=2))
        return scores

    def _done(self, started: float) -> bool:
        """Whether ``train.max_steps`` is reached or ``train.time_limit_s`` has passed
        since ``started`` (``time.perf_counter()`` when :meth:`fit` began)."""
        t = self.cfg.train
        if t.max_steps and self.step >= t.max_steps:
            return True
        # The time limit ends the run as max_steps would (checkpoint, final evaluation);
        # every rank takes rank 0's clock, so they stop at the same step.
        over = bool(t.time_limit_s) and time.perf_counter() - started >= t.time_limit_s
        return any_rank(over and self.info.is_main, self.info) if t.time_limit_s else False

    def _batches(self) -> Iterator[Batch]:
        self.sampler.set_position(self.epoch, self.batch_in_epoch)
        self.train_ds.set_epoch(self.epoch)
        yield from self.loader

    def _train_epoch(self, progress: Progress, task: Any, started: float) -> None:
        o, t = self.cfg.optim, self.cfg.train
        self.network.train()
        sums: dict[str, float] = {}
        micro, samples, epoch_clock = 0, 0, time.perf_counter()
        n_batches = self.sampler.batches_per_epoch()
        for batch in self._batches():
            micro += 1
            index = self.batch_in_epoch + micro  # batches of this epoch done after this one
            boundary = micro % self.accumulate == 0 or index == n_batches
            batch = to_device(batch, self.info.device)
            sync = (
                nullcontext() if boundary or not self.info.distributed else self.network.no_sync()  # type: ignore[operator]
            )
            with sync:
                with torch.autocast(self.info.device.type, enabled=self.amp):
                    out = self.network(batch)
                finite = bool(torch.isfinite(out["loss"]))
                if any_rank(not finite, self.info):
                    self._stop_non_finite(None if finite else _non_finite_terms(out))
                self.scaler.scale(out["loss"] / self.accumulate).backward()
            for k, v in out.items():
                if k.startswith("loss"):
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
            samples += batch["images"].shape[0] * self.info.world_size
            if not boundary:
                continue
            self.scaler.unscale_(self.optimizer)
            grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), o.grad_clip)
            if not self.amp and not bool(torch.isfinite(grad_norm)):
                # (Under AMP the scaler skips such steps and lowers its scale.)
                self._stop_non_finite(f"non-finite gradient norm {float(grad_norm)}")
            with warmed_up(self.optimizer, self.step, o):
                self.scaler.step(self.optimizer)
            self.scaler.update()
            self.optimizer.zero_grad(set_to_none=True)
            self.step += 1
            self.batch_in_epoch, micro = index, 0
            self._rng_at_boundary = ckpt.rng_state()
            terms = self._reduce({k: v / self.accumulate for k, v in sums.items()}, index)
            sums = {}
            rate = samples / max(1e-9, time.perf_counter() - epoch_clock)
            progress.update(task, advance=1, epoch=self.epoch, loss=f"{terms['loss']:.3f}",
                            rate=f"{rate:.2f}")  # fmt: skip
            if self.step % t.log_every == 0:
                self._log_step(terms, float(grad_norm), rate)
            if t.checkpoint_every and self.step % t.checkpoint_every == 0:
                self.save()
            if self._done(started):
                return

    def _reduce(self, terms: dict[str, float], index: int) -> dict[str, float]:
        """Loss terms averaged over the step's micro-batches and over the ranks."""
        keys = sorted(terms)
        vec = all_sum(np.array([terms[k] for k in keys], np.float64), self.info)
        # The last accumulation window of an epoch can be shorter than `accumulate`.
        window = index % self.accumulate or self.accumulate
        scale = self.accumulate / window / self.info.world_size
        return {k: float(v * scale) for k, v in zip(keys, vec, strict=True)}

    def _log_step(self, terms: dict[str, float], grad_norm: float, rate: float) -> None:
        if self.log is None:
            return
        # The rate the last step used (the scheduled one × the warm-up's factor).
        lr = self.optimizer.param_groups[0]["lr"] * warmup_factor(self.step - 1, self.cfg.optim)
        record = {"step": self.step, "epoch": self.epoch, "lr": lr, "grad_norm": grad_norm,
                  "samples_per_s": rate, **terms}  # fmt: skip
        self.log.write(record)
        if self.tb is not None:
            for k, v in terms.items():
                self.tb.add_scalar(f"train/{k}", v, self.step)
            self.tb.add_scalar("train/lr", lr, self.step)

    def _stop_non_finite(self, message: str | None) -> None:
        last = self.out / "last.pt"
        kept = (
            f"the last good checkpoint is {last}"
            if last.is_file()
            else "no checkpoint was written before it"
        )
        raise TrainingStoppedError(
            f"step {self.step + 1}: {message or 'non-finite loss on another rank'}; stopped "
            f"without saving; {kept}"
        )

    def _evaluate(self) -> Scores | None:
        if self.val_ds is None:
            return None
        scores = score_model(self.model, self.val_ds, self.cfg, self.info.device, info=self.info)
        if self.info.is_main:
            miou = scores.miou
            if self.log is not None:
                self.log.write({"step": self.step, "epoch": self.epoch, "eval": scores.to_json()})
            if self.tb is not None:
                self.tb.add_scalar("val/miou", miou, self.step)
                self.tb.add_scalar("val/geometry_iou", scores.geometry_iou, self.step)
            if np.isfinite(miou) and miou > self.best:
                self.best = miou
                self.save("best.pt")
            self.console.print(
                f"epoch {self.epoch} step {self.step}: val mIoU {100 * miou:.1f}, "
                f"geometry IoU {100 * scores.geometry_iou:.1f}"
            )
        return scores


def _non_finite_terms(terms: dict[str, torch.Tensor]) -> str:
    values = {k: float(v.detach()) for k, v in terms.items()}
    return f"non-finite loss: {values}"


def _read_counts(path: Path, num_classes: int) -> np.ndarray | None:
    """class_counts.json, or None if it is missing, unreadable or of the wrong length."""
    try:
        counts = np.asarray(json.loads(path.read_text()), np.int64)
    except (OSError, ValueError, TypeError):
        return None
    return counts if counts.shape == (num_classes + 1,) else None


def _get_key(config: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        config = config.get(part) if isinstance(config, dict) else None
    return config


def _with_defaults(saved: Any, defaults: Any) -> Any:
    """A saved config with the options it predates at their defaults: a run written before
    an option existed behaved as its default, so resuming it with the default is no change."""
    if not (isinstance(saved, dict) and isinstance(defaults, dict)):
        return saved
    filled = {k: _with_defaults(v, defaults.get(k)) for k, v in saved.items()}
    return {**{k: v for k, v in defaults.items() if k not in saved}, **filled}


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]
