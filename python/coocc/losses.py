"""Occupancy losses: class-weighted cross-entropy, Lovasz-softmax, and the optional
semantic / geometric scene-class-affinity terms (MonoScene's sem_scal and geo_scal).
Label 255 is ignored everywhere; 0 is free space.

Shapes: logits (B, C, X, Y, Z) (or any (B, C, ...)), targets (B, X, Y, Z) int64.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from coocc.labels import IGNORE
from coocc.ops.lovasz import lovasz_weights, lovasz_weights_torch


def _flatten(logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, C, ...) and (B, ...) → (N, C) and (N,), ignored entries dropped. Without
    ignored entries no rows are selected (a selection's backward scatters a full copy)."""
    c = logits.shape[1]
    flat = logits.movedim(1, -1).reshape(-1, c)
    t = target.reshape(-1)
    keep = t != IGNORE
    if bool(keep.all()):
        return flat, t
    rows = keep.nonzero().squeeze(1)
    return flat.index_select(0, rows), t[rows]


@torch.no_grad()
def _weights(errors: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """:func:`coocc.ops.lovasz_weights` of (C, N) errors: the kernel for finite float32
    (the training case), the torch computation for other dtypes and for NaN, which then
    reaches the loss's non-finite check instead of failing inside the kernel."""
    if errors.dtype == torch.float32 and bool(torch.isfinite(errors).all()):
        return lovasz_weights(errors.contiguous(), t.contiguous())
    return lovasz_weights_torch(errors, t).weights


def _lovasz_flat(
    p: torch.Tensor, t: torch.Tensor, *, classes: str = "present", ignore_free: bool = False
) -> torch.Tensor:
    """:func:`lovasz_softmax` of (N, C) probabilities and (N,) labels (none ignored)."""
    if p.shape[0] == 0:
        return p.sum() * 0.0
    c = p.shape[1]
    fg = F.one_hot(t, c).T.to(p.dtype)  # (C, N)
    errors = (fg - p.T).abs()
    per_class = (errors * _weights(errors.detach(), t)).sum(1)  # (C,)
    keep = torch.ones(c, dtype=torch.bool, device=p.device)
    if classes == "present":
        keep &= fg.sum(1) > 0
    if ignore_free:
        keep[0] = False
    if not bool(keep.any()):
        return p.sum() * 0.0
    return per_class[keep].mean()


def lovasz_softmax(
    probs: torch.Tensor,
    target: torch.Tensor,
    *,
    classes: str = "present",
    ignore_free: bool = False,
) -> torch.Tensor:
    """Lovasz-softmax loss, averaged over the classes present in the target (or all).

    The loss is Σ errors · :func:`coocc.ops.lovasz_weights` over a (C, N) error matrix:
    the weights are the loss's gradient in the errors, so autograd sees one product and
    the sort stays out of it. The order is a stable descending sort, so
    ties cannot make the loss depend on the engine or the thread count.

    Args:
        probs: (B, C, ...) class probabilities (softmax of the logits).
        target: (B, ...) labels in 0..C-1, 255 ignored.
        ignore_free: leave class 0 out of the average.
    """
    p, t = _flatten(probs, target)
    return _lovasz_flat(p, t, classes=classes, ignore_free=ignore_free)


def _bce_to_one(x: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of a ratio x ∈ [0, 1] against the target 1: −log x."""
    return F.binary_cross_entropy(x.clamp(0.0, 1.0), torch.ones_like(x))


def _sem_scal_flat(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """:func:`sem_scal_loss` of (N, C) probabilities and (N,) labels (none ignored)."""
    c = p.shape[1]
    n = p.shape[0]
    mass = p.sum(0)  # (C,)
    count = torch.bincount(t, minlength=c).to(p.dtype)
    hit = torch.zeros(c, dtype=p.dtype, device=p.device).scatter_add(
        0, t, p.gather(1, t[:, None])[:, 0]
    )
    present = count > 0
    if not bool(present.any()):
        return p.sum() * 0.0
    ones = torch.ones_like(mass)
    precision = F.binary_cross_entropy(
        (hit / mass.clamp_min(torch.finfo(p.dtype).tiny)).clamp(0, 1), ones, reduction="none"
    )
    recall = F.binary_cross_entropy((hit / count.clamp_min(1)).clamp(0, 1), ones, reduction="none")
    negatives = n - count
    specificity = F.binary_cross_entropy(
        ((n - mass - count + hit) / negatives.clamp_min(1)).clamp(0, 1), ones, reduction="none"
    )
    terms = (
        torch.where(mass > 0, precision, torch.zeros_like(precision))
        + recall
        + torch.where(negatives > 0, specificity, torch.zeros_like(specificity))
    )
    return terms[present].sum() / present.sum()


def sem_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-class precision, recall and specificity of the soft prediction, each pushed to 1
    (MonoScene); averaged over the classes present in the target.

    All classes at once, from per-class sums: Σ p, the true-class mass Σ p·[t = c]
    (a scatter-add, not an (N, C) one-hot product), and specificity's
    Σ (1 − p)(1 − [t = c]) = N − Σ p − n_c + Σ p·[t = c].
    """
    flat, t = _flatten(logits, target)
    return _sem_scal_flat(torch.softmax(flat, dim=1), t)


def _geo_scal_flat(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """:func:`geo_scal_loss` of (N, C) probabilities and (N,) labels (none ignored)."""
    occupied = 1.0 - p[:, 0]
    occ_t = (t > 0).to(p.dtype)
    nominator = (occupied * occ_t).sum()
    # OpenOccupancy's 1e-5 (semkitti.py geo_scal_loss). A target with no occupied voxel (a
    # cascade's fine points all in free space) makes recall 0 / eps with a zero gradient;
    # with a vanishing eps (float32's tiny) d recall / d nominator = 1 / eps times the
    # BCE's −1e12 overflows to inf, and inf × 0 gives the NaN gradient that stopped a run.
    eps = 1e-5
    precision = nominator / (occupied.sum() + eps)
    recall = nominator / (occ_t.sum() + eps)
    specificity = ((1 - occupied) * (1 - occ_t)).sum() / ((1 - occ_t).sum() + eps)
    return _bce_to_one(precision) + _bce_to_one(recall) + _bce_to_one(specificity)


def geo_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Precision, recall and specificity of occupied (label ≥ 1) vs free (MonoScene)."""
    flat, t = _flatten(logits, target)
    return _geo_scal_flat(torch.softmax(flat, dim=1), t)


def occupancy_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    *,
    class_weights: torch.Tensor | None,
    ce: float = 1.0,
    lovasz: float = 1.0,
    sem_scal: float = 0.0,
    geo_scal: float = 0.0,
    check_finite: bool = True,
) -> dict[str, torch.Tensor]:
    """The weighted terms and their sum (``"total"``). With ``check_finite``, a
    non-finite term raises ``FloatingPointError`` naming the terms; without it the
    caller checks (the trainer does, across ranks). The probability terms share one
    flattening and one softmax."""
    parts: dict[str, torch.Tensor] = {}
    if ce:
        parts["ce"] = ce * F.cross_entropy(
            logits, target, weight=class_weights, ignore_index=IGNORE
        )
    if lovasz or sem_scal or geo_scal:
        flat, t = _flatten(logits, target)
        p = torch.softmax(flat, dim=1)
        if lovasz:
            parts["lovasz"] = lovasz * _lovasz_flat(p, t)
        if sem_scal:
            parts["sem_scal"] = sem_scal * _sem_scal_flat(p, t)
        if geo_scal:
            parts["geo_scal"] = geo_scal * _geo_scal_flat(p, t)
    total = torch.stack(list(parts.values())).sum() if parts else logits.sum() * 0.0
    if check_finite and not torch.isfinite(total):
        bad = [k for k, v in parts.items() if not torch.isfinite(v)]
        raise FloatingPointError(f"non-finite occupancy loss terms: {bad}")
    parts["total"] = total
    return parts


@dataclass(frozen=True)
class OccupancyTerms:
    """The occupancy loss as a config weights it (``loss.ce`` / ``lovasz`` / ``sem_scal``
    / ``geo_scal``), and whether the coarse prediction is supervised too (``loss.coarse``):
    what every decoder's loss applies to its outputs."""

    ce: float = 1.0
    lovasz: float = 1.0
    sem_scal: float = 0.0
    geo_scal: float = 0.0
    coarse: bool = True

    def __call__(
        self, logits: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None,
        prefix: str = "",
    ) -> dict[str, torch.Tensor]:  # fmt: skip
        """``loss_{prefix}{ce,lovasz,sem_scal,geo_scal}`` of (B, K, ...) logits against
        (B, ...) labels; zeros (same keys) when there is nothing to score. Non-finite values
        are returned as they are: the trainer decides what a NaN means."""
        scales = {"ce": self.ce, "lovasz": self.lovasz, "sem_scal": self.sem_scal,
                  "geo_scal": self.geo_scal}  # fmt: skip
        if not bool((target != IGNORE).any()):
            zero = logits.sum() * 0.0
            return {f"loss_{prefix}{k}": zero for k, v in scales.items() if v}
        terms = occupancy_loss(logits, target, class_weights=weights, check_finite=False, **scales)
        terms.pop("total")
        return {f"loss_{prefix}{k}": v for k, v in terms.items()}


def normalise_terms(terms: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The authors' ``loss_norm``: every term t becomes t / (detach(t) + 1e-9).

    Each value is ≈ 1 and each gradient is grad(t) / t, so every term pulls with the same
    strength whatever its scale. Scalars in, scalars out, same keys.
    """
    return {k: v / (v.detach() + 1e-9) for k, v in terms.items()}


def block_mode_target(target: torch.Tensor, ratio: int) -> torch.Tensor:
    """OpenOccupancy's coarse ground truth: (B, X, Y, Z) labels → (B, X/r, Y/r, Z/r).

    Every r³ block takes the most frequent label among its children that are neither free
    (0) nor ignored (255); ties go to the lowest label. A block without such a child is
    free (0) if any child is free, else (all ignored) 255. (OpenOccupancy's ``torch.mode``
    also counts 255 as a candidate; here a labelled child always wins over ignored ones.)

    Args:
        target: (B, X, Y, Z) integer labels in 0..254 or 255; X, Y, Z divisible by r.
        ratio: block edge r >= 1.

    Returns:
        The same dtype and device as ``target``.
    """
    if isinstance(ratio, bool) or not isinstance(ratio, int) or ratio < 1:
        raise ValueError(f"argument 'ratio': expected a positive int, got {ratio!r}")
    if target.ndim != 4 or target.dtype.is_floating_point or target.dtype == torch.bool:
        raise ValueError(
            f"argument 'target': expected (B, X, Y, Z) integer labels, "
            f"got {target.dtype} {tuple(target.shape)}"
        )
    b, *dims = target.shape
    if any(n % ratio for n in dims):
        raise ValueError(f"argument 'target': grid {tuple(dims)} is not divisible by ratio {ratio}")
    t = target.to(torch.int64)
    if t.numel() and (int(t.min()) < 0 or int(t.max()) > IGNORE):
        raise ValueError(f"argument 'target': labels must be in 0..{IGNORE}")
    x, y, z = (n // ratio for n in dims)
    # Ignored children go to the spare last column, which never wins. At least labels 0
    # and 1 get a column, so ``labelled`` below is never empty.
    n_labels = max(int(torch.where(t == IGNORE, 0, t).max()) + 1 if t.numel() else 0, 2)
    counts = _block_label_counts(t, ratio, n_labels, torch.int32)
    labelled = counts[:, 1:n_labels]
    # argmax returns the first maximum: the lowest label on ties.
    mode = labelled.argmax(dim=1) + 1
    fallback = torch.where(counts[:, 0] > 0, 0, IGNORE)
    out = torch.where(labelled.sum(dim=1) > 0, mode, fallback)
    return out.reshape(b, x, y, z).to(target.dtype)


def _block_label_counts(
    target: torch.Tensor, ratio: int, n_labels: int, dtype: torch.dtype
) -> torch.Tensor:
    """(B, X, Y, Z) labels in 0..n_labels-1 or IGNORE → (B·X/r·Y/r·Z/r, n_labels + 1)
    counts of each r³ block's child labels, blocks in (b, x, y, z) order; the last column
    counts the ignored children."""
    b, *dims = target.shape
    x, y, z = (n // ratio for n in dims)
    blocks = (
        target.reshape(b, x, ratio, y, ratio, z, ratio)
        .permute(0, 1, 3, 5, 2, 4, 6)
        .reshape(-1, ratio**3)
    )
    idx = torch.where(blocks == IGNORE, n_labels, blocks)
    counts = torch.zeros(blocks.shape[0], n_labels + 1, dtype=dtype, device=target.device)
    return counts.scatter_add_(1, idx, torch.ones_like(idx, dtype=dtype))


def children_ce(
    coarse: torch.Tensor, target: torch.Tensor, ratio: int, weight: torch.Tensor | None
) -> torch.Tensor:
    """``F.cross_entropy(upsample_nearest(coarse, r), target, weight, ignore_index=IGNORE)``
    without the upsampled logits: every child scores its parent's log-probabilities, so
    the sum over children is a sum over parents of their children's label counts.

    Args:
        coarse: (B, K, X', Y', Z') logits; target: (B, X'·r, Y'·r, Z'·r) labels in 0..K-1
            or IGNORE; weight: (K,) class weights or None.
    """
    k = coarse.shape[1]
    counts = _block_label_counts(target, ratio, k, coarse.dtype)[:, :k]
    if weight is not None:
        counts = counts * weight.to(coarse.dtype)
    logp = F.log_softmax(coarse.movedim(1, -1).reshape(-1, k), dim=1)
    return -(counts * logp).sum() / counts.sum()
