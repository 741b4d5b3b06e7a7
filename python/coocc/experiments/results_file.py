"""A table's ``results.json`` as read back by ``--reuse``: checked whole before any of it
enters a run store (a bad score once stored would break every later report of the
store). Scores are finite and in [0, 1], steps whole numbers, every field of the type the
writer gives it; anything else is one ValueError naming the file and the field."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from coocc.data.errors import describe
from coocc.evaluation.scores import ScoresFormatError, outcomes_from_json

# A committed table is a few MB; /dev/zero or a stray dump is refused by its size.
MAX_RESULTS_BYTES = 256 << 20


class _FieldError(ValueError):
    def __init__(self, where: str, problem: str) -> None:
        super().__init__(f"{where}: {problem}")


def _dict(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _FieldError(where, f"expected an object, got {describe(value)}")
    return value


def _text(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise _FieldError(where, f"expected a string, got {describe(value)}")
    return value


def _whole(value: Any, where: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise _FieldError(where, f"expected a whole number >= 0, got {describe(value)}")
    return value


def _finite(value: Any, where: str, low: float = -math.inf, high: float = math.inf) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise _FieldError(where, f"expected a number, got {describe(value)}")
    x = float(value)
    if not (math.isfinite(x) and low <= x <= high):
        raise _FieldError(where, f"{x!r} is not a finite number in [{low:g}, {high:g}]")
    return x


def _free_form(value: Any, where: str, depth: int = 0) -> None:
    """A diagnosis: nested objects and lists of strings and finite numbers."""
    if depth > 16:
        raise _FieldError(where, "nested too deeply")
    if isinstance(value, dict):
        for k, v in value.items():
            _free_form(v, f"{where}.{k}", depth + 1)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _free_form(v, f"{where}[{i}]", depth + 1)
    elif not (value is None or isinstance(value, (str, bool))):
        _finite(value, where)


def _run(run: Any, where: str) -> None:
    r = _dict(run, where)
    _text(r.get("row"), f"{where}.row")
    _whole(r.get("seed"), f"{where}.seed")
    if r.get("error") is not None:
        _text(r["error"], f"{where}.error")
        return  # a failed run carries nothing to reuse
    for key in ("run", "config", "train", "evals"):
        if r.get(key) is None:
            return  # not finished: nothing to reuse
    _text(r["run"], f"{where}.run")
    _dict(r["config"], f"{where}.config")
    train = _dict(r["train"], f"{where}.train")
    _whole(train.get("steps"), f"{where}.train.steps")
    _finite(train.get("seconds"), f"{where}.train.seconds", 0.0)
    _text(train.get("data"), f"{where}.train.data")
    for key, v in _dict(train.get("loss_terms", {}), f"{where}.train.loss_terms").items():
        _finite(v, f"{where}.train.loss_terms.{key}")
    outcomes_from_json(r["evals"], f"{where}.evals")
    if r.get("diagnosis") is not None:
        _free_form(_dict(r["diagnosis"], f"{where}.diagnosis"), f"{where}.diagnosis")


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
        results = _dict(doc, "results")
        runs = results.get("runs")
        if not isinstance(runs, list):
            raise _FieldError("runs", f"expected a list, got {describe(runs)}")
        _text(results.get("data", ""), "data")
        _text(results.get("val_split", ""), "val_split")
        for i, run in enumerate(runs):
            _run(run, f"runs[{i}]")
    except (_FieldError, ScoresFormatError) as e:
        raise ValueError(f"{path}: not a table's results.json: {e}") from None
    return results
