"""Occupancy losses: class-weighted cross-entropy, Lovasz-softmax, and the optional
semantic / geometric scene-class-affinity terms (MonoScene's sem_scal and geo_scal).
Label 255 is ignored everywhere; 0 is free space.

Shapes: logits (B, C, X, Y, Z) (or any (B, C, ...)), targets (B, X, Y, Z) int64.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

IGNORE = 255


def _flatten(logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, C, ...) and (B, ...) → (N, C) and (N,), ignored entries dropped."""
    c = logits.shape[1]
    flat = logits.movedim(1, -1).reshape(-1, c)
    t = target.reshape(-1)
    keep = t != IGNORE
    return flat[keep], t[keep]


def lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss at a sorted ground truth
    (Berman et al. 2018, Alg. 1): the Jaccard loss of each prefix minus the previous."""
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if len(gt_sorted) > 1:
        jaccard[1:] = jaccard[1:] - jaccard[:-1]
    return jaccard


def lovasz_softmax(
    probs: torch.Tensor,
    target: torch.Tensor,
    *,
    classes: str = "present",
    ignore_free: bool = False,
) -> torch.Tensor:
    """Lovasz-softmax loss, averaged over the classes present in the target (or all).

    Args:
        probs: (B, C, ...) class probabilities (softmax of the logits).
        target: (B, ...) labels in 0..C-1, 255 ignored.
        ignore_free: leave class 0 out of the average.
    """
    p, t = _flatten(probs, target)
    if p.shape[0] == 0:
        return probs.sum() * 0.0
    losses = []
    for c in range(p.shape[1]):
        if ignore_free and c == 0:
            continue
        fg = (t == c).to(p.dtype)
        if classes == "present" and fg.sum() == 0:
            continue
        errors = (fg - p[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, descending=True)
        losses.append(torch.dot(errors_sorted, lovasz_grad(fg[perm])))
    if not losses:
        return probs.sum() * 0.0
    return torch.stack(losses).mean()


def _bce_to_one(x: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of a ratio x ∈ [0, 1] against the target 1: −log x."""
    return F.binary_cross_entropy(x.clamp(0.0, 1.0), torch.ones_like(x))


def sem_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-class precision, recall and specificity of the soft prediction, each pushed to 1
    (MonoScene); averaged over the classes with any target or prediction mass."""
    p, t = _flatten(torch.softmax(logits, dim=1), target)
    loss = logits.sum() * 0.0
    count = 0
    for c in range(p.shape[1]):
        pc = p[:, c]
        tc = (t == c).to(p.dtype)
        if tc.sum() == 0:
            continue
        count += 1
        nominator = (pc * tc).sum()
        term = logits.sum() * 0.0
        if pc.sum() > 0:
            term = term + _bce_to_one(nominator / pc.sum())
        term = term + _bce_to_one(nominator / tc.sum())
        if (1 - tc).sum() > 0:
            term = term + _bce_to_one(((1 - pc) * (1 - tc)).sum() / (1 - tc).sum())
        loss = loss + term
    return loss / max(count, 1)


def geo_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Precision, recall and specificity of occupied (label ≥ 1) vs free (MonoScene)."""
    p, t = _flatten(torch.softmax(logits, dim=1), target)
    occupied = 1.0 - p[:, 0]
    occ_t = (t > 0).to(p.dtype)
    nominator = (occupied * occ_t).sum()
    eps = torch.finfo(p.dtype).tiny
    precision = nominator / (occupied.sum() + eps)
    recall = nominator / (occ_t.sum() + eps)
    specificity = ((1 - occupied) * (1 - occ_t)).sum() / ((1 - occ_t).sum() + eps)
    return _bce_to_one(precision) + _bce_to_one(recall) + _bce_to_one(specificity)


def inverse_log_frequency(counts: torch.Tensor) -> torch.Tensor:
    """Class weights 1 / log(frequency + 1.02) (bounded for empty classes), mean 1."""
    freq = counts.to(torch.float64) / counts.sum().clamp(min=1)
    w = 1.0 / torch.log(freq + 1.02)
    return (w / w.mean()).to(torch.float32)


def occupancy_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    *,
    class_weights: torch.Tensor | None,
    ce: float = 1.0,
    lovasz: float = 1.0,
    sem_scal: float = 0.0,
    geo_scal: float = 0.0,
) -> dict[str, torch.Tensor]:
    """The weighted terms and their sum (``"total"``). Non-finite terms raise."""
    parts: dict[str, torch.Tensor] = {}
    if ce:
        parts["ce"] = ce * F.cross_entropy(
            logits, target, weight=class_weights, ignore_index=IGNORE
        )
    if lovasz:
        parts["lovasz"] = lovasz * lovasz_softmax(torch.softmax(logits, dim=1), target)
    if sem_scal:
        parts["sem_scal"] = sem_scal * sem_scal_loss(logits, target)
    if geo_scal:
        parts["geo_scal"] = geo_scal * geo_scal_loss(logits, target)
    total = torch.stack(list(parts.values())).sum() if parts else logits.sum() * 0.0
    if not torch.isfinite(total):
        bad = [k for k, v in parts.items() if not torch.isfinite(v)]
        raise FloatingPointError(f"non-finite occupancy loss terms: {bad}")
    parts["total"] = total
    return parts
