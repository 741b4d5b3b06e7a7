"""A test-time condition: a name, the perturbations applied, in order, to every batch
(:mod:`coocc.evaluation.perturbations`; ``clean`` has none) and, optionally, the light
decoder's refinement gate the model is run with (an inference setting, not a change of
its input)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

from coocc.config import CoOccConfig
from coocc.evaluation.perturbations import (
    Ablation,
    AblationKind,
    CalibrationError,
    Degradation,
    Perturbation,
    PerturbationError,
    Sensor,
    parse_degradation,
)


@dataclass(frozen=True)
class Condition:
    """How the test data is given to a model."""

    name: str
    perturbations: tuple[Perturbation, ...] = ()
    refine_threshold: float | None = None
    """The light decoder's ``refine_threshold`` while scoring (None: the model's own,
    ``decoder.refine_threshold``)."""

    @property
    def needs(self) -> frozenset[Sensor]:
        """The branches a model must have for every perturbation to change its input."""
        return frozenset(p.needs for p in self.perturbations)

    def applies(self, camera: bool, lidar: bool) -> bool:
        """Whether the condition changes what a model with these branches reads (a
        camera-only model is not scored with its LiDAR removed: a table says n/a)."""
        have = {"camera": camera, "lidar": lidar}
        return all(have[s] for s in self.needs)

    def check(self, cfg: CoOccConfig) -> None:
        """Each perturbation's check, then the gate's (a PerturbationError names the first
        that fails)."""
        for p in self.perturbations:
            p.check(cfg)
        if self.refine_threshold is not None:
            d = cfg.decoder
            if d.kind != "light" or not d.refine:
                why = f"decoder.kind={d.kind}" if d.kind != "light" else "decoder.refine=false"
                raise PerturbationError(self.name, f"the model has no refinement gate ({why})")

    @property
    def ablation(self) -> Ablation | None:
        return next((p for p in self.perturbations if isinstance(p, Ablation)), None)

    @property
    def degradation(self) -> Degradation | None:
        return next((p for p in self.perturbations if isinstance(p, Degradation)), None)


CLEAN = Condition("clean")


def ablated(kind: str, seed: int = 0) -> Condition:
    """``ablate:KIND``: one input taken away (:class:`~coocc.evaluation.perturbations.Ablation`)."""
    ablation = Ablation(cast(AblationKind, kind), seed)  # checks the kind
    return Condition(f"ablate:{kind}", (ablation,))


def miscalibrated(rot_deg: float, trans_cm: float) -> Condition:
    """``rot=R+trans=T`` (either part left out at 0; ``clean`` for both 0)."""
    if not rot_deg and not trans_cm:
        return CLEAN
    error = CalibrationError(rot_deg, trans_cm)
    return Condition(error.name, (error,))


def degraded(text: str) -> Condition:
    """``KIND=LEVEL`` (:func:`coocc.evaluation.perturbations.parse_degradation`)."""
    d = parse_degradation(text)
    return Condition(d.name, (d,))


def gated(threshold: float) -> Condition:
    """``gate=T``: clean input, the light decoder refining the coarse voxels predicted more
    than ``T`` occupied (:func:`coocc.models.decoder.refinement_gate`)."""
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"argument 'threshold': {threshold} is not in (0, 1)")
    return Condition(f"gate={threshold:g}", refine_threshold=threshold)
