"""``coocc experiment --reuse`` on hostile results files: each is refused whole with one
``Error:`` line before anything enters the run store (a bad score once stored broke every
later report of that store), a device or a huge file is refused by its size, and the
committed tables themselves pass the same check."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from coocc.experiments.results_file import load_results
from tests import hostile as h

COMMITTED = Path(__file__).parent.parent / "docs/results"
BASE = COMMITTED / "experiments-v1" / "modalities" / "results.json"
BOUND_MB = 100


def _run0(edit: Callable[[dict[str, Any]], None]) -> Callable[[dict[str, Any]], None]:
    return lambda doc: edit(doc["runs"][0])


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """Sets the dotted ``path`` of the first run to ``value``."""

    def edit(run: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        target = run
        for key in parents:
            target = target[key]
        target[last] = value

    return _run0(edit)


EDITS: dict[str, Callable[[dict[str, Any]], None]] = {
    "a run that is not an object": lambda doc: doc["runs"].insert(0, [1, 2]),
    "runs an object": lambda doc: doc.__setitem__("runs", {"a": 1}),
    "evals a list": _set("evals", [1, 2]),
    "evals a string": _set("evals", "clean"),
    "a condition given as a string": _set("evals.clean", "all"),
    "all null": _set("evals.clean.all", None),
    "miou HACKED": _set("evals.clean.all.miou", "HACKED"),
    "miou a list": _set("evals.clean.all.miou", [1, 2]),
    "miou -5": _set("evals.clean.all.miou", -5),
    "miou 1e308": _set("evals.clean.all.miou", 1e308),
    "miou NaN": _set("evals.clean.all.miou", float("nan")),
    "geometry missing": _run0(lambda r: r["evals"]["clean"]["all"].pop("geometry_iou")),
    "a per-class IoU of 2": _set("evals.clean.all.per_class.car", 2.0),
    "steps 1.5": _set("train.steps", 1.5),
    "steps true": _set("train.steps", True),
    "seconds -1": _set("train.seconds", -1.0),
    "a loss of Infinity": _set("train.loss_terms.loss", float("inf")),
    "seed -1": _set("seed", -1),
    "a diagnosis of NaN": _set("diagnosis.observed", float("nan")),
}


def _write(tmp: Path, name: str, edit: Callable[[dict[str, Any]], None]) -> Path:
    doc = copy.deepcopy(json.loads(BASE.read_text()))
    edit(doc)
    path = tmp / f"{name.replace(' ', '_')}.json"
    path.write_text(json.dumps(doc))  # Python's json writes NaN / Infinity as literals
    return path


@pytest.fixture(scope="module")
def outcomes(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[str, tuple[h.Outcome, Path, Path]]:
    base = tmp_path_factory.mktemp("hostile-reuse")
    data = base / "data"
    data.mkdir()
    files = {name: _write(base, name, edit) for name, edit in EDITS.items()}
    files["/dev/zero"] = Path("/dev/zero")
    files["a 300 MB file"] = h.sparse_file(base / "big.json", 300 << 20)
    deep = base / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    files["nested 100k deep"] = deep
    batch, stores = [], {}
    for i, (name, path) in enumerate(sorted(files.items())):
        stores[name] = base / f"store{i}"
        batch.append(["experiment", "modalities", "--config", "configs/demo.toml", "--data",
                      str(data), "--out", str(base / f"out{i}"), "--runs", str(stores[name]),
                      "--seeds", "1", "--reuse", str(BASE), "--reuse", str(path)])  # fmt: skip
    results = h.run_measured(batch, base, preload=("coocc.experiments.runner",))
    return {n: (r, stores[n], files[n]) for n, r in zip(sorted(files), results, strict=True)}


CASES = sorted([*EDITS, "/dev/zero", "a 300 MB file", "nested 100k deep"])


@pytest.mark.parametrize("case", CASES)
def test_a_hostile_results_file_is_refused_before_the_store_is_touched(outcomes, case: str):
    outcome, store, path = outcomes[case]
    line = h.one_error_line(outcome)
    assert line.startswith(f"Error: --reuse: {path}: ")  # names the file, then the field
    assert not store.exists()  # nothing written, not even the good file's runs
    assert outcome.added_mb < BOUND_MB, outcome


def test_the_committed_tables_pass_the_check():
    tables = sorted(COMMITTED.glob("*/*/results.json"))
    assert len(tables) >= 6
    for path in tables:
        if path.parent.name != "efficiency":  # efficiency keeps no runs to reuse
            assert load_results(path)["runs"]
