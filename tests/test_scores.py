"""Scores as the typed end of evaluation: the JSON round trip, every committed score file
read (files from before the version field too), malformed fields named, and no module
outside coocc.evaluation reaching into a score's dict."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from coocc.evaluation import (
    BoxScores,
    Evaluator,
    NotApplicable,
    RayScores,
    Scores,
)
from coocc.evaluation.scores import SCORES_VERSION, outcomes_from_json, outcomes_to_json
from coocc.experiments.report import Report
from coocc.experiments.results_file import load_results
from coocc.experiments.runner import Baseline, BaselineFailure, Experiment, RunRecord
from coocc.experiments.tables import TABLES
from coocc.json_fields import FieldError

ROOT = Path(__file__).resolve().parents[1]


def _scores() -> Scores:
    rays = RayScores(0.4, {1.0: 0.3, 2.0: 0.4, 4.0: 0.5}, {"car": (0.1, None, 0.3)}, 1.25, 900, 12)
    boxes = {"25m": BoxScores(0.2, 0.6), "50m": BoxScores(0.15, 0.5)}
    return Scores(0.1, 0.4, {"car": 0.2, "truck": None}, 1234, boxes, rays)


def test_scores_survive_their_json_and_carry_the_version() -> None:
    s = _scores()
    doc = json.loads(json.dumps(s.to_json()))
    assert doc["version"] == SCORES_VERSION
    assert doc["all"] == {"miou": 0.1, "geometry_iou": 0.4,
                          "per_class": {"car": 0.2, "truck": None}, "voxels": 1234}  # fmt: skip
    assert doc["ray_iou"]["ray_iou@2"] == 0.4 and doc["25m"] == {"miou": 0.2, "geometry_iou": 0.6}
    assert Scores.from_json(doc) == s
    assert s.box("all") == BoxScores(0.1, 0.4) and s.box("50m") == BoxScores(0.15, 0.5)
    assert s.box("10m") is None
    assert s.mean_iou(["car", "truck", "bus"]) == pytest.approx(0.2)
    assert s.mean_iou(["truck"]) is None
    outcomes = {"clean": s, "ablate:lidar": NotApplicable("no LiDAR branch")}
    assert outcomes_from_json(json.loads(json.dumps(outcomes_to_json(outcomes))), "e") == outcomes


def test_the_evaluator_gives_scores_that_match_its_confusion_matrices() -> None:
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 4, (1, 8, 8, 2)).astype(np.uint8)
    pred = np.where(rng.random(gt.shape) < 0.7, gt, 0).astype(np.uint8)
    ev = Evaluator(3, (8, 8, 2), 1.0, (-4, -4, 0, 4, 4, 2))
    ev.update(torch.from_numpy(pred), torch.from_numpy(gt))
    s = ev.results(names=("a", "b", "c"))
    cm = ev.matrices["all"]
    assert s.miou == cm.miou() and s.geometry_iou == cm.geometry_iou()
    assert list(s.per_class) == ["a", "b", "c"] and list(s.boxes) == ["2m", "4m", "8m"]
    assert s.boxes["2m"].miou == ev.matrices["2m"].miou()
    assert Scores.from_json(s.to_json()) == s


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d.pop("all"), "scores.all: missing"),
        (lambda d: d["all"].pop("geometry_iou"), "scores.all.geometry_iou: missing"),
        (lambda d: d["all"].update(miou="high"), "scores.all.miou: expected a number"),
        (lambda d: d["all"].update(miou=1.5), r"scores.all.miou: 1.5 is not a number in \[0, 1\]"),
        (lambda d: d["all"]["per_class"].update(car=-0.1), "scores.all.per_class.car"),
        (lambda d: d["all"].update(voxels=-1), "scores.all.voxels: expected a whole number"),
        (lambda d: d.update({"25m": [1]}), "scores.25m: expected an object"),
        (lambda d: d["ray_iou"].pop("ray_iou"), "scores.ray_iou.ray_iou: missing"),
        (lambda d: d["ray_iou"].update({"ray_iou@far": 0.1}), "not a distance threshold"),
        (lambda d: d.update(version=7), "scores.version: unknown version"),
    ],
)
def test_a_malformed_score_names_its_field(edit, field: str) -> None:  # type: ignore[no-untyped-def]
    doc = _scores().to_json()
    edit(doc)
    with pytest.raises(FieldError, match=field):
        Scores.from_json(doc)


def test_nan_stays_undefined_not_refused() -> None:
    doc = Scores(math.nan, math.nan, {}, 0).to_json()
    back = Scores.from_json(json.loads(json.dumps(doc)))
    assert math.isnan(back.miou) and math.isnan(back.geometry_iou)


# Every table of trained runs (the efficiency table measures models, it scores none).
COMMITTED = sorted(
    p for p in (ROOT / "docs" / "results").rglob("results.json")
    if "runs" in json.loads(p.read_text())
)  # fmt: skip


def test_committed_tables_exist() -> None:
    assert len(COMMITTED) >= 5, COMMITTED


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_committed_table_reads_as_scores(path: Path) -> None:
    results = load_results(path)  # checks every run's scores through Scores.from_json
    read = 0
    for i, run in enumerate(results["runs"]):
        outcomes = outcomes_from_json(run.get("evals") or {}, f"runs[{i}].evals")
        for outcome in outcomes.values():
            if isinstance(outcome, Scores):
                assert 0 <= outcome.miou <= 1 and outcome.voxels > 0
                read += 1
    baseline = results.get("baseline")
    if baseline and "error" not in baseline:
        assert Scores.from_json(baseline).voxels > 0
    assert read > 0


def test_no_module_outside_evaluation_indexes_a_score_dict() -> None:
    pattern = re.compile(r"""\[["'](miou|geometry_iou)["']\]""")
    package = ROOT / "python" / "coocc"
    offenders = [
        f"{p.relative_to(package)}:{n}"
        for p in package.rglob("*.py")
        if "evaluation" not in p.relative_to(package).parts
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not offenders, offenders


def _current_tables() -> list[Path]:
    """The committed tables the report writes now (docs/results/{experiments,testbed}/TABLE/;
    experiments-v1/ and the probes are records of earlier tables and report layouts)."""
    return [
        p for p in COMMITTED
        if p.parent.name in TABLES
        and p.parent.parent.name in ("experiments", "benchmarks", "testbed")
    ]  # fmt: skip


@pytest.mark.parametrize("path", _current_tables(), ids=lambda p: str(p.relative_to(ROOT)))
def test_a_committed_table_renders_again_from_its_scores(path: Path) -> None:
    """The report is a function of the typed scores: the committed table.md comes back
    byte for byte from its results.json."""
    d = load_results(path)
    x = Experiment(
        base=d["base"], data=Path(d["data"]), out=path.parent, runs=path.parent,
        seeds=len(d["seeds"]), budget_steps=d["budget_steps"],
        budget_minutes=d["budget_minutes"], sets=tuple(d["sets"]),
        data_miscalib=None if d["data_miscalib"] is None else Path(d["data_miscalib"]),
        val_split=d["val_split"], target_mde=d.get("target_mde"),
        max_seeds=d.get("max_seeds", 20),
    )  # fmt: skip
    records = [
        RunRecord(r["row"], r["seed"], r["run"], r["config"], r["train"],
                  outcomes_from_json(r["evals"] or {}, "evals"), r["diagnosis"], r["error"])
        for r in d["runs"]
    ]  # fmt: skip
    stored = d["baseline"]
    baseline: Baseline = (
        None if stored is None
        else BaselineFailure(stored["error"]) if "error" in stored
        else Scores.from_json(stored)
    )  # fmt: skip
    # A table re-renders on the rows it ran (a row declared since is not in its file).
    table = TABLES[d["table"]]
    ran = {r.row for r in records}
    if ran != {row.label for row in table.rows}:
        table = table.only(tuple(ran))
    report = Report(x, table, records, baseline, d["command"])
    assert report.markdown() == (path.parent / "table.md").read_text()


def test_every_layout_and_plot_a_table_can_declare_has_a_renderer() -> None:
    from coocc.experiments.tables import Layout, Plot

    x = Experiment(base="tiny-synth", data=ROOT, out=ROOT, runs=ROOT)
    report = Report(x, TABLES["modalities"], [], None, "coocc experiment modalities")
    assert set(report._layouts()) == set(Layout)
    assert set(report._plotters()) == set(Plot)
    names = [name for name, _ in report._plotters().values()]
    assert len(set(names)) == len(names)  # one file a figure
