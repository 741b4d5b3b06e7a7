"""Sensor degradations applied to a :class:`~coocc.data.batch.Batch` at test time: the
robustness study's LiDAR and camera conditions (``coocc experiment robustness``).

- ``beams=N``: keep N of the LiDAR's beams (every ``beams / N``-th: rings 0, k, 2k, ...),
  the others' points removed. A point's beam is its ring as the scan file gives it
  (``points_beam``; coocc synth writes the true beam, 0 the top one), each sweep measured
  from its own sensor position. Where the format has no ring (−1: KITTI's single sweep),
  it is found from the elevation seen from the LiDAR-frame origin, on the rig's evenly
  spaced beams (:attr:`Degradation.layout`, default :data:`SPINNING_LIDAR`: the synthetic
  LiDAR's 32 beams from +10° to −30°).
- ``points=F``: each point dropped with probability F.
- ``dark=F``: images scaled to F of their brightness (F < 1 darkens).
- ``noise=S``: Gaussian noise of std S added to every RGB value in [0, 1], clipped.

Every image degradation changes both ``images_raw`` and the normalised ``images`` (the
network input), so they stay consistent; the input batch is never changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, cast, get_args

import numpy as np
import torch

from coocc.data.batch import Batch
from coocc.data.datasets import IMAGENET_MEAN, IMAGENET_STD

Kind = Literal["beams", "points", "dark", "noise"]
KINDS: tuple[str, ...] = get_args(Kind)


@dataclass(frozen=True)
class BeamLayout:
    """A spinning LiDAR's evenly spaced beams: count and (top, bottom) elevation, degrees."""

    beams: int
    elevation_deg: tuple[float, float]

    def beam_of(self, points: torch.Tensor) -> torch.Tensor:
        """(P, ≥3) LiDAR-frame points → (P,) int64 beam index, 0 the top beam."""
        xy = torch.linalg.vector_norm(points[:, :2], dim=1)
        elevation = torch.rad2deg(torch.atan2(points[:, 2], xy))
        top, bottom = self.elevation_deg
        spacing = (top - bottom) / (self.beams - 1)
        index = torch.round((top - elevation) / spacing).to(torch.int64)
        return index.clamp(0, self.beams - 1)


SPINNING_LIDAR = BeamLayout(32, (10.0, -30.0))
"""The synthetic rig's LiDAR (:class:`coocc.synth.sensors.Lidar`)."""


@dataclass(frozen=True)
class Degradation:
    """One test-time sensor degradation (module docstring): ``kind`` and its ``level``."""

    kind: Kind
    level: float
    layout: BeamLayout = SPINNING_LIDAR

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"argument 'kind': unknown {self.kind!r}; choose from {list(KINDS)}")
        lvl = self.level
        ok = {
            "beams": lvl >= 1 and lvl == int(lvl) and self.layout.beams % int(lvl) == 0,
            "points": 0 <= lvl < 1,
            "dark": 0 <= lvl <= 1,
            "noise": lvl >= 0 and math.isfinite(lvl),
        }[self.kind]
        if not ok:
            need = {
                "beams": f"a divisor of the rig's {self.layout.beams} beams",
                "points": "a dropout fraction in [0, 1)",
                "dark": "a brightness factor in [0, 1]",
                "noise": "a finite std >= 0",
            }[self.kind]
            raise ValueError(f"argument 'level': {self.kind}={lvl} is not {need}")

    @property
    def name(self) -> str:
        return f"{self.kind}={self.level:g}"

    @property
    def sensor(self) -> Literal["lidar", "camera"]:
        return "lidar" if self.kind in ("beams", "points") else "camera"

    def apply(self, batch: Batch, rng: np.random.Generator) -> Batch:
        """A degraded copy of ``batch``; ``rng`` draws the random ones (points, noise)."""
        out = dict(batch)
        if self.sensor == "lidar":
            keep = self._kept_points(batch, rng)
            for key in ("points", "points_batch", "points_beam"):
                out[key] = batch[key][keep]
        else:
            raw = batch["images_raw"]
            if self.kind == "dark":
                raw = raw * self.level
            else:
                noise = rng.normal(0.0, self.level, size=tuple(raw.shape)).astype(np.float32)
                raw = (raw + torch.from_numpy(noise)).clamp(0.0, 1.0)
            mean = torch.from_numpy(IMAGENET_MEAN).view(3, 1, 1)
            std = torch.from_numpy(IMAGENET_STD).view(3, 1, 1)
            out["images_raw"] = raw
            out["images"] = (raw - mean) / std
        return cast(Batch, out)

    def _kept_points(self, batch: Batch, rng: np.random.Generator) -> torch.Tensor:
        points = batch["points"]
        if self.kind == "points":
            return torch.from_numpy(rng.random(len(points)) >= self.level)
        beam = batch["points_beam"]
        if len(beam) and bool((beam == 0).all()) and len(beam) > self.layout.beams:
            raise ValueError(
                "argument 'batch': every point is on ring 0: the scan files carry no beam ids "
                "(written by an older coocc synth?); write the dataset again"
            )
        beam = torch.where(beam >= 0, beam, self.layout.beam_of(points))
        every = self.layout.beams // int(self.level)
        return beam % every == 0


def parse_degradation(text: str) -> Degradation:
    """``"beams=16"`` → Degradation("beams", 16.0); a ValueError names a bad one."""
    kind, sep, level = text.partition("=")
    try:
        value = float(level)
    except ValueError:
        value = math.nan
    if not sep or kind not in KINDS or not math.isfinite(value):
        raise ValueError(
            f"argument 'degrade': {text!r} is not KIND=LEVEL with KIND one of {list(KINDS)}"
        )
    return Degradation(cast(Kind, kind), value)
