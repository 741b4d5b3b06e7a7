"""What an evaluation gives: :class:`Scores` (the whole grid, the range boxes, RayIoU when
asked) and :class:`NotApplicable` (a condition the model could not be scored under), with
their JSON form.

The JSON is the layout every committed score file has used, plus a ``version``::

    {"version": 2,
     "all":  {"miou": m, "geometry_iou": g, "per_class": {name: iou | null}, "voxels": n},
     "25m":  {"miou": m, "geometry_iou": g}, "50m": {...}, "100m": {...},
     "ray_iou": {"ray_iou": r, "ray_iou@1": r1, ..., "per_class": {name: [iou | null, ...]},
                 "depth_error": metres, "rays": n, "pred_missed": n}}

Files without ``version`` (version 1) have the same fields. Scores are fractions in
[0, 1]; NaN where a value is undefined (no class present, no ray counted).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from coocc import json_fields as fields
from coocc.data.errors import describe
from coocc.json_fields import FieldError

SCORES_VERSION = 2
Metric = Literal["miou", "geometry_iou"]
METRICS: tuple[Metric, ...] = ("miou", "geometry_iou")
_RAY_PREFIX = "ray_iou@"


@dataclass(frozen=True)
class BoxScores:
    """mIoU and geometry IoU over one region of the grid."""

    miou: float
    geometry_iou: float

    def metric(self, name: Metric) -> float:
        return self.miou if name == "miou" else self.geometry_iou


@dataclass(frozen=True)
class RayScores:
    """RayIoU (:mod:`coocc.metrics.ray_iou`): the mean over the distance thresholds, the
    value at each threshold (metres → RayIoU), per class at each threshold, the mean depth
    error (metres) of the rays whose prediction hits a class, how many rays were counted
    and how many the prediction let through."""

    ray_iou: float
    at: dict[float, float]
    per_class: dict[str, tuple[float | None, ...]]
    depth_error: float
    rays: int
    pred_missed: int

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"ray_iou": self.ray_iou}
        out |= {f"{_RAY_PREFIX}{tau:g}": v for tau, v in self.at.items()}
        out["per_class"] = {name: list(v) for name, v in self.per_class.items()}
        out |= {"depth_error": self.depth_error, "rays": self.rays,
                "pred_missed": self.pred_missed}  # fmt: skip
        return out

    @classmethod
    def from_json(cls, obj: Any, where: str = "ray_iou") -> RayScores:
        d = fields.obj(obj, where)
        at = {}
        for key, v in d.items():
            if key.startswith(_RAY_PREFIX):
                try:
                    tau = float(key[len(_RAY_PREFIX) :])
                except ValueError:
                    raise FieldError(f"{where}.{key}", "not a distance threshold") from None
                at[tau] = _fraction(v, f"{where}.{key}")
        per_class = {
            name: tuple(_optional_fraction(x, f"{where}.per_class.{name}[{i}]")
                        for i, x in enumerate(fields.items(v, f"{where}.per_class.{name}")))
            for name, v in fields.obj(d.get("per_class", {}), f"{where}.per_class").items()
        }  # fmt: skip
        return cls(
            _fraction(fields.required(d, "ray_iou", where), f"{where}.ray_iou"), at, per_class,
            fields.number(d.get("depth_error", math.nan), f"{where}.depth_error", 0.0, nan=True),
            fields.whole(d.get("rays", 0), f"{where}.rays"),
            fields.whole(d.get("pred_missed", 0), f"{where}.pred_missed"),
        )  # fmt: skip


@dataclass(frozen=True)
class Scores:
    """One model (or baseline) scored on one evaluation set under one condition.

    ``miou`` / ``geometry_iou`` / ``per_class`` (class name → IoU, None for a class
    absent from GT and prediction) / ``voxels`` (scored voxels) are over the whole grid;
    ``boxes`` holds the paper's range boxes by name ("25m", "50m", "100m" on nuScenes);
    ``rays`` RayIoU when it was asked for."""

    miou: float
    geometry_iou: float
    per_class: dict[str, float | None]
    voxels: int
    boxes: dict[str, BoxScores] = field(default_factory=dict)
    rays: RayScores | None = None

    @property
    def whole(self) -> BoxScores:
        return BoxScores(self.miou, self.geometry_iou)

    def box(self, name: str) -> BoxScores | None:
        """The scores of range box ``name``, or of the whole grid for ``"all"``."""
        return self.whole if name == "all" else self.boxes.get(name)

    def mean_iou(self, classes: Iterable[str]) -> float | None:
        """The mean IoU over those of ``classes`` that were scored, or None if none was."""
        ious = [v for c in classes if (v := self.per_class.get(c)) is not None]
        return sum(ious) / len(ious) if ious else None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "version": SCORES_VERSION,
            "all": {"miou": self.miou, "geometry_iou": self.geometry_iou,
                    "per_class": dict(self.per_class), "voxels": self.voxels},
        }  # fmt: skip
        out |= {name: {"miou": b.miou, "geometry_iou": b.geometry_iou}
                for name, b in self.boxes.items()}  # fmt: skip
        if self.rays is not None:
            out["ray_iou"] = self.rays.to_json()
        return out

    @classmethod
    def from_json(cls, obj: Any, where: str = "scores") -> Scores:
        """Scores from their JSON (version 1 or 2); a :class:`FieldError` names the
        first field that is not what the writer gives."""
        d = fields.obj(obj, where)
        version = d.get("version", 1)
        if version not in (1, SCORES_VERSION):
            raise FieldError(f"{where}.version", f"unknown version {describe(version)}")
        whole = fields.obj(fields.required(d, "all", where), f"{where}.all")
        w = f"{where}.all"
        per_class = {
            name: _optional_fraction(v, f"{w}.per_class.{name}")
            for name, v in fields.obj(whole.get("per_class", {}), f"{w}.per_class").items()
        }
        boxes = {
            name: _box(v, f"{where}.{name}")
            for name, v in d.items()
            if name not in ("version", "all", "ray_iou")
        }
        rays = d.get("ray_iou")
        return cls(
            _fraction(fields.required(whole, "miou", w), f"{w}.miou"),
            _fraction(fields.required(whole, "geometry_iou", w), f"{w}.geometry_iou"),
            per_class, fields.whole(whole.get("voxels", 0), f"{w}.voxels"), boxes,
            None if rays is None else RayScores.from_json(rays, f"{where}.ray_iou"),
        )  # fmt: skip


@dataclass(frozen=True)
class NotApplicable:
    """A condition the model could not be scored under, and why (its JSON:
    ``{"n/a": reason}``)."""

    reason: str

    def to_json(self) -> dict[str, Any]:
        return {"n/a": self.reason}


Outcome = Scores | NotApplicable
"""What scoring a model under one condition gave."""


def outcome_from_json(obj: Any, where: str) -> Outcome:
    d = fields.obj(obj, where)
    if "n/a" in d:
        reason = d["n/a"]
        if not isinstance(reason, str):
            raise FieldError(f"{where}.n/a", f"expected a string, got {describe(reason)}")
        return NotApplicable(reason)
    return Scores.from_json(d, where)


def outcomes_from_json(obj: Any, where: str) -> dict[str, Outcome]:
    """Condition name → outcome, from a run's ``evals-<e>.json`` (or its copy in a
    table's ``results.json``)."""
    return {
        name: outcome_from_json(v, f"{where}.{name}") for name, v in fields.obj(obj, where).items()
    }


def outcomes_to_json(outcomes: Mapping[str, Outcome]) -> dict[str, Any]:
    return {name: o.to_json() for name, o in outcomes.items()}


def _fraction(value: Any, where: str) -> float:
    return fields.number(value, where, 0.0, 1.0, nan=True)


def _optional_fraction(value: Any, where: str) -> float | None:
    return None if value is None else _fraction(value, where)


def _box(value: Any, where: str) -> BoxScores:
    d = fields.obj(value, where)
    return BoxScores(
        _fraction(fields.required(d, "miou", where), f"{where}.miou"),
        _fraction(fields.required(d, "geometry_iou", where), f"{where}.geometry_iou"),
    )
