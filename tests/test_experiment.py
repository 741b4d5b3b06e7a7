"""`coocc experiment`: a tiny 2-row, 2-seed, 2-step table end to end — every run trained
and scored, mean ± std in the table, a second invocation skipping finished runs, a run
interrupted after its checkpoint resumed, a broken row reported without losing the
others — and the report's statistics."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from rich.console import Console
from torch import nn

from coocc.cli import main
from coocc.config import dump_config, load_config
from coocc.evaluation import CLEAN, Scores, ablated
from coocc.experiments import TABLE_NAMES
from coocc.experiments.diagnose import block_rms
from coocc.experiments.efficiency import efficiency_markdown, run_efficiency
from coocc.experiments.report import Report, Stat
from coocc.experiments.runner import (
    KEYS_ADDED_WITH_NEUTRAL_DEFAULTS,
    Experiment,
    RunRecord,
    TableRunner,
    learning_curve_points,
    reuse_results,
    run_digest,
)
from coocc.experiments.tables import TABLES, Row, Table
from coocc.training.run_dir import RunDirLock
from tests.test_output_paths import one_line_error
from tests.test_training import FAST, write_tiny_nuscenes

ROWS = (Row("camera-only", ("lidar.enabled=false",)), Row("fused"))
TINY = Table("tiny", "A tiny table", ROWS, (CLEAN, ablated("lidar")), compare="fused")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_nuscenes(tmp_path_factory.mktemp("synth"))


def _experiment(data: Path, out: Path, seeds: int = 2) -> Experiment:
    return Experiment(
        base="tiny-synth", data=data, out=out, runs=out / "runs", seeds=seeds, budget_steps=2,
        sets=tuple(FAST),
    )  # fmt: skip


def _run(x: Experiment, table: Table) -> tuple[list[RunRecord], str, Report]:
    console = Console(record=True, width=200)
    records, baseline = TableRunner(x, table, console).run()
    report = Report(x, table, records, baseline, "coocc experiment tiny")
    report.write(x.out)
    return records, console.export_text(), report


def test_a_tiny_table_trains_scores_resumes_and_reports(data: Path, tmp_path: Path) -> None:
    x = _experiment(data, tmp_path / "out")
    records, log, report = _run(x, TINY)
    assert [(r.row, r.seed) for r in records] == [
        ("camera-only", 0), ("fused", 0), ("camera-only", 1), ("fused", 1),
    ]  # fmt: skip
    assert all(r.error is None for r in records), [r.error for r in records]
    assert len({r.run for r in records}) == 4  # four models: two rows × two seeds
    for r in records:
        assert r.train is not None and r.train["steps"] == 2 and not r.train["resumed"]
        assert r.config is not None and r.config["train"]["seed"] == r.seed
        assert r.config["train"]["max_steps"] == 2
        assert set(r.train["loss_terms"]) >= {"loss", "loss_ce", "loss_lovasz"}
        expected = {"clean"} | ({"ablate:lidar"} if r.row == "fused" else set())
        assert set(r.evals) == expected  # the camera-only model is not scored without LiDAR
        clean = r.scores("clean")
        assert clean is not None and 0 <= clean.miou <= 1
    assert "ETA" in log and "[4/4] tiny · fused · seed 1: train" in log

    saved = json.loads((x.out / "results.json").read_text())
    assert [r["run"] for r in saved["runs"]] == [r.run for r in records]
    assert Scores.from_json(saved["runs"][1]["evals"]["clean"]) == records[1].evals["clean"]
    assert saved["baseline"]["all"]["voxels"] > 0
    table = (x.out / "table.md").read_text()
    for r in ROWS:
        stat = report.stat(r.label)
        assert stat.n == 2
        assert f"| {r.label} | {stat} |" in table and " ± " in str(stat)
    assert "| trivial baseline |" in table and "## Every seed" in table
    first = records[0].scores("clean")
    assert first is not None
    miou = 100 * first.miou
    assert f"{miou:.2f} /" in table  # seed 0's own value
    assert "Errors" not in table
    assert (x.out / "miou.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # A second invocation trains and scores nothing.
    stamps = {r.run: (x.runs / str(r.run) / "last.pt").stat().st_mtime_ns for r in records}
    again, log, _ = _run(x, TINY)
    assert [a.as_json() for a in again] == [r.as_json() for r in records]
    assert log.count(": done (") == 4 and "train →" not in log
    assert stamps == {r.run: (x.runs / str(r.run) / "last.pt").stat().st_mtime_ns for r in records}

    # A report from the store alone, while another experiment holds it.
    holder = RunDirLock(x.runs)
    try:
        collected, baseline = TableRunner(x, TINY, Console(quiet=True)).collect()
    finally:
        holder.release()
    assert [c.as_json() for c in collected] == [r.as_json() for r in records]
    assert baseline == Scores.from_json(saved["baseline"])

    # Another table's failure on a shared model is not this table's error.
    (x.runs / str(records[0].run) / "error.txt").write_text("beams=16: out of memory\n")
    again, _, _ = _run(x, TINY)
    assert again[0].error is None

    # A run killed after its checkpoint (no train.json, no evals) continues from last.pt.
    cut = x.runs / str(records[1].run)
    (cut / "train.json").unlink()
    (cut / f"evals-{x.eval_key}.json").unlink()
    resumed, log, _ = _run(x, TINY)
    assert log.count("train →") == 1 and log.count(": done (") == 3
    assert resumed[1].train is not None and resumed[1].train["resumed"]
    assert resumed[1].train["steps"] == 2
    assert resumed[1].evals["clean"] == records[1].evals["clean"]  # the same model


def test_a_broken_row_reports_its_error_without_losing_the_others(
    data: Path, tmp_path: Path
) -> None:
    table = Table(
        "broken",
        "Some rows fail",
        (
            Row("good", ("lidar.enabled=false",)),
            Row("bad key", ("fusion.k=0",)),  # refused by the config
            Row("bad data", ("grid.num_classes=5",)),  # fails when training opens the data
            Row("no miscalibrated data", (), "miscalib"),
        ),
    )
    x = _experiment(data, tmp_path / "out", seeds=1)
    records, _, report = _run(x, table)
    by_row = {r.row: r for r in records}
    good = by_row["good"].scores("clean")
    assert by_row["good"].error is None and good is not None and good.voxels > 0
    assert by_row["bad key"].error is not None and "fusion.k" in by_row["bad key"].error
    assert by_row["bad data"].error is not None and "num_classes" in by_row["bad data"].error
    err = by_row["no miscalibrated data"].error
    assert err is not None and "--data-miscalib" in err
    assert "\n" not in by_row["bad data"].error  # one line; the traceback is in error.log
    assert (x.runs / str(by_row["bad data"].run) / "error.log").is_file()
    md = (x.out / "table.md").read_text()
    assert "## Errors" in md and f"- bad data · seed 0: {by_row['bad data'].error}" in md
    assert f"| good | {report.stat('good')} |" in md


def test_a_fresh_store_reuses_committed_results_without_training(
    data: Path, tmp_path: Path
) -> None:
    x = _experiment(data, tmp_path / "first", seeds=1)
    records, _, _ = _run(x, TINY)
    committed = x.out / "results.json"
    fresh = dataclasses.replace(x, out=tmp_path / "second", runs=tmp_path / "second" / "runs")
    console = Console(record=True, width=200)
    again, _ = TableRunner(fresh, TINY, console, reuse=(committed,)).run()
    log = console.export_text()
    assert f"reused 2 finished run(s) from {committed}" in log and "train →" not in log
    assert [(a.run, a.evals) for a in again] == [(r.run, r.evals) for r in records]
    assert all(a.train is not None and a.train["reused_from"] == str(committed) for a in again)
    assert not any((fresh.runs / str(a.run) / "last.pt").exists() for a in again)
    assert reuse_results(committed, fresh) == 0  # what the store holds is never overwritten

    # A condition the reused runs were never scored under needs their model: a clear error.
    wider = Table("wider", "One more condition", ROWS, (CLEAN, ablated("images")))
    scored, _ = TableRunner(fresh, wider, Console(quiet=True)).run()
    assert all(s.error is not None and "reused from" in s.error for s in scored)
    assert all(s.evals["clean"] == r.evals["clean"] for s, r in zip(scored, records, strict=True))

    # A second file adds the conditions it scored to the folders reused from the first.
    saved = json.loads(committed.read_text())
    for run in saved["runs"]:
        run["evals"]["ablate:images"] = run["evals"]["clean"]
        run["evals"]["clean"] = {
            "all": {"miou": 0.5, "geometry_iou": 0.5}
        }  # the first file's stand
    wider_results = tmp_path / "wider.json"
    wider_results.write_text(json.dumps(saved))
    assert reuse_results(wider_results, fresh) == 2
    assert reuse_results(wider_results, fresh) == 0
    scored, _ = TableRunner(fresh, wider, Console(quiet=True)).run()
    assert [s.error for s in scored] == [None, None]
    assert all(s.evals["clean"] == r.evals["clean"] for s, r in zip(scored, records, strict=True))
    assert (x.runs / str(records[0].run) / "last.pt").is_file()  # trained there: kept
    assert reuse_results(wider_results, x) == 0

    # Scores on another evaluation set are not this one's.
    elsewhere = dataclasses.replace(x, runs=tmp_path / "third", val_split="train")
    assert reuse_results(committed, elsewhere) == 0
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    with pytest.raises(ValueError, match=r"bad\.json: not a table.s results\.json"):
        reuse_results(bad, fresh)
    args = ["experiment", "modalities", "--data", str(data), "--out", str(tmp_path / "cli")]
    refused = CliRunner().invoke(main, [*args, "--reuse", str(bad)])
    assert "not a table's results.json" in one_line_error(refused)


def test_the_calibration_tables_plot_curves_and_robustness_its_sensors(tmp_path: Path) -> None:
    x = Experiment(base="tiny-synth", data=tmp_path, out=tmp_path, runs=tmp_path, seeds=2)
    for name, expected in (
        ("robustness", {"calibration.png", "sensors.png"}),
        ("miscalib-training", {"calibration.png"}),  # no sensor degradations in it
    ):
        table = TABLES[name]
        records = [
            RunRecord(row.label, seed, evals={
                c.name: Scores(0.1 + 0.01 * seed, 0.8, {}, 1) for c in table.conditions
            })
            for seed in range(2) for row in table.rows
        ]  # fmt: skip
        plots = Report(x, table, records, None, f"coocc experiment {name}").plots()
        assert set(plots) == expected
        assert all(png[:8] == b"\x89PNG\r\n\x1a\n" for png in plots.values())


def test_the_command_runs_a_table_and_refuses_two_budgets(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "mod"
    sets = [a for item in FAST for a in ("--set", item)]
    base = ["experiment", "modalities", "--data", str(data), "--out", str(out), *sets]
    both = CliRunner().invoke(main, [*base, "--budget-steps", "1", "--budget-minutes", "1"])
    assert both.exit_code == 2 and "give one budget, not both" in both.output
    bad = CliRunner().invoke(main, [*base, "--set", "fusion.k=0"])
    assert bad.exit_code == 1 and "fusion.k" in bad.output and "Traceback" not in bad.output
    # The oracle camera reads per-pixel classes, which only nusc-sim data has: every other row.
    rgb = [r.label for r in TABLES["modalities"].rows if "camera.input=oracle" not in r.overrides]
    rows = [a for label in rgb for a in ("--row", label)]
    result = CliRunner().invoke(main, [*base, "--seeds", "1", "--budget-steps", "1", *rows])
    assert result.exit_code == 0, result.output
    saved = json.loads((out / "results.json").read_text())
    assert saved["command"].startswith("coocc experiment modalities --config tiny-synth")
    assert {r["row"] for r in saved["runs"]} == set(rgb) and len(rgb) == 4
    fused = next(r for r in saved["runs"] if r["row"] == "fused (GSFusion)")
    assert set(fused["evals"]) == {"clean", "ablate:images", "ablate:cameras", "ablate:lidar"}
    for run in saved["runs"]:
        for part in ("with_return", "without_return"):
            seen = run["diagnosis"]["observed"][part]
            assert seen["voxels"] > 0 and 0 <= seen["class"] <= seen["occupied"] <= 1
    diag = fused["diagnosis"]["fusion"]
    assert 0 < diag["camera_nonempty"] <= 1 and 0 < diag["lidar_nonempty"] <= 1
    assert set(diag["input_share"]) == {"camera", "lidar", "gated lidar"}
    assert math.isclose(sum(diag["input_share"].values()), 1.0, rel_tol=1e-6)
    assert len(diag["neighbours"]) == 3 and math.isclose(sum(diag["neighbours"]), 1.0, rel_tol=1e-6)
    assert 0 <= diag["omega_zero"] <= 1
    assert all("fusion" not in r["diagnosis"] for r in saved["runs"] if r is not fused)
    assert "## What the models do with what they see" in (out / "table.md").read_text()
    assert (out / "per_class.png").is_file() and (out / "table.md").is_file()


def test_rows_with_one_configuration_share_one_model(data: Path) -> None:
    x = _experiment(data, Path("unused"))
    fused = x.config(TABLES["modalities"].rows[3], 0)
    last = x.config(TABLES["components"].rows[3], 0)
    assert run_digest(fused, data) == run_digest(last, data)
    assert run_digest(x.config(Row("a", ("fusion.k=3",)), 0), data) != run_digest(fused, data)
    assert run_digest(x.config(Row("a"), 1), data) != run_digest(fused, data)


def test_an_option_added_at_its_default_keeps_the_stored_models(tmp_path: Path) -> None:
    cfg = load_config("tiny-synth")
    text = dump_config(cfg)
    assert json.dumps(json.loads(text), indent=2) == text  # the key's text is the dump's
    before = json.loads(text)
    for key in KEYS_ADDED_WITH_NEUTRAL_DEFAULTS:
        key.remove_from(before)  # a configuration from before the option existed
    old_key = json.dumps(before, indent=2) + "\n" + os.path.realpath(tmp_path)
    assert run_digest(cfg, tmp_path) == hashlib.sha256(old_key.encode()).hexdigest()[:16]
    changed = load_config("tiny-synth", ["data.train_mask=lidar"])
    assert run_digest(changed, tmp_path) != run_digest(cfg, tmp_path)


def test_each_inputs_share_is_its_part_of_the_first_layer() -> None:
    torch.manual_seed(0)
    conv = nn.Conv3d(7, 5, 3, padding=1, bias=False)
    parts = [torch.randn(2, 3, 4, 5, 6), torch.randn(2, 4, 4, 5, 6) * 3]
    rms = block_rms(conv, parts)
    # The layer is linear: the blocks' outputs add up to the output on the concatenation.
    alone = [
        F.conv3d(p, conv.weight[:, a:b].detach(), padding=1)
        for p, (a, b) in zip(parts, [(0, 3), (3, 7)], strict=True)
    ]
    torch.testing.assert_close(alone[0] + alone[1], conv(torch.cat(parts, 1)).detach())
    for got, y in zip(rms, alone, strict=True):
        assert math.isclose(got, float(y.pow(2).mean().sqrt()), rel_tol=1e-5)
    assert rms[1] > rms[0]  # three times the input, about three times the output


def test_a_halved_key_follows_the_base_config(data: Path) -> None:
    x = _experiment(data, Path("unused"))  # FAST: render.n_samples=8
    row = TABLES["fusion"].rows[0]
    assert row.label == "k=1, n_s/2"
    cfg = x.config(row, 0)
    assert (cfg.render.n_samples, cfg.fusion.k) == (4, 1)
    demo = Experiment(base="configs/demo.toml", data=data, out=Path("o"), runs=Path("r"))
    halved, explicit = (
        demo.config(row, 0),
        demo.config(Row("n", ("fusion.k=1", "render.n_samples=8")), 0),
    )
    assert run_digest(halved, data) == run_digest(explicit, data)  # the demo's 16 → 8


def test_stat() -> None:
    a = Stat((10.0, 11.0, 12.0))
    assert (a.mean, a.std, str(a)) == (11.0, 1.0, "11.0 ± 1.0")
    assert str(Stat(())) == "—" and math.isnan(Stat((1.0,)).std) and str(Stat((1.0,))) == "1.0"
    assert str(Stat((1.0, 2.0), expected=3)) == "1.5 ± 0.7 (n=2)"


def test_every_table_is_declared() -> None:
    assert (*TABLES, "efficiency") == TABLE_NAMES
    for t in TABLES.values():
        labels = [r.label for r in t.rows]
        assert len(set(labels)) == len(labels), t.name
        assert t.compare in (None, "previous", *labels), t.name
        assert set(t.paper) <= set(labels), t.name


def test_efficiency_measures_a_forward(data: Path) -> None:
    model = ("tiny-synth", tuple(FAST))
    rows = run_efficiency([model, model], data, "val", "cpu", Console(quiet=True))
    row = rows[0]
    assert row["device"] == "cpu" and row["precision"] == "fp32"
    assert row["seconds"] > 0 and row["parameters_m"] > 0
    weights_gb = row["parameters_m"] * 4e-3  # fp32
    for r in rows:  # the weights count, in the second row as in the first
        assert r["peak_gb"] >= 0.9 * weights_gb, (r["peak_gb"], weights_gb)
    md = efficiency_markdown(rows, "coocc experiment efficiency")
    assert "**Measured on CPU**" in md and "| tiny-synth | resnet18 | 48×80 |" in md


def test_a_subset_of_rows_keeps_their_order_and_refuses_unknown_labels() -> None:
    fusion = TABLES["fusion"]
    sub = fusion.only(("weighted", "k=1, n_s"))
    assert [r.label for r in sub.rows] == ["k=1, n_s", "weighted"]  # the table's order
    assert sub.compare is None  # its reference row "k=2, n_s" is not among them
    assert fusion.only(("k=2, n_s", "weighted")).compare == "k=2, n_s"
    with pytest.raises(ValueError, match=r"no row 'k=9' in fusion; its rows: \['k=1, n_s/2'"):
        fusion.only(("k=9",))
    result = CliRunner().invoke(
        main, ["experiment", "fusion", "--data", ".", "--out", "unused", "--row", "k=9"]
    )
    assert result.exit_code == 2 and "--row: no row 'k=9' in fusion" in result.output


def test_a_target_mde_trains_more_seeds_of_the_headline_rows(data: Path, tmp_path: Path) -> None:
    table = dataclasses.replace(TINY, headline=(("fused", "camera-only"),))
    x = dataclasses.replace(
        _experiment(data, tmp_path / "out"), target_mde=1e-6, max_seeds=3
    )  # no spread of two seeds meets it: a third seed, then the cap
    records, log, _ = _run(x, table)
    assert sorted((r.row, r.seed) for r in records) == [
        (row, s) for row in ("camera-only", "fused") for s in range(3)
    ]
    assert "headline comparisons above MDE 1e-06: seeds 2–2 of 2 row(s)" in log
    text = (x.out / "table.md").read_text()
    assert "seeds 2–2 added to their rows" in text and "| seed 2: mIoU / IoU |" in text
    collected, _ = TableRunner(x, table, Console(quiet=True)).collect()
    assert [r.as_json() for r in collected] == [r.as_json() for r in records]
    saved = json.loads((x.out / "results.json").read_text())
    assert (saved["seeds"], saved["added_seeds"], saved["target_mde"]) == ([0, 1], [2], 1e-6)


def test_a_row_with_a_learning_curve_keeps_its_validation_scores(
    data: Path, tmp_path: Path
) -> None:
    table = Table("curve", "A curve", (Row("fused", ("train.eval_every=1",)),))
    x = _experiment(data, tmp_path / "out", seeds=1)
    (record,), _, _ = _run(x, table)
    assert record.error is None and record.train is not None
    step, last = learning_curve_points(record)[-1]
    assert step == 2  # the trainer's final evaluation, on the val split
    clean = record.scores("clean")
    assert clean is not None and last.miou == pytest.approx(clean.miou)


def _fusion_diagnosis(omega_mean: float) -> dict[str, object]:
    observed = {"voxels": 100, "occupied": 0.5, "class": 0.25}
    return {
        "observed": {"with_return": observed, "without_return": observed},
        "fusion": {"camera_nonempty": 0.5, "lidar_nonempty": 0.05,
                   "input_share": {"camera": 0.3, "lidar": 0.7}, "neighbours": [0.1, 0.2, 0.7],
                   "omega_zero": 0.7, "omega_mean": omega_mean, "omega_p90": 0.3},
    }  # fmt: skip


def test_the_diagnosis_is_reported_per_run_and_a_reused_run_without_model_is_not_pending(
    data: Path, tmp_path: Path
) -> None:
    table = TABLES["components"]
    x = _experiment(data, tmp_path)
    # Two seeds of one row whose gates differ: a mean over seeds would show neither.
    records = [
        RunRecord("+ GSFusion", 0, evals={"clean": Scores(0.0239, 0.45, {}, 1)},
                  diagnosis=_fusion_diagnosis(0.04)),
        RunRecord("+ GSFusion", 1, evals={"clean": Scores(0.0565, 0.61, {}, 1)},
                  diagnosis=_fusion_diagnosis(0.09)),
        RunRecord("base (concat)", 0, evals={"clean": Scores(0.0563, 0.58, {}, 1)}),
    ]  # fmt: skip
    text = Report(x, table, records, None, "coocc experiment components").markdown()
    lines = text.splitlines()
    gated = [line for line in lines if line.startswith("| + GSFusion · ")]
    for seed0, seed1 in (("2.39", "5.65"), ("0.040", "0.090")):  # mIoU, then ω mean
        assert any(seed0 in line for line in gated) and any(seed1 in line for line in gated)
    assert "Not diagnosed (no model kept, e.g. scores reused): base (concat) · 0." in lines

    # A run whose scores were reused without its model: done, not a diagnosis to make.
    runner = TableRunner(x, table, Console(quiet=True))
    row = table.rows[0]
    run_dir = x.runs / run_digest(x.config(row, 0), x.train_data(row))
    run_dir.mkdir(parents=True)
    (run_dir / "train.json").write_text(json.dumps({"steps": 2, "reused_from": "r.json"}))
    assert not runner._wants_diagnosis(run_dir)
    (run_dir / "last.pt").write_bytes(b"")  # its model kept: the diagnosis is wanted
    assert runner._wants_diagnosis(run_dir)
