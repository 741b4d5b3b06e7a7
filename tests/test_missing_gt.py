"""A sample without ground truth (``occ_path: null``) is never scored as free space:
evaluating, training on or fitting the baseline to such a split is a one-line error naming
the sample, while predict and viz, which need no GT, still work (the GT they show is
all IGNORE)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.config import load_config
from coocc.data.build import open_dataset
from coocc.data.datasets import NuScenesOccupancy
from coocc.data.errors import DataFormatError
from coocc.evaluation import score_baseline, score_model
from coocc.labels import IGNORE
from tests.test_output_paths import (
    TOKEN,
    one_line_error,
    write_checkpoint,
    write_dataset,
    write_variant,
)
from tests.test_training import FAST

NO_GT = rf"index_nogt\.json: samples\[0\]\.occ_path: no ground truth for sample {TOKEN}"


def _drop_gt(doc: dict[str, Any]) -> None:
    doc["samples"][0]["occ_path"] = None


@pytest.fixture(scope="module")
def nogt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test dataset with ``index_nogt.json`` beside its ``index_train.json``: the same
    sample, without GT."""
    root = write_dataset(tmp_path_factory.mktemp("nogt"))
    write_variant(root, "nogt", _drop_gt)
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "last.pt")


def test_dataset_requires_gt_unless_told_otherwise(nogt: Path) -> None:
    index = nogt / "index_nogt.json"
    with pytest.raises(DataFormatError, match=NO_GT):
        NuScenesOccupancy(index, sweeps=1)
    ds = NuScenesOccupancy(index, sweeps=1, require_gt=False)
    assert (ds.occupancy(0) == IGNORE).all()  # unknown, not free
    occupancy = ds[0]["occupancy"].numpy()
    assert occupancy.shape == (200, 200, 16) and (occupancy == IGNORE).all()
    # The samples with GT keep it.
    with_gt = NuScenesOccupancy(nogt / "index_train.json", sweeps=1, require_gt=False)
    assert (with_gt.occupancy(0) != IGNORE).any() and (with_gt.occupancy(0) > 0).any()


def test_every_sample_without_gt_is_counted(nogt: Path) -> None:
    def three(doc: dict[str, Any]) -> None:
        s = doc["samples"][0]
        doc["samples"] = [
            {**s, "token": f"t{i}", "occ_path": s["occ_path"] if i == 0 else None} for i in range(3)
        ]

    index = write_variant(nogt, "partial", three)
    with pytest.raises(
        DataFormatError, match=r"samples\[1\]\.occ_path: no ground truth for sample t1 \(and 1 "
    ):
        NuScenesOccupancy(index)


def test_eval_of_a_split_without_gt_is_a_one_line_error(nogt: Path, checkpoint: Path) -> None:
    res = CliRunner().invoke(
        main,
        ["eval", "--ckpt", str(checkpoint), "--data", str(nogt), "--split", "nogt",
         "--device", "cpu"],
    )  # fmt: skip
    line = one_line_error(res)
    assert re.search(NO_GT, line), line
    assert "mIoU" not in res.output


def test_train_and_baseline_refuse_a_split_without_gt(nogt: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        main,
        ["train", "--data", str(nogt), "--train-split", "nogt", "--val-split", "", "--out",
         str(tmp_path / "run"), "--device", "cpu", "--no-progress",
         *[a for item in FAST for a in ("--set", item)]],
    )  # fmt: skip
    assert re.search(NO_GT, one_line_error(res))
    assert not (tmp_path / "run" / "last.pt").exists()
    cfg = load_config("tiny-synth", FAST)
    with pytest.raises(DataFormatError, match=NO_GT):
        score_baseline(nogt, "nogt", "train", cfg)
    with pytest.raises(DataFormatError, match=NO_GT):
        score_baseline(nogt, "train", "nogt", cfg)
    # A dataset opened for prediction cannot be scored by mistake.
    ds = open_dataset(nogt, "nogt", cfg, train=False, require_gt=False)
    with pytest.raises(ValueError, match="require_gt=False"):
        score_model(None, ds, cfg, None)  # type: ignore[arg-type]


def test_predict_and_viz_work_without_gt(nogt: Path, checkpoint: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    pred = tmp_path / "pred"
    res = runner.invoke(
        main,
        ["predict", "--ckpt", str(checkpoint), "--data", str(nogt), "--split", "nogt", "--out",
         str(pred), "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    dense = np.load(pred / "dense" / f"{TOKEN}.npy")
    assert dense.shape == (200, 200, 16) and dense.dtype == np.uint8
    assert (pred / "surroundocc" / f"{TOKEN}.npy").is_file()

    pics = tmp_path / "pics"
    res = runner.invoke(
        main, ["viz", "sample", "--data", str(nogt), "--split", "nogt", "--out", str(pics)]
    )
    assert res.exit_code == 0, res.output
    assert (pics / f"{TOKEN}.png").stat().st_size > 1000
    (pics / f"{TOKEN}.png").unlink()

    res = runner.invoke(
        main,
        ["viz", "prediction", "--ckpt", str(checkpoint), "--data", str(nogt), "--split", "nogt",
         "--out", str(pics), "--count", "1", "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert (pics / f"{TOKEN}.png").stat().st_size > 1000
