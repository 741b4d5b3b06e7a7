"""A table's ``results.json`` as read back by ``--reuse``: checked whole before any of it
enters a run store (a bad score once stored would break every later report of the
store). Scores are finite and in [0, 1], steps whole numbers, every field of the type the
writer gives it; anything else is one ValueError naming the file and the field."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from coocc.data.errors import describe
from coocc.evaluation.scores import outcomes_from_json
from coocc.json_fields import FieldError, number, obj, text, whole

# A committed table is a few MB; /dev/zero or a stray dump is refused by its size.
MAX_RESULTS_BYTES = 256 << 20


def _free_form(value: Any, where: str, depth: int = 0) -> None:
    """A diagnosis: nested objects and lists of strings and finite numbers."""
    if depth > 16:
        raise FieldError(where, "nested too deeply")
    if isinstance(value, dict):
        for k, v in value.items():
            _free_form(v, f"{where}.{k}", depth + 1)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _free_form(v, f"{where}[{i}]", depth + 1)
    elif not (value is None or isinstance(value, (str, bool))):
        number(value, where)


def _run(run: Any, where: str) -> None:
    r = obj(run, where)
    text(r.get("row"), f"{where}.row")
    whole(r.get("seed"), f"{where}.seed")
    if r.get("error") is not None:
        text(r["error"], f"{where}.error")
        return  # a failed run carries nothing to reuse
    for key in ("run", "config", "train", "evals"):
        if r.get(key) is None:
            return  # not finished: nothing to reuse
    text(r["run"], f"{where}.run")
    obj(r["config"], f"{where}.config")
    train = obj(r["train"], f"{where}.train")
    whole(train.get("steps"), f"{where}.train.steps")
    number(train.get("seconds"), f"{where}.train.seconds", 0.0)
    text(train.get("data"), f"{where}.train.data")
    for key, v in obj(train.get("loss_terms", {}), f"{where}.train.loss_terms").items():
        number(v, f"{where}.train.loss_terms.{key}")
    outcomes_from_json(r["evals"], f"{where}.evals")
    if r.get("diagnosis") is not None:
        _free_form(obj(r["diagnosis"], f"{where}.diagnosis"), f"{where}.diagnosis")


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (not a finite number)")


def load_results(path: Path) -> dict[str, Any]:
    """A table's ``results.json``, every field that ``--reuse`` reads checked; a
    ValueError names the file and the field when it is not one."""
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    size = path.stat().st_size
    if size > MAX_RESULTS_BYTES:
        raise ValueError(f"{path}: {size} bytes; a table's results.json is far smaller")
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ValueError(f"{path}: not a table's results.json ({str(e)[:120]})") from None
    try:
        results = obj(doc, "results")
        runs = results.get("runs")
        if not isinstance(runs, list):
            raise FieldError("runs", f"expected a list, got {describe(runs)}")
        text(results.get("data", ""), "data")
        text(results.get("val_split", ""), "val_split")
        for i, run in enumerate(runs):
            _run(run, f"runs[{i}]")
    except FieldError as e:
        raise ValueError(f"{path}: not a table's results.json: {e}") from None
    return results
