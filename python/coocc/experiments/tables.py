"""The paper's tables (and the robustness study it argues for but never runs) as declared
lists of rows: a row is a label and the config overrides that make it, run on the
experiment's base config and data. Each table also names the test-time conditions its
rows are scored under (:class:`Condition`); every row × seed is one trained model.

Rows of different tables that resolve to the same configuration share one run (the run
store is keyed by the resolved config, :mod:`coocc.experiments.runner`), so the fused
model of ``modalities`` is also ``components``' last row and ``fusion``'s k = 2 row.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum
from typing import Literal

from coocc.config import (
    CAMERA_ONLY_MODEL,
    LIDAR_ONLY_MODEL,
    ConfigKey,
    as_overrides,
    config_keys,
    parse_override,
)
from coocc.evaluation import (
    ABLATIONS,
    CLEAN,
    Condition,
    ablated,
    degraded,
    gated,
    miscalibrated,
)
from coocc.experiments import TABLE_NAMES


@dataclass(frozen=True)
class Row:
    """A table row: ``label`` → config ``overrides`` (``key=value``); ``data`` names
    which of the experiment's datasets trains it (``"miscalib"``: the one whose written
    calibration is perturbed, ``coocc experiment --data-miscalib``)."""

    label: str
    overrides: tuple[str, ...] = ()
    data: Literal["main", "miscalib"] = "main"
    halved_keys: tuple[ConfigKey, ...] = ()
    """Integer keys set to half their value in the base config (after ``--set``), before
    ``overrides``: the paper's n_s = 56 beside its 112 whatever the base's n_s."""
    versus: str | None = None
    """In a table with a ``compare`` column: the row this row's Δ is against instead (a
    variant that replaces the row above rather than adding to it)."""

    def __post_init__(self) -> None:
        for item in self.overrides:  # a misspelt key fails where the row is declared
            ConfigKey(".".join(parse_override(item)[0]))


class Layout(Enum):
    """How ``table.md`` lays out a table's scores (each has its renderer in report.py)."""

    GENERIC = "one row per model: mIoU, geometry IoU, the Δ and the paper's value"
    MODALITIES = "each model also with an input taken away, loss terms, per-class IoU"
    CONTROLS = "object mIoU clean and perturbed, the share a perturbation keeps"
    RANGES = "mIoU / geometry IoU inside each range box"
    ROBUSTNESS = "one column per test-time condition, grouped by kind"
    BENCHMARK = "one row per model: IoU, mIoU and every class's IoU in the benchmark's order"
    CURVES = "each model's validation mIoU at every evaluation, its plateau and when it nears it"
    GATE = "each model at each refinement gate, its paired Δ from its own gate, the gate chosen"


class Plot(Enum):
    """A figure written beside ``table.md`` (each has its renderer in report.py)."""

    BARS = "miou.png: mIoU and geometry IoU per row, mean ± std"
    PER_CLASS = "per_class.png: per-class IoU of every row and the trivial baseline"
    CALIBRATION = (
        "calibration.png: each metric against each calibration error, mean over seeds and "
        "its 95 % t band"
    )
    SENSORS = "sensors.png: each metric under each sensor degradation"
    CURVES = "curves.png: validation mIoU against the training step, mean and range over seeds"
    GATE = "gate.png: mIoU and geometry IoU against the refinement gate, mean over seeds"


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    rows: tuple[Row, ...]
    conditions: tuple[Condition, ...] = (CLEAN,)
    paper: dict[str, str] = field(default_factory=dict)  # row label → the paper's mIoU
    compare: str | None = None
    """Each row's Δ mIoU is against ``"previous"`` row (an ablation that adds one part at
    a time) or the row of this label; None: no Δ column."""
    improvement: tuple[str, str] | None = None
    """(A, B): the table also reports A − B paired by seed (the paper's "improvement" row)."""
    submission: str | None = None
    """The row whose first seed writes the benchmark submission of the evaluation split
    (SemanticKITTI: ``submission.zip``, :mod:`coocc.experiments.submission`)."""
    headline: tuple[tuple[str, str], ...] = ()
    """(A, B) pairs whose paired mIoU difference the table exists to measure: with a
    target MDE (``coocc experiment --target-mde``) their rows get seeds until each
    comparison's MDE reaches it."""
    diagnose: bool = False  # also measure what each model does with its inputs (diagnose.py)
    layout: Layout = Layout.GENERIC
    plots: tuple[Plot, ...] = (Plot.BARS,)

    def __post_init__(self) -> None:
        labels = [r.label for r in self.rows]
        if len(set(labels)) != len(labels):
            raise ValueError(f"table {self.name!r}: two rows share a label: {labels}")
        if self.compare not in (None, "previous", *labels):
            raise ValueError(f"table {self.name!r}: compare {self.compare!r} is not a row")
        if self.submission is not None and self.submission not in labels:
            raise ValueError(f"table {self.name!r}: submission {self.submission!r} is not a row")
        if self.improvement is not None and not set(self.improvement) <= set(labels):
            raise ValueError(f"table {self.name!r}: improvement {self.improvement} is not two rows")
        for row in self.rows:
            if row.versus is not None and row.versus not in labels:
                raise ValueError(f"table {self.name!r}: row {row.label!r} versus {row.versus!r}")
        for pair in self.headline:
            if len(pair) != 2 or not set(pair) <= set(labels):
                raise ValueError(f"table {self.name!r}: headline {pair} is not two rows")
        unknown = sorted(set(self.paper) - set(labels))
        if unknown:
            raise ValueError(f"table {self.name!r}: paper values for no row: {unknown}")

    def only(self, labels: tuple[str, ...]) -> Table:
        """This table with only the rows of ``labels`` (a ValueError names an unknown one)."""
        known = [r.label for r in self.rows]
        unknown = [label for label in labels if label not in known]
        if unknown:
            raise ValueError(f"no row {unknown[0]!r} in {self.name}; its rows: {known}")
        rows = tuple(
            r if r.versus in (None, *labels) else dataclasses.replace(r, versus=None)
            for r in self.rows
            if r.label in labels
        )
        compare = self.compare if self.compare in (None, "previous", *labels) else None
        paper = {k: v for k, v in self.paper.items() if k in labels}
        improvement = self.improvement
        if improvement is not None and not set(improvement) <= set(labels):
            improvement = None
        submission = self.submission if self.submission in labels else None
        headline = tuple(p for p in self.headline if set(p) <= set(labels))
        return dataclasses.replace(
            self, rows=rows, compare=compare, paper=paper, improvement=improvement,
            submission=submission, headline=headline,
        )  # fmt: skip


CAMERA_ONLY = Row("camera-only", as_overrides(CAMERA_ONLY_MODEL))
LIDAR_ONLY = Row("LiDAR-only", as_overrides(LIDAR_ONLY_MODEL))
# The LiDAR-only model with the fused model's decoder (refinement on): the comparison in
# which fusion is the only difference.
LIDAR_ONLY_REFINED = Row("LiDAR-only, refined", ("camera.enabled=false",))
FUSED = Row("fused (GSFusion)")
CONCAT = Row("concatenated", ("fusion.kind=concat",))
WEIGHTED = Row("weighted", ("fusion.kind=weighted",))
ORACLE_FUSED = Row("fused, oracle camera", ("camera.input=oracle",))
# OpenOccupancy's M-CONet at the experiment's scale and recipe: what sets it apart from
# Co-Occ's model, its fusion (VisFuser), its KL depth loss and no rendering (its depth
# weight × 3 is moot under its loss normalisation and is not carried over).
MCONET = Row("M-CONet", ("fusion.kind=weighted", "loss.depth_kind=kld", "render.enabled=false"))

# The modalities rows scored on the validation split after every epoch (the curves
# table); the gate table scores the same models, so it trains nothing after it.
CURVE_ROWS = tuple(
    dataclasses.replace(r, overrides=(*r.overrides, "train.eval_every=1"))
    for r in (CAMERA_ONLY, LIDAR_ONLY, LIDAR_ONLY_REFINED, FUSED, ORACLE_FUSED)
)

GATES = (0.4, 0.3, 0.2, 0.1)
"""The refinement gates the gate table scores beside the model's own (0.5 by default)."""

PLATEAU_TOLERANCE = 0.3
"""mIoU points: a learning curve has reached its plateau once it stays this close."""

ROT_LEVELS = (0.5, 1.0, 2.0, 3.0)
TRANS_LEVELS = (5.0, 10.0, 20.0, 30.0)
ROBUSTNESS_CONDITIONS = (
    CLEAN,
    *(miscalibrated(r, 0.0) for r in ROT_LEVELS),
    *(miscalibrated(0.0, t) for t in TRANS_LEVELS),
    *(miscalibrated(r, t) for r, t in zip(ROT_LEVELS, TRANS_LEVELS, strict=True)),
    degraded("beams=16"),
    degraded("beams=8"),
    degraded("points=0.5"),
    degraded("dark=0.3"),
    degraded("noise=0.1"),
)

TABLES: dict[str, Table] = {
    t.name: t
    for t in (
        Table(
            "modalities",
            "Modalities (the main table's camera-only / LiDAR-only / fused rows), each "
            "also scored with an input taken away at test time",
            (CAMERA_ONLY, LIDAR_ONLY, LIDAR_ONLY_REFINED, FUSED, ORACLE_FUSED),
            (CLEAN, *(ablated(a) for a in ABLATIONS)),
            {"fused (GSFusion)": "27.1"},  # nuScenes val, SurroundOcc GT, R101 896×1600
            diagnose=True,
            layout=Layout.MODALITIES,
            plots=(Plot.BARS, Plot.PER_CLASS),
        ),
        Table(
            "components",
            "Components (Table III): base concatenation → + GSFusion → + L_rc → + L_rd, "
            "L_rd as the paper writes it (L1 in metres) and as the authors' code has it "
            "(MSE of depth in units of the ray's length)",
            (
                Row("base (concat)", ("fusion.kind=concat", "render.enabled=false")),
                Row("+ GSFusion", ("render.enabled=false",)),
                Row("+ L_rc", ("render.lambda_depth=0",)),
                Row("+ L_rd", ()),
                Row("+ L_rd, authors' form", ("render.depth_loss=mse_bins",), versus="+ L_rc"),
            ),
            paper={
                "base (concat)": "24.2",
                "+ GSFusion": "25.9",
                "+ L_rc": "26.4",
                "+ L_rd": "27.1",
            },
            compare="previous",
            headline=(("+ GSFusion", "base (concat)"), ("+ L_rd", "+ GSFusion")),
            diagnose=True,  # the gate's activity and what the LiDAR voxels predict, per run
        ),
        Table(
            "fusion",
            "Fusion strategy and parameters (Table IV): k neighbours, n_s rendering samples "
            "(the paper's 56 / 112 are the base config's n_s / 2 and n_s), the search "
            "radius r (fused-grid voxels), and OpenOccupancy's fusions at the same width "
            "(concatenated: ConvFuser; weighted: VisFuser)",
            (
                Row("k=1, n_s/2", ("fusion.k=1",), halved_keys=config_keys("render.n_samples")),
                Row("k=1, n_s", ("fusion.k=1",)),
                Row("k=2, n_s", ()),
                Row("k=3, n_s", ("fusion.k=3",)),
                Row("k=2, r=1", ("fusion.radius=1.0",)),
                Row("k=2, r=4", ("fusion.radius=4.0",)),
                CONCAT,
                WEIGHTED,
            ),
            paper={
                "k=1, n_s/2": "25.9",
                "k=1, n_s": "26.3",
                "k=2, n_s": "27.1",
                "k=3, n_s": "27.2",
                "concatenated": "24.5",
                "weighted": "25.6",
            },
            compare="k=2, n_s",
            headline=(("k=2, n_s", "concatenated"),),
            diagnose=True,
        ),
        Table(
            "ranges",
            "Ranges (Table VI): mIoU / geometry IoU inside the 25 / 50 / 100 m boxes, "
            "M-CONet against Co-Occ and the improvement, then the single-sensor models",
            (MCONET, FUSED, CAMERA_ONLY, LIDAR_ONLY),
            improvement=("fused (GSFusion)", "M-CONet"),
            layout=Layout.RANGES,
        ),
        Table(
            "robustness",
            "Robustness (beyond the paper): calibration errors at test time (rotation °, "
            "translation cm, Gaussian std per camera), LiDAR and camera degradations",
            (FUSED, WEIGHTED, CONCAT, CAMERA_ONLY, LIDAR_ONLY),
            ROBUSTNESS_CONDITIONS,
            layout=Layout.ROBUSTNESS,
            plots=(Plot.CALIBRATION, Plot.SENSORS),
        ),
        Table(
            "miscalib-training",
            "Training on miscalibrated data (beyond the paper): each fusion trained on the "
            "clean calibration and on data whose written calibration is perturbed (images "
            "from the true one), scored under the same test-time calibration errors",
            (
                FUSED,
                Row("fused (GSFusion), trained miscalibrated", (), "miscalib"),
                WEIGHTED,
                Row("weighted, trained miscalibrated", WEIGHTED.overrides, "miscalib"),
                CONCAT,
                Row("concatenated, trained miscalibrated", CONCAT.overrides, "miscalib"),
            ),
            tuple(c for c in ROBUSTNESS_CONDITIONS if c.degradation is None),
            diagnose=True,  # what training on a perturbed calibration does to the gate
            layout=Layout.ROBUSTNESS,
            plots=(Plot.CALIBRATION,),
        ),
        Table(
            "kitti",
            "SemanticKITTI (Table III): the synthetic KITTI layout's val sequence, per class "
            "in the benchmark's order (`--config configs/kitti-demo.toml`), and the "
            "submission the fused model would upload",
            (CAMERA_ONLY, LIDAR_ONLY, FUSED),
            layout=Layout.BENCHMARK,
            submission="fused (GSFusion)",
        ),
        Table(
            "openocc",
            "nuScenes-Occupancy (the appendix's table; OpenOccupancy's benchmark): the "
            "synthetic 0.2 m layout's val split (`--config configs/openocc-demo.toml`), per "
            "class in the benchmark's order, M-CONet against Co-Occ and the improvement",
            (CAMERA_ONLY, LIDAR_ONLY, MCONET, FUSED),
            improvement=("fused (GSFusion)", "M-CONet"),
            layout=Layout.BENCHMARK,
        ),
        Table(
            "curves",
            "Learning curves (beyond the paper): the modalities table's models scored on the "
            "validation split after every epoch; the plateau is the mean of the last three "
            "evaluations, and a budget is reached when the mean curve stays within "
            f"{PLATEAU_TOLERANCE} mIoU of it",
            CURVE_ROWS,
            layout=Layout.CURVES,
            plots=(Plot.CURVES,),
        ),
        Table(
            "gate",
            "The light decoder's refinement gate (beyond the paper; an inference setting): "
            "the curves table's models scored on the validation split with the coarse "
            "voxels predicted more than T occupied refined, T their own "
            "`decoder.refine_threshold` (clean) and each lower gate; the tables' gate is "
            "the one of the highest mean mIoU over the rows",
            tuple(r for r in CURVE_ROWS if r.label != LIDAR_ONLY.label),  # it does not refine
            (CLEAN, *(gated(t) for t in GATES)),
            layout=Layout.GATE,
            plots=(Plot.GATE,),
        ),
        Table(
            "controls",
            "Positive control on the nusc-sim test bed (docs/design.md §10): a fused model "
            "whose camera sees the GT classes (one-hot, in place of RGB) against the "
            "LiDAR-only model, and the same model under a 2° + 20 cm calibration error "
            "(the RGB control is the modalities table on the same data)",
            (LIDAR_ONLY_REFINED, ORACLE_FUSED),
            (CLEAN, miscalibrated(2.0, 20.0)),
            diagnose=True,
            layout=Layout.CONTROLS,
        ),
    )
}

assert (*TABLES, "efficiency") == TABLE_NAMES

EFFICIENCY_PRESETS = ("nusc-r50-256x704", "nusc-r50-896x1600", "nusc-r101-896x1600")
"""Table V's rows: image size and backbone at the paper's model."""
