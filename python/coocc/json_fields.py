"""Checks of the fields of coocc's own JSON records (scores, tables' results): each
returns the value as its type or raises :class:`FieldError` naming the field
(``runs[0].evals.clean.all.miou: ...``) and what it holds, never its contents."""

from __future__ import annotations

import math
from typing import Any

from coocc.data.errors import describe


class FieldError(ValueError):
    """A stored field that is not what its writer gives."""

    def __init__(self, where: str, problem: str) -> None:
        self.where, self.problem = where, problem
        super().__init__(f"{where}: {problem}")


def obj(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise FieldError(where, f"expected an object, got {describe(value)}")
    return value


def items(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise FieldError(where, f"expected a list, got {describe(value)}")
    return value


def text(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise FieldError(where, f"expected a string, got {describe(value)}")
    return value


def required(d: dict[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise FieldError(f"{where}.{key}", "missing")
    return d[key]


def whole(value: Any, where: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise FieldError(where, f"expected a whole number >= 0, got {describe(value)}")
    return value


def number(
    value: Any, where: str, low: float = -math.inf, high: float = math.inf, *, nan: bool = False
) -> float:
    """A number in [low, high]; with ``nan`` also NaN (a value that is undefined)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise FieldError(where, f"expected a number, got {describe(value)}")
    x = float(value)
    if nan and math.isnan(x):
        return x
    if not (math.isfinite(x) and low <= x <= high):
        kind = "number" if nan else "finite number"
        raise FieldError(where, f"{x!r} is not a {kind} in [{low:g}, {high:g}]")
    return x
