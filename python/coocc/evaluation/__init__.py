"""Evaluation's typed ends: in, a :class:`Condition` (a name and its
:class:`Perturbation` s, optionally a refinement gate); out, :class:`Scores`."""

from coocc.evaluation.baseline import ColumnModeBaseline, score_baseline
from coocc.evaluation.condition import (
    CLEAN,
    Condition,
    ablated,
    degraded,
    gated,
    miscalibrated,
)
from coocc.evaluation.evaluator import (
    Evaluator,
    evaluate,
    evaluate_conditions,
    range_masks,
    score_conditions,
    score_model,
)
from coocc.evaluation.perturbations import (
    ABLATIONS,
    Ablation,
    CalibrationError,
    Degradation,
    Perturbation,
    PerturbationError,
    camera_derangement,
    parse_degradation,
)
from coocc.evaluation.scores import (
    METRICS,
    BoxScores,
    Metric,
    NotApplicable,
    Outcome,
    RayScores,
    Scores,
)

__all__ = [
    "ABLATIONS", "CLEAN", "METRICS", "Ablation", "BoxScores", "CalibrationError",
    "ColumnModeBaseline", "Condition", "Degradation", "Evaluator", "Metric", "NotApplicable",
    "Outcome", "Perturbation", "PerturbationError", "RayScores", "Scores",
    "ablated", "camera_derangement", "degraded", "evaluate", "evaluate_conditions", "gated",
    "miscalibrated", "parse_degradation", "range_masks", "score_baseline", "score_conditions",
    "score_model",
]  # fmt: skip
