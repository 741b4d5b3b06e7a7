"""The README's numbers are reproducible: the synthetic generator writes the same bytes
from the same seed, and two trainings of the demo's model from one seed (the demo's
threads, data and recipe, a few steps) give bit-identical ``eval.json``."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_training import write_tiny_nuscenes

REPO = Path(__file__).parent.parent


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def _coocc(*args: str) -> None:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}  # the demo's thread count, not one
    subprocess.run([sys.executable, "-m", "coocc.cli", *args], check=True, env=env,
                   capture_output=True, cwd=REPO)  # fmt: skip


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_nuscenes(tmp_path_factory.mktemp("determinism"))


def test_the_generator_writes_the_same_bytes(data: Path, tmp_path: Path) -> None:
    again = write_tiny_nuscenes(tmp_path / "again")
    assert _digests(data) == _digests(again)


def test_two_trainings_from_one_seed_score_bit_identically(data: Path, tmp_path: Path) -> None:
    reports = []
    for name in ("a", "b"):
        run = tmp_path / name
        _coocc("train", "--config", "configs/demo.toml", "--data", str(data), "--out", str(run),
               "--no-progress", "--val-split", "", "--set", "train.max_steps=2")  # fmt: skip
        report = tmp_path / f"{name}.json"
        _coocc("eval", "--ckpt", str(run / "last.pt"), "--data", str(data), "--split", "val",
               "--baseline-split", "train", "--json", str(report))  # fmt: skip
        reports.append(report.read_bytes())
    assert reports[0] == reports[1]
