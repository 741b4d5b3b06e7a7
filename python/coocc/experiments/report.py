"""A table's outputs from its run records: ``results.json`` (every run's metrics and
config), ``table.md`` in the paper's layout (mean ± std over seeds, then every seed's
value) and PNG plots.

Values are percentages. Rows are compared by their paired differences over the seeds,
with Holm's correction over a table's comparisons (:mod:`coocc.experiments.effects`).
"""

from __future__ import annotations

import io
import json
import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from coocc.atomic import write_bytes_atomic, write_text_atomic
from coocc.evaluation import Condition, Metric, NotApplicable, Scores, miscalibrated
from coocc.experiments.effects import PairedEffect, family_note, verdicts
from coocc.experiments.runner import (
    Baseline,
    BaselineFailure,
    Experiment,
    RunRecord,
    learning_curve_points,
    metric,
    percent,
)
from coocc.experiments.tables import (
    PLATEAU_TOLERANCE,
    ROT_LEVELS,
    TRANS_LEVELS,
    Layout,
    Plot,
    Table,
)
from coocc.labels import NUSCENES_OBJECTS


@dataclass(frozen=True)
class Stat:
    """One metric of one row over its seeds (percent); ``expected`` seeds were asked for,
    and a cell with fewer values says how many it has."""

    values: tuple[float, ...]
    expected: int | None = None

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return statistics.fmean(self.values) if self.values else math.nan

    @property
    def std(self) -> float:
        return statistics.stdev(self.values) if self.n >= 2 else math.nan

    def interval(self) -> tuple[float, float]:
        """The 95 % t interval of the mean over seeds (the paired interval against zero;
        NaN below 2 seeds)."""
        return PairedEffect(self.values).interval()

    @property
    def err(self) -> float:
        """The std for an error bar (0 without one)."""
        return 0.0 if math.isnan(self.std) else self.std

    def __str__(self) -> str:
        if not self.values:
            return "—"
        text = f"{self.mean:.1f}" + (f" ± {self.std:.1f}" if self.n >= 2 else "")
        if self.expected is not None and self.n < self.expected:
            text += f" (n={self.n})"
        return text


def _object_miou(scores: Scores | None) -> float | None:
    """The mean IoU (percent) over the object classes of the whole grid, or None."""
    value = None if scores is None else scores.mean_iou(NUSCENES_OBJECTS)
    return None if value is None else 100 * value


class Report:
    """The table's records grouped by row, in the table's row order."""

    def __init__(
        self,
        experiment: Experiment,
        table: Table,
        records: Sequence[RunRecord],
        baseline: Baseline,
        command: str,
    ) -> None:
        self.experiment, self.table, self.records = experiment, table, records
        self.baseline = baseline if isinstance(baseline, Scores) else None
        self.baseline_error = baseline.message if isinstance(baseline, BaselineFailure) else None
        self.command = command
        self.by_row = {r.label: [x for x in records if x.row == r.label] for r in table.rows}

    def stat(
        self, row: str, condition: str = "clean", key: Metric = "miou", box: str = "all"
    ) -> Stat:
        vals = [metric(r, condition, key, box) for r in self.by_row[row]]
        return Stat(tuple(v for v in vals if v is not None), self.experiment.seeds)

    def pair(self, row: str, condition: str = "clean", box: str = "all") -> str:
        """``mIoU / geometry IoU`` cell, each mean ± std."""
        iou = self.stat(row, condition, "geometry_iou", box)
        return f"{self.stat(row, condition, box=box)} / {iou}"

    def applies(self, row: str, condition: Condition) -> bool:
        """False when the row's model lacks the branch the condition changes, or the
        scoring found it does not apply (:class:`~coocc.evaluation.NotApplicable`)."""
        for r in self.by_row[row]:
            if isinstance(r.evals.get(condition.name), NotApplicable):
                return False
            if r.config is not None:
                return condition.applies(
                    r.config["camera"]["enabled"], r.config["lidar"]["enabled"]
                )
        return True

    def baseline_value(self, key: Metric = "miou", box: str = "all") -> str:
        value = percent(self.baseline, key, box)
        return "—" if value is None else f"{value:.1f}"

    def _baseline_row(self, columns: int) -> str:
        """The trivial baseline's mIoU and geometry IoU under a table of ``columns``."""
        cells = ["trivial baseline", self.baseline_value(), self.baseline_value("geometry_iou")]
        return _md_row(cells + [""] * (columns - 3))

    def per_class(self, label: str, condition: str = "clean") -> dict[str, float]:
        """Class name → the row's per-class IoU (percent) under ``condition``, mean over
        its seeds."""
        values: dict[str, list[float]] = {}
        for r in self.by_row[label]:
            scores = r.scores(condition)
            for name, v in (scores.per_class if scores else {}).items():
                if v is not None:
                    values.setdefault(name, []).append(100 * v)
        return {name: statistics.fmean(v) for name, v in values.items()}

    def class_names(self) -> list[str]:
        for r in self.records:
            scores = r.scores("clean")
            if scores is not None and scores.per_class:
                return list(scores.per_class)
        return []

    # --- outputs -----------------------------------------------------------------------

    def write(self, out: Path) -> list[Path]:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "results.json", json.dumps(self.as_json(), indent=2))
        write_text_atomic(out / "table.md", self.markdown())
        written = [out / "results.json", out / "table.md"]
        for name, png in self.plots().items():
            write_bytes_atomic(out / name, png)
            written.append(out / name)
        return written

    def as_json(self) -> dict[str, Any]:
        x = self.experiment
        return {
            "table": self.table.name, "title": self.table.title, "command": self.command,
            "base": x.base, "sets": list(x.sets), "data": str(x.data),
            "data_miscalib": None if x.data_miscalib is None else str(x.data_miscalib),
            "seeds": list(range(x.seeds)),
            "added_seeds": self.added_seeds(),
            "target_mde": x.target_mde, "max_seeds": x.max_seeds, "budget_steps": x.budget_steps,
            "budget_minutes": x.budget_minutes, "val_split": x.val_split,
            "conditions": [c.name for c in self.table.conditions],
            "baseline": self.baseline.to_json() if self.baseline is not None
            else {"error": self.baseline_error} if self.baseline_error is not None else None,
            "runs": [r.as_json() for r in self.records],
        }  # fmt: skip

    def markdown(self) -> str:
        t, x = self.table, self.experiment
        budget = (
            f"{x.budget_steps} steps" if x.budget_steps is not None
            else f"{x.budget_minutes} min" if x.budget_minutes is not None
            else "the config's epochs"
        )  # fmt: skip
        lines = [
            f"# {t.title}",
            "",
            f"`{self.command}`",
            "",
            f"Base config `{x.base}`{' with ' + ' '.join(x.sets) if x.sets else ''}; "
            f"trained on `{x.data}` ({x.train_split}), scored on its `{x.val_split}` split; "
            f"budget {budget}; seeds {', '.join(map(str, range(x.seeds)))}{self._added()}. "
            "Values in %, "
            "mean ± std over the seeds (sample std; n shown when seeds are missing). A Δ is "
            "the paired mean difference over the seeds both rows have, with its 95 % t "
            "interval; detected or not by the paired t-test at 5 % with Holm's correction "
            "over the table's comparisons, else the smallest effect the seeds could detect "
            "(MDE, 80 % power).",
            "",
        ]
        lines += self._layouts()[t.layout]()
        if t.diagnose:
            lines += [
                "",
                "## What the models do with what they see",
                "",
                *self._md_diagnosis(),
            ]
        lines += ["", "## Every seed", "", *self._md_seeds()]
        errors = [f"- {r.row} · seed {r.seed}: {r.error}" for r in self.records if r.error]
        errors += [
            f"- {r.row} · seed {r.seed}, diagnosis: {r.diagnosis['error']}"
            for r in self.records
            if r.diagnosis and "error" in r.diagnosis
        ]
        if self.baseline_error is not None:
            errors.append(f"- trivial baseline: {self.baseline_error}")
        if errors:
            lines += ["", "## Errors", "", *errors]
        return "\n".join(lines) + "\n"

    def _added(self) -> str:
        """What a target MDE added to the planned seeds, for the header."""
        x = self.experiment
        if x.target_mde is None or not self.table.headline:
            return ""
        pairs = "; ".join(f"{a} − {b}" for a, b in self.table.headline)
        extra = self.added_seeds()
        added = f"seeds {extra[0]}–{extra[-1]} added" if extra else "no seed added"
        return (
            f" (target MDE {x.target_mde:g} mIoU for {pairs}, at most {x.max_seeds} seeds: "
            f"{added} to their rows)"
        )

    def _layouts(self) -> dict[Layout, Callable[[], list[str]]]:
        return {
            Layout.GENERIC: self._md_generic,
            Layout.MODALITIES: self._md_modalities,
            Layout.CONTROLS: self._md_controls,
            Layout.RANGES: self._md_ranges,
            Layout.ROBUSTNESS: self._md_robustness,
            Layout.BENCHMARK: self._md_benchmark,
            Layout.CURVES: self._md_curves,
            Layout.GATE: self._md_gate,
        }

    def _plotters(self) -> dict[Plot, tuple[str, Callable[[], bytes]]]:
        return {
            Plot.BARS: ("miou.png", self._plot_bars),
            Plot.PER_CLASS: ("per_class.png", self._plot_per_class),
            Plot.CALIBRATION: ("calibration.png", self._plot_calibration),
            Plot.SENSORS: ("sensors.png", self._plot_sensors),
            Plot.CURVES: ("curves.png", self._plot_curves),
            Plot.GATE: ("gate.png", self._plot_gate),
        }

    def _md_generic(self) -> list[str]:
        t = self.table
        head = ["row", "mIoU", "geometry IoU"]
        if t.compare:
            head.append(f"Δ mIoU vs {'the row above' if t.compare == 'previous' else t.compare}")
        if t.paper:
            head.append("paper mIoU")
        lines = _md_row(head), _md_rule(len(head))
        out = list(lines)
        labels = [r.label for r in t.rows]
        refs: dict[str, str] = {}
        if t.compare:
            for i, row in enumerate(t.rows):
                ref = (
                    row.versus if row.versus is not None
                    else t.compare if t.compare != "previous"
                    else labels[i - 1] if i else None
                )  # fmt: skip
                if ref is not None and ref != row.label:
                    refs[row.label] = ref
        found = verdicts([self.paired(label, ref) for label, ref in refs.items()])
        verdict = dict(zip(refs, found, strict=True))
        for row in t.rows:
            label = row.label
            cells = [label, str(self.stat(label)), str(self.stat(label, key="geometry_iou"))]
            if t.compare:
                cell = str(verdict[label]) if label in verdict else "—"
                cells.append(cell if row.versus is None else f"{cell} (vs {row.versus})")
            if t.paper:
                cells.append(t.paper.get(label, "—"))
            out.append(_md_row(cells))
        out.append(self._baseline_row(len(head)))
        if refs:
            out += ["", family_note(found)]
        return out

    def _md_modalities(self) -> list[str]:
        ablations = [(c, a) for c in self.table.conditions if (a := c.ablation) is not None]
        head = ["row", "mIoU", "geometry IoU"] + [
            f"{_ABLATION_NAMES[a.kind]}: mIoU / IoU" for _, a in ablations
        ]
        if self.table.paper:
            head.append("paper mIoU")
        out = [_md_row(head), _md_rule(len(head))]
        for row in self.table.rows:
            cells = [row.label, str(self.stat(row.label)),
                     str(self.stat(row.label, key="geometry_iou"))]  # fmt: skip
            for c, _ in ablations:
                cells.append(self.pair(row.label, c.name) if self.applies(row.label, c) else "n/a")
            if self.table.paper:
                cells.append(self.table.paper.get(row.label, "—"))
            out.append(_md_row(cells))
        out.append(self._baseline_row(len(head)))
        out += ["", "Loss terms over the last quarter of training (mean over seeds; share of "
                "the summed terms):", ""]  # fmt: skip
        out += self._md_losses()
        out += ["", "Per-class IoU (clean input, mean over seeds):", ""]
        out += self._md_per_class()
        return out

    def _md_losses(self) -> list[str]:
        terms: dict[str, dict[str, float]] = {}
        for label, runs in self.by_row.items():
            sums: dict[str, list[float]] = {}
            for r in runs:
                for k, v in ((r.train or {}).get("loss_terms") or {}).items():
                    if k != "loss":
                        sums.setdefault(k, []).append(v)
            terms[label] = {k: statistics.fmean(v) for k, v in sums.items()}
        keys = sorted({k for v in terms.values() for k in v})
        if not keys:
            return ["(no finished run)"]
        out = [_md_row(["row", *keys]), _md_rule(len(keys) + 1)]
        for label, vals in terms.items():
            total = sum(vals.values()) or math.nan
            out.append(_md_row([label] + [
                f"{vals[k]:.3f} ({100 * vals[k] / total:.0f} %)" if k in vals else "—" for k in keys
            ]))  # fmt: skip
        return out

    def _md_per_class(self) -> list[str]:
        names = self.class_names()
        if not names:
            return ["(no finished run)"]
        means = {label: self.per_class(label) for label in self.by_row}
        out = [_md_row(["class", *self.by_row, "trivial baseline"]),
               _md_rule(len(self.by_row) + 2)]  # fmt: skip
        for name in names:
            cells = [name] + [
                f"{means[label][name]:.1f}" if name in means[label] else "—" for label in means
            ]
            b = None if self.baseline is None else self.baseline.per_class.get(name)
            cells.append("—" if b is None else f"{100 * b:.1f}")
            out.append(_md_row(cells))
        return out

    def object_stat(self, row: str, condition: str = "clean") -> Stat:
        """Per seed, the mean IoU over the object classes
        (:data:`coocc.labels.NUSCENES_OBJECTS`)."""
        vals = [_object_miou(r.scores(condition)) for r in self.by_row[row]]
        return Stat(tuple(v for v in vals if v is not None), self.experiment.seeds)

    def _md_controls(self) -> list[str]:
        perturbed = [c for c in self.table.conditions if c.name != "clean"]
        head = ["row", "mIoU", "object mIoU"]
        for c in perturbed:
            head += [f"{c.name}: mIoU", f"{c.name}: object mIoU", "object mIoU kept"]
        out = [_md_row(head), _md_rule(len(head))]
        first = self.table.rows[0].label
        for row in self.table.rows:
            clean = self.object_stat(row.label)
            cells = [row.label, str(self.stat(row.label)), str(clean)]
            for c in perturbed:
                if not self.applies(row.label, c):
                    cells += ["n/a"] * 3
                    continue
                moved = self.object_stat(row.label, c.name)
                kept = moved.mean / clean.mean if moved.values and clean.mean > 0 else math.nan
                cells += [str(self.stat(row.label, c.name)), str(moved),
                          "—" if math.isnan(kept) else f"{100 * kept:.0f} %"]  # fmt: skip
            out.append(_md_row(cells))
        base = _object_miou(self.baseline)
        objects = "—" if base is None else f"{base:.1f}"
        out.append(_md_row(["trivial baseline", self.baseline_value(), objects]
                           + [""] * (len(head) - 3)))  # fmt: skip
        others = [row.label for row in self.table.rows[1:]]
        effects = [e for label in others for e in (
            self.paired(label, first),
            self._paired(label, first, lambda r: _object_miou(r.scores("clean"))),
        )]  # fmt: skip
        found = verdicts(effects)
        for i, label in enumerate(others):
            out += ["", f"{label} vs {first} (clean): mIoU {found[2 * i]}, object mIoU "
                    f"{found[2 * i + 1]}."]  # fmt: skip
        if others:
            out += ["", family_note(found)]
        out += ["", "Per-class IoU (clean input, mean over seeds):", "", *self._md_per_class()]
        return out

    def _md_benchmark(self) -> list[str]:
        names = self.class_names()
        head = ["row", "IoU", "mIoU", *names]
        out = [_md_row(head), _md_rule(len(head))]
        for row in self.table.rows:
            means = self.per_class(row.label)
            cells = [row.label, str(self.stat(row.label, key="geometry_iou")),
                     str(self.stat(row.label))]  # fmt: skip
            cells += [f"{means[n]:.1f}" if n in means else "—" for n in names]
            out.append(_md_row(cells))
        base = self.baseline.per_class if self.baseline is not None else {}
        cells = ["trivial baseline", self.baseline_value("geometry_iou"), self.baseline_value()]
        for n in names:
            v = base.get(n)
            cells.append("—" if v is None else f"{100 * v:.1f}")
        out.append(_md_row(cells))
        if self.table.improvement is not None:
            a, b = self.table.improvement
            miou, iou = verdicts([self.paired(a, b, "miou"), self.paired(a, b, "geometry_iou")])
            out += [
                "",
                f"Improvement, {a} − {b}: mIoU {miou}, IoU {iou}.",
                "",
                family_note([miou, iou]),
            ]
        if self.table.submission is not None:
            out += [
                "",
                f"`submission.zip`: the {self.table.submission} model's (seed 0) predictions "
                "of the evaluation split in the benchmark's layout "
                "(`sequences/NN/predictions/*.label`); `submission.json` lists them.",
            ]
        return out

    def curve(self, row: str) -> dict[int, list[float]]:
        """Step → the row's validation mIoU (percent) of each seed scored at that step."""
        out: dict[int, list[float]] = {}
        for r in self.by_row[row]:
            for step, scores in learning_curve_points(r):
                miou = scores.whole.metric("miou")
                if not math.isnan(miou):
                    out.setdefault(step, []).append(100 * miou)
        return dict(sorted(out.items()))

    def _md_curves(self) -> list[str]:
        steps = sorted({s for row in self.by_row for s in self.curve(row)})
        head = ["row", "plateau mIoU", f"steps to within {PLATEAU_TOLERANCE}",
                *(f"step {s}" for s in steps)]  # fmt: skip
        out = [_md_row(head), _md_rule(len(head))]
        for row in self.by_row:
            means = {s: statistics.fmean(v) for s, v in self.curve(row).items()}
            plateau, reached = curve_plateau(means)
            cells = [row, "—" if plateau is None else f"{plateau:.1f}",
                     "not reached" if reached is None else str(reached)]  # fmt: skip
            cells += [f"{means[s]:.1f}" if s in means else "—" for s in steps]
            out.append(_md_row(cells))
        out += [
            "",
            "mIoU (%) on the validation split, mean over the seeds scored at each step; the "
            "plateau is the mean of the last three evaluations (a curve still rising puts it "
            "below the true one), and a row reaches it at the first step from which its mean "
            f"curve stays within {PLATEAU_TOLERANCE} mIoU of it.",
        ]
        return out

    def _plot_curves(self) -> bytes:
        fig, axes = _figure(1, 1, (8, 4))
        ax = axes[0]
        for row in self.by_row:
            curve = self.curve(row)
            if not curve:
                continue
            steps = list(curve)
            ax.plot(steps, [statistics.fmean(v) for v in curve.values()], marker="o", ms=3,
                    label=row)  # fmt: skip
            ax.fill_between(steps, [min(v) for v in curve.values()],
                            [max(v) for v in curve.values()], alpha=0.2)  # fmt: skip
        ax.set_xlabel("training step")
        ax.set_ylabel("validation mIoU (%)")
        ax.legend(fontsize=8)
        fig.suptitle(f"{self.table.name}: mean and range over the seeds", fontsize=10)
        return _png(fig)

    def own_gate(self) -> str:
        """The rows' own ``decoder.refine_threshold`` (the clean column's gate), as stored."""
        gates = {
            r.config.get("decoder", {}).get("refine_threshold", 0.5)
            for r in self.records if r.config is not None
        }  # fmt: skip
        return ", ".join(f"{g:g}" for g in sorted(gates)) or "the model's own"

    def gate_columns(self) -> list[tuple[Condition, str]]:
        """(condition, column name): the model's own gate first, then each scored gate."""
        own = f"own gate ({self.own_gate()})"
        return [(c, own if c.refine_threshold is None else c.name) for c in self.table.conditions]

    def chosen_gate(self) -> tuple[str, float] | None:
        """The column of the highest mean mIoU over the rows (each row's mean over its
        seeds; a column counts only where every row has a score), and that mean."""
        best: tuple[str, float] | None = None
        for c, column in self.gate_columns():
            means = [self.stat(r.label, c.name).mean for r in self.table.rows]
            if not means or any(math.isnan(m) for m in means):
                continue
            value = statistics.fmean(means)
            if best is None or value > best[1]:
                best = (column, value)
        return best

    def _md_gate(self) -> list[str]:
        columns = self.gate_columns()
        out: list[str] = []
        for key, name in _METRICS:
            out += ["", f"### {name}", ""]
            head = ["row", *(column for _, column in columns)]
            out += [_md_row(head), _md_rule(len(head))]
            for row in self.table.rows:
                out.append(_md_row([row.label] + [
                    str(self.stat(row.label, c.name, key)) if self.applies(row.label, c)
                    else "n/a" for c, _ in columns
                ]))  # fmt: skip
        clean, lower = columns[0], columns[1:]
        out += ["", f"### Δ mIoU from the {clean[1]}, paired by seed", ""]
        head = ["row", *(column for _, column in lower)]
        out += [_md_row(head), _md_rule(len(head))]
        effects = [
            PairedEffect.by_seed(
                {r.seed: metric(r, c.name) for r in self.by_row[row.label]},
                {r.seed: metric(r, clean[0].name) for r in self.by_row[row.label]},
            )
            for row in self.table.rows
            for c, _ in lower
        ]
        found = verdicts(effects)
        for i, row in enumerate(self.table.rows):
            cells = found[i * len(lower) : (i + 1) * len(lower)]
            out.append(_md_row([row.label, *map(str, cells)]))
        out += ["", family_note(found), ""]
        chosen = self.chosen_gate()
        if chosen is None:
            out.append("No gate chosen: a row lacks scores.")
        else:
            out.append(
                f"Highest mean mIoU over the rows: **{chosen[0]}** ({chosen[1]:.1f}); the "
                "tables are run at this gate (`--set decoder.refine_threshold=...`)."
            )
        return out

    def _plot_gate(self) -> bytes:
        columns = self.gate_columns()
        fig, axes = _figure(1, 2, (12, 4))
        xs = list(range(len(columns)))
        for ax, (key, name) in zip(axes, _PLOT_METRICS, strict=False):
            for row in self.table.rows:
                stats = [self.stat(row.label, c.name, key) for c, _ in columns]
                line = ax.plot(xs, [s.mean for s in stats], marker="o", label=row.label)[0]
                band = [s.interval() for s in stats]
                ax.fill_between(xs, [lo for lo, _ in band], [hi for _, hi in band],
                                color=line.get_color(), alpha=0.15, linewidth=0)  # fmt: skip
            ax.set_xticks(xs, [column for _, column in columns], fontsize=8)
            ax.set_xlabel("refinement gate")
            ax.set_ylabel(name)
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{self.table.name}: mean over the seeds and its 95 % t band", fontsize=10)
        return _png(fig)

    def _md_ranges(self) -> list[str]:
        boxes = [k for k in self._boxes()]
        head = ["row"] + [f"{b}: mIoU / IoU" for b in boxes]
        out = [_md_row(head), _md_rule(len(head))]
        for row in self.table.rows:
            out.append(_md_row([row.label] + [self.pair(row.label, box=b) for b in boxes]))
        base = [f"{self.baseline_value(box=b)} / {self.baseline_value('geometry_iou', b)}"
                for b in boxes]  # fmt: skip
        out.append(_md_row(["trivial baseline", *base]))
        if self.table.improvement is not None:
            a, b = self.table.improvement
            out += ["", f"Improvement, {a} − {b}:", ""]
            out += [_md_row(["metric", *boxes]), _md_rule(len(boxes) + 1)]
            keys: tuple[tuple[Metric, str], ...] = (("miou", "mIoU"), ("geometry_iou", "IoU"))
            found = verdicts([self.paired(a, b, key, box) for key, _ in keys for box in boxes])
            for k, (_, name) in enumerate(keys):
                cells = found[k * len(boxes) : (k + 1) * len(boxes)]
                out.append(_md_row([name, *map(str, cells)]))
            out += ["", family_note(found)]
        return out

    def paired(
        self, a: str, b: str, key: Metric = "miou", box: str = "all", condition: str = "clean"
    ) -> PairedEffect:
        """Row a − row b in a metric, over the seeds both rows have."""
        return self._paired(a, b, lambda r: metric(r, condition, key, box))

    def _paired(self, a: str, b: str, value: Callable[[RunRecord], float | None]) -> PairedEffect:
        return PairedEffect.by_seed(
            {r.seed: value(r) for r in self.by_row[a]}, {r.seed: value(r) for r in self.by_row[b]}
        )

    def _boxes(self) -> list[str]:
        for r in self.records:
            scores = r.scores("clean")
            if scores is not None:
                return list(scores.boxes)
        return ["25m", "50m", "100m"]

    def _md_robustness(self) -> list[str]:
        out: list[str] = []
        for key, name in _METRICS:
            for title, conditions in self._robustness_groups():
                if len(conditions) < 2:
                    continue  # the table has no condition of this group
                out += ["", f"### {name}: {title}", ""]
                head = ["row"] + [c.name for c in conditions]
                out += [_md_row(head), _md_rule(len(head))]
                for row in self.table.rows:
                    out.append(_md_row([row.label] + [
                        str(self.stat(row.label, c.name, key)) if self.applies(row.label, c)
                        else "n/a" for c in conditions
                    ]))  # fmt: skip
        return out

    def _robustness_groups(self) -> list[tuple[str, list[Condition]]]:
        by_name = {c.name: c for c in self.table.conditions}
        clean = [by_name["clean"]]

        def pick(names: list[str]) -> list[Condition]:
            return clean + [by_name[n] for n in names if n in by_name]

        return [
            ("rotation error (°)", pick([miscalibrated(r, 0).name for r in ROT_LEVELS])),
            ("translation error (cm)", pick([miscalibrated(0, t).name for t in TRANS_LEVELS])),
            ("rotation and translation",
             pick([miscalibrated(r, t).name
                   for r, t in zip(ROT_LEVELS, TRANS_LEVELS, strict=True)])),
            ("sensor degradations",
             pick([c.name for c in self.table.conditions if c.degradation is not None])),
        ]  # fmt: skip

    def _md_diagnosis(self) -> list[str]:
        """coocc.experiments.diagnose's statistics, a line per run: a collapse or a gate
        that closed is one seed's event, which a mean over seeds would hide."""
        out = [
            "On the first 4 evaluation samples (clean input), one line per run beside its "
            "clean mIoU. GT-occupied voxels holding a LiDAR return (any sweep) and those "
            "without one: the share predicted occupied, and with the right class.",
            "",
        ]
        head = ["row · seed", "mIoU", "with a return: voxels / occupied / class",
                "without: voxels / occupied / class"]  # fmt: skip
        out += [_md_row(head), _md_rule(len(head))]
        fused, missing = [], []
        for label, runs in self.by_row.items():
            for r in sorted(runs, key=lambda r: r.seed):
                name = f"{label} · {r.seed}"
                if not r.diagnosis:
                    missing.append(name)
                    continue
                if "observed" not in r.diagnosis:
                    continue  # its error is listed under Errors
                miou = metric(r, "clean")
                cells = [name, "—" if miou is None else f"{miou:.2f}"]
                for part in ("with_return", "without_return"):
                    o = r.diagnosis["observed"][part]
                    cells.append(
                        f"{o['voxels']:.0f} / {100 * o['occupied']:.0f} % / "
                        f"{100 * o['class']:.0f} %"
                    )
                out.append(_md_row(cells))
                if "fusion" in r.diagnosis:
                    fused.append((name, r.diagnosis["fusion"]))
        if missing:
            out += ["", f"Not diagnosed (no model kept, e.g. scores reused): {', '.join(missing)}."]
        if not fused:
            return out
        out += [
            "",
            "Fused models: non-empty fraction of the fused grid per volume; each input's share "
            "of the fusion's first layer (RMS of that layer on the input alone, normalised; "
            "VisFuser: its mean visibility weight); GSFusion's LiDAR voxels with 0..k camera "
            "neighbours in the radius and its gate ω (fraction exactly 0, mean, 90th "
            "percentile).",
            "",
        ]
        head = ["row · seed", "camera / LiDAR non-empty", "input share", "neighbours 0..k",
                "ω = 0", "ω mean", "ω p90"]  # fmt: skip
        out += [_md_row(head), _md_rule(len(head))]
        for name, f in fused:
            share = f.get("input_share", {})
            cells = [
                name,
                f"{100 * f['camera_nonempty']:.0f} % / {100 * f['lidar_nonempty']:.1f} %",
                ", ".join(f"{k} {100 * v:.0f} %" for k, v in share.items()) or "—",
                " / ".join(f"{100 * v:.0f} %" for v in f.get("neighbours", [])) or "—",
            ]
            zero = f.get("omega_zero")
            cells.append("—" if zero is None else f"{100 * zero:.0f} %")
            for key in ("omega_mean", "omega_p90"):
                cells.append(f"{f[key]:.3f}" if key in f else "—")
            out.append(_md_row(cells))
        return out

    def seeds(self) -> list[int]:
        """The planned seeds and those a target MDE added."""
        return sorted({*range(self.experiment.seeds), *(r.seed for r in self.records)})

    def added_seeds(self) -> list[int]:
        """The seeds beyond the planned ones (a target MDE's)."""
        return [s for s in self.seeds() if s >= self.experiment.seeds]

    def _md_seeds(self) -> list[str]:
        seeds = self.seeds()
        head = ["row"] + [f"seed {s}: mIoU / IoU" for s in seeds]
        out = [_md_row(head), _md_rule(len(head))]
        for label, runs in self.by_row.items():
            cells = [label]
            for s in seeds:
                r = next((r for r in runs if r.seed == s), None)
                miou = None if r is None else metric(r, "clean")
                iou = None if r is None else metric(r, "clean", "geometry_iou")
                if miou is None or iou is None:
                    cells.append("error" if r is not None and r.error else "—")
                else:
                    cells.append(f"{miou:.2f} / {iou:.2f}")
            out.append(_md_row(cells))
        return out

    # --- plots -------------------------------------------------------------------------

    def plots(self) -> dict[str, bytes]:
        """The table's declared figures, by file name (none before a run is scored)."""
        if not any(r.evals for r in self.records):
            return {}
        plotters = self._plotters()
        return {name: draw() for name, draw in (plotters[p] for p in self.table.plots)}

    def _plot_bars(self) -> bytes:
        fig, axes = _figure(1, 2, (10, 3.6))
        labels = list(self.by_row)
        for ax, (key, name) in zip(axes, _PLOT_METRICS, strict=False):
            stats = [self.stat(label, key=key) for label in labels]
            means = [s.mean for s in stats]
            errs = [s.err for s in stats]
            ax.bar(range(len(labels)), means, yerr=errs, capsize=4, color="#4C72B0")
            if self.baseline is not None:
                ax.axhline(100 * self.baseline.whole.metric(key), color="#C44E52", ls="--",
                           label="trivial baseline")  # fmt: skip
                ax.legend(loc="lower right", fontsize=8)
            ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
            ax.set_ylabel(name)
        fig.suptitle(
            f"{self.table.name}: mean ± std over {self.experiment.seeds} seeds", fontsize=10
        )
        return _png(fig)

    def _plot_per_class(self) -> bytes:
        names = self.class_names()
        fig, axes = _figure(1, 1, (12, 4))
        ax = axes[0]
        width = 0.8 / (len(self.by_row) + 1)
        for i, label in enumerate(self.by_row):
            means = self.per_class(label)
            ax.bar([j + i * width for j in range(len(names))],
                   [means.get(n, 0.0) for n in names], width, label=label)  # fmt: skip
        if self.baseline is not None:
            vals = [100 * (self.baseline.per_class.get(n) or 0.0) for n in names]
            ax.bar([j + len(self.by_row) * width for j in range(len(names))], vals, width,
                   label="trivial baseline", color="#999999")  # fmt: skip
        ax.set_xticks([j + 0.4 for j in range(len(names))], names, rotation=45, ha="right",
                      fontsize=8)  # fmt: skip
        ax.set_ylabel("IoU % (clean, mean over seeds)")
        ax.legend(fontsize=8)
        return _png(fig)

    def _plot_calibration(self) -> bytes:
        groups = self._robustness_groups()[:3]
        fig, axes = _figure(2, 3, (14, 7))
        for col, (title, conditions) in enumerate(groups):
            levels = list(range(len(conditions)))
            for r, (key, name) in enumerate(_PLOT_METRICS):
                ax = axes[r * 3 + col]
                for row in self.table.rows:
                    if not all(self.applies(row.label, c) for c in conditions[1:]):
                        continue
                    stats = [self.stat(row.label, c.name, key) for c in conditions]
                    line = ax.plot(levels, [s.mean for s in stats], marker="o",
                                   label=row.label)[0]  # fmt: skip
                    band = [s.interval() for s in stats]
                    ax.fill_between(levels, [lo for lo, _ in band], [hi for _, hi in band],
                                    color=line.get_color(), alpha=0.15, linewidth=0)  # fmt: skip
                ax.set_xticks(levels, [c.name for c in conditions], rotation=20, fontsize=7)
                ax.set_ylabel(name)
                if r == 0:
                    ax.set_title(title, fontsize=10)
        axes[0].legend(fontsize=7)
        return _png(fig)

    def _plot_sensors(self) -> bytes:
        title, conditions = self._robustness_groups()[3]
        fig, axes = _figure(1, 2, (14, 4))
        rows = [r.label for r in self.table.rows]
        width = 0.8 / len(rows)
        for ax, (key, name) in zip(axes, _PLOT_METRICS, strict=False):
            for i, label in enumerate(rows):
                xs, ys, es = [], [], []
                for j, c in enumerate(conditions):
                    if self.applies(label, c):
                        s = self.stat(label, c.name, key)
                        xs.append(j + i * width)
                        ys.append(s.mean)
                        es.append(s.err)
                ax.bar(xs, ys, width, yerr=es, capsize=2, label=label)
            ax.set_xticks([j + 0.4 for j in range(len(conditions))], [c.name for c in conditions],
                          fontsize=8)  # fmt: skip
            ax.set_ylabel(name)
            ax.set_title(title, fontsize=10)
        axes[0].legend(fontsize=7)
        return _png(fig)


_METRICS: tuple[tuple[Metric, str], ...] = (("miou", "mIoU"), ("geometry_iou", "geometry IoU"))
_PLOT_METRICS: tuple[tuple[Metric, str], ...] = tuple((k, f"{n} %") for k, n in _METRICS)
_ABLATION_NAMES = {
    "images": "images zeroed",
    "cameras": "cameras permuted",
    "lidar": "LiDAR removed",
}


def curve_plateau(means: dict[int, float]) -> tuple[float | None, int | None]:
    """(plateau, step reaching it) of a mean learning curve (step → mIoU, in step order):
    the plateau is the mean of the last three points; the step is the first from which
    every later point is within :data:`PLATEAU_TOLERANCE` of it (None, None: fewer than
    three points)."""
    if len(means) < 3:
        return None, None
    steps = list(means)
    plateau = statistics.fmean(means[s] for s in steps[-3:])
    reached = None
    for s in reversed(steps):
        if abs(means[s] - plateau) > PLATEAU_TOLERANCE:
            break
        reached = s
    return plateau, reached


def _md_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _md_rule(n: int) -> str:
    return "|" + "---|" * n


def _figure(rows: int, cols: int, size: tuple[float, float]) -> tuple[Any, list[Any]]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, [ax for line in axes for ax in line]


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()
