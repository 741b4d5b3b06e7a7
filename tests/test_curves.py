"""Learning curves: the trainer's validation scores read back, the plateau and the step
that reaches it by hand, the curves table's rows scored during training."""

import json
from pathlib import Path

import pytest

from coocc.evaluation import Scores
from coocc.experiments.report import Report, curve_plateau
from coocc.experiments.runner import (
    Experiment,
    RunRecord,
    learning_curve,
    learning_curve_points,
)
from coocc.experiments.tables import TABLES


def test_the_plateau_and_the_step_that_reaches_it_by_hand() -> None:
    # Last three: 10.0, 10.2, 10.4 → plateau 10.2; 9.8 at step 30 is 0.4 below: the
    # curve stays within 0.3 from step 40 on.
    curve = {10: 5.0, 20: 8.0, 30: 9.8, 40: 10.0, 50: 10.2, 60: 10.4}
    plateau, reached = curve_plateau(curve)
    assert plateau == pytest.approx(10.2) and reached == 40
    rising = {10: 5.0, 20: 6.0, 30: 7.0}  # mean 6.0; the last point is 1.0 above it
    assert curve_plateau(rising) == (pytest.approx(6.0), None)
    assert curve_plateau({10: 1.0, 20: 2.0}) == (None, None)


def test_the_trainers_validation_scores_become_the_curve(tmp_path: Path) -> None:
    lines = [
        {"step": 1, "loss": 3.0},
        {"step": 10, "epoch": 1, "eval": Scores(0.05, 0.5, {}, 8).to_json()},
        {"step": 20, "epoch": 2, "eval": Scores(0.07, 0.6, {}, 8).to_json()},
        {"step": 10, "epoch": 1, "eval": Scores(0.06, 0.5, {}, 8).to_json()},  # a resume
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    record = RunRecord("fused", 0, train={"curve": learning_curve(tmp_path)})
    points = [(s, x.miou, x.geometry_iou) for s, x in learning_curve_points(record)]
    assert points == [(10, 0.06, 0.5), (20, 0.07, 0.6)]


def test_the_curves_table_scores_during_training_and_the_others_do_not(tmp_path: Path) -> None:
    x = Experiment(base="tiny-synth", data=tmp_path, out=tmp_path, runs=tmp_path, seeds=2)
    curves, modalities = TABLES["curves"], TABLES["modalities"]
    assert [r.label for r in curves.rows] == [r.label for r in modalities.rows]
    for with_curve, plain in zip(curves.rows, modalities.rows, strict=True):
        assert x.config(with_curve, 0).train.eval_every == 1
        assert x.config(plain, 0).train.eval_every == 0

    def record(row: str, seed: int, values: list[float]) -> RunRecord:
        curve = [{"step": 10 * (i + 1), "eval": Scores(v / 100, 0.5, {}, 1).to_json()}
                 for i, v in enumerate(values)]  # fmt: skip
        final = Scores(values[-1] / 100, 0.5, {}, 1)
        return RunRecord(row, seed, train={"steps": 10 * len(values), "curve": curve},
                         evals={"clean": final})  # fmt: skip

    fused = curves.rows[-1].label
    records = [
        record(fused, 0, [4.0, 7.0, 9.6, 10.0, 10.2]),
        record(fused, 1, [6.0, 9.0, 10.0, 10.0, 10.2]),
    ]  # mean 5, 8, 9.8, 10, 10.2: plateau 10.0, within 0.3 from step 30 on
    report = Report(x, curves, records, None, "coocc experiment curves")
    text = report.markdown()
    assert f"| {fused} | 10.0 | 30 | 5.0 | 8.0 | 9.8 | 10.0 | 10.2 |" in text
    assert "| camera-only | — | not reached |" in text
    png = report.plots()["curves.png"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
