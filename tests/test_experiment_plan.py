"""``coocc experiment --plan``: each row × seed's state read from a run store laid out by
hand (finished and scored, trained but unscored, checkpointed, absent), the training time
at the store's median rate, and nothing trained or written."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner
from rich.console import Console

from coocc.cli import main
from coocc.evaluation import Scores
from coocc.evaluation.scores import outcomes_to_json
from coocc.experiments.runner import Experiment, TableRunner, run_digest
from coocc.experiments.tables import TABLES


def _store(tmp_path: Path) -> tuple[Experiment, list[str]]:
    """The components table's first three rows at seed 0 laid out as done, trained and
    checkpointed (the first two trained in 100 and 300 s); every other run absent."""
    data = tmp_path / "data"
    data.mkdir()
    x = Experiment(base="tiny-synth", data=data, out=tmp_path / "out", runs=tmp_path / "runs",
                   seeds=2)  # fmt: skip
    table = TABLES["components"]
    digests = []
    for row, state, seconds in zip(table.rows, ("done", "score", "resume"), (100, 300, 900),
                                   strict=False):  # fmt: skip
        run = x.runs / run_digest(x.config(row, 0), data)
        run.mkdir(parents=True)
        digests.append(run.name)
        if state == "resume":
            (run / "last.pt").write_bytes(b"a checkpoint")
            continue
        (run / "train.json").write_text(json.dumps({"steps": 10, "seconds": seconds}))
        if state == "done":
            evals = {c.name: Scores(0.1, 0.5, {}, 1) for c in table.conditions}
            (run / f"evals-{x.eval_key}.json").write_text(json.dumps(outcomes_to_json(evals)))
            (run / f"diagnosis-{x.eval_key}.json").write_text(json.dumps({"observed": {}}))
    # A finished run of another table in the same store: not the table's own, not counted.
    other = x.runs / "0123456789abcdef"
    other.mkdir()
    (other / "train.json").write_text(json.dumps({"steps": 10, "seconds": 5000}))
    return x, digests


def test_the_plan_reads_each_runs_state_from_the_store(tmp_path: Path) -> None:
    x, digests = _store(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    plan = TableRunner(x, TABLES["components"], Console(quiet=True)).plan()
    rows = [r.label for r in TABLES["components"].rows]
    assert [(r.row, r.seed) for r in plan.runs] == [(label, s) for s in (0, 1) for label in rows]
    states = [r.state for r in plan.runs]
    assert states[:3] == ["done", "score", "resume"] and set(states[3:]) == {"train"}
    assert [r.run for r in plan.runs[:3]] == digests
    assert plan.runs[1].scorings == 2  # the components table scores clean, then diagnoses
    # The table's own two finished runs (the resumed one has no train.json): 100 and 300.
    assert sorted(plan.measured) == [100, 300] and plan.per_run() == (100, 200)
    assert plan.to_train == 1 + 7  # one resume, seven to train
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_the_plan_command_prints_and_trains_nothing(tmp_path: Path) -> None:
    x, _ = _store(tmp_path)
    args = ["experiment", "components", "--config", "tiny-synth", "--data", str(x.data),
            "--runs", str(x.runs), "--out", str(x.out), "--seeds", "2", "--plan"]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "10 runs: 1 done, 1 score, 1 resume, 7 train" in result.output
    assert (
        "training ≈ 0:13:20–0:26:40 for 8 run(s), at the fastest / the median of 2 finished "
        "run(s) (0:01:40 / 0:03:20 a run)" in " ".join(result.output.split())
    )
    assert not x.out.exists()
    for bad, flag in ((["--report-only"], "--plan / --report-only"), ([], "--plan")):
        table = "efficiency" if not bad else "components"
        result = CliRunner().invoke(main, [*args[:1], table, *args[2:], *bad])
        assert result.exit_code == 2 and flag in result.output, result.output
