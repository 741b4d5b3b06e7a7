"""The light decoder's refinement gate as a test-time setting: ``refinement_gate`` sets it
on a model and restores it, a ``gate=T`` condition scores a model as if it had been built
with ``decoder.refine_threshold=T``, a model without the gate refuses one, and the gate
table's report (cells, paired Δ, the chosen gate) by hand."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from benchmarks.batches import random_batch

from coocc.config import CoOccConfig, load_config
from coocc.data.batch import Batch
from coocc.data.build import open_dataset
from coocc.evaluation import CLEAN, PerturbationError, Scores, gated, score_model
from coocc.evaluation.scores import NotApplicable
from coocc.experiments.report import Report
from coocc.experiments.runner import Experiment, RunRecord
from coocc.experiments.tables import GATES, TABLES
from coocc.models.coocc import CoOcc
from coocc.models.decoder import refinement_gate
from tests.test_output_paths import write_dataset
from tests.test_training import FAST


def _cfg(*extra: str) -> CoOccConfig:
    return load_config("tiny-synth", [*FAST, *extra])


def _model(cfg: CoOccConfig, like: CoOcc | None = None) -> CoOcc:
    """An untrained model whose coarse head leans to free (occupancy ~0.1–0.4, so the
    gate decides which voxels are refined) and whose refinement leans to class 1 (so a
    refined voxel is predicted occupied), or ``like``'s weights."""
    torch.manual_seed(0)
    model = CoOcc(cfg).eval()
    if like is not None:
        model.load_state_dict(like.state_dict())
    elif cfg.decoder.refine:
        with torch.no_grad():
            model.decoder.coarse_head.bias[0] += 4.0
            model.decoder.refine[-1].bias[1] += 8.0
    return model


@pytest.fixture(scope="module")
def batch() -> Batch:
    return random_batch(_cfg(), 1, (48, 80), n_points=600, seed=3)


def test_the_gate_is_set_inside_the_block_and_restored(batch: Batch) -> None:
    model = _model(_cfg())
    low = _model(_cfg("decoder.refine_threshold=0.05"), like=model)
    with torch.no_grad():
        own = model(batch).logits
        with refinement_gate(model, 0.05):
            assert model.decoder.refine_threshold == 0.05
            gated_logits = model(batch).logits
        assert model.decoder.refine_threshold == 0.5
        again = model(batch).logits
        built_low = low(batch).logits
    assert torch.equal(gated_logits, built_low)  # the gate is all that differs
    assert torch.equal(again, own)
    assert not torch.equal(gated_logits, own)  # more coarse voxels refined at 0.05


def test_the_gate_is_restored_when_the_block_raises(batch: Batch) -> None:
    model = _model(_cfg())
    with pytest.raises(RuntimeError, match="inside"), refinement_gate(model, 0.2):
        raise RuntimeError("inside")
    assert model.decoder.refine_threshold == 0.5


def test_a_model_without_a_gate_refuses_one() -> None:
    no_refine = _cfg("camera.enabled=false", "decoder.refine=false")
    with pytest.raises(PerturbationError, match=r"gate=0\.2: .*decoder\.refine=false"):
        gated(0.2).check(no_refine)
    model = _model(no_refine)
    with pytest.raises(ValueError, match="no refining light decoder"), refinement_gate(model, 0.2):
        pass
    gated(0.2).check(_cfg())  # the light decoder, refining: no error
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="argument 'threshold'"):
            gated(bad)


def test_scoring_under_a_gate_equals_the_model_built_with_it(tmp_path: Path) -> None:
    data = write_dataset(tmp_path)
    cfg, cfg_low = _cfg(), _cfg("decoder.refine_threshold=0.1")
    model = _model(cfg)
    low = _model(cfg_low, like=model)
    ds = open_dataset(data, "train", cfg, train=False)
    device = torch.device("cpu")
    under_gate = score_model(model, ds, cfg, device, gated(0.1))
    built = score_model(low, ds, cfg_low, device, CLEAN)
    assert under_gate.to_json() == built.to_json()
    assert score_model(model, ds, cfg, device, CLEAN).to_json() != built.to_json()
    assert model.decoder.refine_threshold == 0.5


CONFIG = {"camera": {"enabled": True}, "lidar": {"enabled": True},
          "decoder": {"refine_threshold": 0.5}}  # fmt: skip


def _scores(miou: float) -> Scores:
    return Scores(miou / 100, 0.5, {}, 1)


def test_the_gate_table_by_hand(tmp_path: Path) -> None:
    table = TABLES["gate"]
    assert [c.name for c in table.conditions] == ["clean", *(f"gate={g:g}" for g in GATES)]
    x = Experiment(base="tiny-synth", data=tmp_path, out=tmp_path, runs=tmp_path, seeds=2)
    for row in table.rows:  # the curves table's models: nothing trained twice
        assert x.config(row, 0).train.eval_every == 1
    labels = [r.label for r in table.rows]
    # mIoU per seed at own (0.5), 0.4, 0.3, 0.2, 0.1; every row the same but the first,
    # which peaks at 0.2: row means at 0.3 and 0.2 tie elsewhere, so the first decides.
    rows = {label: [[10, 11, 12, 12, 11], [12, 13, 14, 14, 13]] for label in labels}
    rows[labels[0]] = [[10, 11, 12, 13, 11], [12, 13, 14, 15, 13]]
    names = [c.name for c in table.conditions]
    records = [
        RunRecord(label, seed, config=CONFIG,
                  evals={n: _scores(v) for n, v in zip(names, values, strict=True)})
        for label, seeds in rows.items() for seed, values in enumerate(seeds)
    ]  # fmt: skip
    report = Report(x, table, records, None, "coocc experiment gate")
    text = report.markdown()
    best = (14 + 13 * (len(labels) - 1)) / len(labels)
    assert report.chosen_gate() == ("gate=0.2", pytest.approx(best))
    assert "**gate=0.2**" in text
    head = "| row | own gate (0.5) | gate=0.4 | gate=0.3 | gate=0.2 | gate=0.1 |"
    assert head in text
    cells = " | ".join(f"{m:.1f} ± 1.4" for m in (11, 12, 13, 14, 12))
    assert f"| {labels[0]} | {cells} |" in text
    # Δ from the own gate: +1, +2, +3, +1 in both seeds (a zero spread: no interval).
    assert "+3.0" in text.split("### Δ mIoU")[1]
    # A row whose model refuses the gate (n/a), and the choice then skips nothing else.
    records[0] = RunRecord(labels[0], 0, config=CONFIG,
                           evals={"clean": _scores(10), **{n: NotApplicable("no gate")
                                                          for n in names[1:]}})  # fmt: skip
    text = Report(x, table, records, None, "coocc experiment gate").markdown()
    assert f"| {labels[0]} | 11.0 ± 1.4 | n/a | n/a | n/a | n/a |" in text
    png = report.plots()["gate.png"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
