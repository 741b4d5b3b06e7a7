"""Losses against naive references on hand-checkable cases."""

import math

import numpy as np
import pytest
import torch

from coocc.losses import (
    geo_scal_loss,
    lovasz_softmax,
    occupancy_loss,
    sem_scal_loss,
)


def naive_lovasz_class(errors, fg):
    """The Lovasz extension by its definition: Σ m_i (Δ(S_i) − Δ(S_{i−1})) over the
    prefixes S_i of the errors sorted in decreasing order, Δ the Jaccard loss of S."""
    order = sorted(range(len(errors)), key=lambda i: -errors[i])
    fg_set = {i for i, f in enumerate(fg) if f}

    def jaccard_loss(mis):
        union = fg_set | mis
        return 1.0 - len(fg_set - mis) / len(union) if union else 0.0

    total, prev, s = 0.0, 0.0, set()
    for i in order:
        s.add(i)
        cur = jaccard_loss(s)
        total += errors[i] * (cur - prev)
        prev = cur
    return total


def naive_lovasz(probs, labels):
    p = probs.reshape(probs.shape[0], -1).T  # (N, C)
    t = labels.reshape(-1)
    keep = t != 255
    p, t = p[keep], t[keep]
    out = []
    for c in range(p.shape[1]):
        fg = t == c
        if fg.any():
            out.append(naive_lovasz_class(np.abs(fg.astype(float) - p[:, c]).tolist(), fg.tolist()))
    return float(np.mean(out))


def test_lovasz_equals_its_definition_on_random_inputs():
    rng = np.random.default_rng(0)
    for _ in range(5):
        logits = rng.normal(size=(4, 30))
        probs = np.exp(logits) / np.exp(logits).sum(0)
        labels = rng.integers(0, 4, 30)
        labels[rng.random(30) < 0.2] = 255
        got = lovasz_softmax(torch.from_numpy(probs)[None], torch.from_numpy(labels)[None])
        assert float(got) == pytest.approx(naive_lovasz(probs, labels), abs=1e-12)


def test_lovasz_of_hard_predictions_is_one_minus_iou():
    labels = np.array([0, 0, 1, 1, 1, 2, 2, 255])
    pred = np.array([0, 1, 1, 1, 0, 2, 0, 1])
    probs = np.eye(3)[pred].T  # one-hot (C, N)
    ious = []
    for c in range(3):
        valid = labels != 255
        inter = ((pred == c) & (labels == c) & valid).sum()
        union = (((pred == c) | (labels == c)) & valid).sum()
        ious.append(inter / union)
    got = lovasz_softmax(torch.from_numpy(probs)[None], torch.from_numpy(labels)[None])
    assert float(got) == pytest.approx(1 - np.mean(ious))


def test_lovasz_gradient_matches_finite_differences():
    torch.manual_seed(0)
    logits = torch.randn(1, 3, 12, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 3, (1, 12))
    torch.autograd.gradcheck(lambda x: lovasz_softmax(torch.softmax(x, 1), labels), (logits,))


def naive_scal(probs, labels):
    """Per-class precision/recall/specificity with explicit sums over elements."""
    n_cls = probs.shape[0]
    valid = [i for i in range(labels.size) if labels.flat[i] != 255]
    total, count = 0.0, 0
    for c in range(n_cls):
        tp = sum(probs[c].flat[i] * (labels.flat[i] == c) for i in valid)
        psum = sum(probs[c].flat[i] for i in valid)
        tsum = sum(labels.flat[i] == c for i in valid)
        if tsum == 0:
            continue
        count += 1
        term = -math.log(tp / psum) - math.log(tp / tsum)
        neg = sum(labels.flat[i] != c for i in valid)
        if neg:
            tn = sum((1 - probs[c].flat[i]) * (labels.flat[i] != c) for i in valid)
            term += -math.log(tn / neg)
        total += term
    return total / count


def test_scal_losses_match_loops():
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(3, 2, 3, 4))
    labels = rng.integers(0, 3, (2, 3, 4))
    labels[0, 0, 0] = 255
    probs = np.exp(logits) / np.exp(logits).sum(0)
    t_logits = torch.from_numpy(logits)[None]
    t_labels = torch.from_numpy(labels)[None]
    assert float(sem_scal_loss(t_logits, t_labels)) == pytest.approx(naive_scal(probs, labels))
    occ_p = 1 - probs[0]
    valid = labels != 255
    occ_t = (labels > 0) & valid
    eps = 1e-5  # OpenOccupancy's, in each denominator
    prec = (occ_p * occ_t).sum() / (occ_p[valid].sum() + eps)
    rec = (occ_p * occ_t).sum() / (occ_t.sum() + eps)
    spec = ((1 - occ_p) * (~occ_t & valid)).sum() / ((~occ_t & valid).sum() + eps)
    expect = -math.log(prec) - math.log(rec) - math.log(spec)
    assert float(geo_scal_loss(t_logits, t_labels)) == pytest.approx(expect)


@pytest.mark.parametrize("occupied", [False, True], ids=["all free", "all occupied"])
def test_geo_scal_of_a_one_sided_target_has_finite_gradients(occupied: bool) -> None:
    """A cascade's fine points can all lie in free space (or all in occupied): recall (or
    specificity) is then 0 / eps, its BCE at the log clamp, and its gradient must be
    zero, not the inf × 0 a vanishing eps gives."""
    torch.manual_seed(0)
    logits = torch.randn(1, 5, 6, 6, 3, requires_grad=True)
    target = torch.full((1, 6, 6, 3), 2 if occupied else 0)
    loss = geo_scal_loss(logits, target)
    loss.backward()
    value = float(loss.detach())
    assert math.isfinite(value) and value > 99  # one ratio at the clamp (−log 0 → 100)
    assert logits.grad is not None and bool(torch.isfinite(logits.grad).all())
    # The other two ratios still pull: the gradient is not zero.
    assert float(logits.grad.abs().sum()) > 0


def test_total_loss_ignores_255_and_rejects_nan():
    logits = torch.randn(1, 4, 2, 2, 2)
    target = torch.randint(0, 4, (1, 2, 2, 2))
    parts = occupancy_loss(logits, target, class_weights=None, sem_scal=1.0, geo_scal=1.0)
    assert set(parts) == {"ce", "lovasz", "sem_scal", "geo_scal", "total"}
    assert float(parts["total"]) == pytest.approx(
        float(sum(v for k, v in parts.items() if k != "total"))
    )
    changed = logits.clone()
    ignored = target.clone()
    ignored[0, 0, 0, 0] = 255
    changed[0, :, 0, 0, 0] = 100.0  # whatever is predicted at an ignored voxel ...
    a = occupancy_loss(logits, ignored, class_weights=None)["total"]
    b = occupancy_loss(changed, ignored, class_weights=None)["total"]
    assert float(a) == pytest.approx(float(b))  # ... does not matter
    with pytest.raises(FloatingPointError, match="non-finite"):
        occupancy_loss(torch.full_like(logits, float("nan")), target, class_weights=None)


def _autograd_lovasz(probs: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Lovasz-softmax through a differentiable sort (gathers, cumulative sums): the
    formulation the weights replace."""
    c = probs.shape[1]
    p = probs.movedim(1, -1).reshape(-1, c)
    t = labels.reshape(-1)
    fg = torch.nn.functional.one_hot(t, c).T.to(p.dtype)
    errors = (fg - p.T).abs()
    perm = torch.sort(errors.detach(), dim=1, descending=True, stable=True).indices
    e, f = errors.gather(1, perm), fg.gather(1, perm)
    gts = f.sum(1, keepdim=True)
    jac = 1 - (gts - f.cumsum(1)) / (gts + (1 - f).cumsum(1))
    grad = torch.cat([jac[:, :1], jac[:, 1:] - jac[:, :-1]], 1)
    return (e * grad).sum(1)[gts[:, 0] > 0].mean()


def test_lovasz_weights_give_the_loss_and_gradient_of_the_differentiable_sort():
    torch.manual_seed(3)
    for dtype in (torch.float32, torch.float64):
        logits = torch.randn(1, 5, 6, 7, 8, dtype=dtype)
        labels = torch.randint(0, 5, (1, 6, 7, 8))
        a, b = logits.clone().requires_grad_(), logits.clone().requires_grad_()
        got = lovasz_softmax(torch.softmax(a, 1), labels)
        want = _autograd_lovasz(torch.softmax(b, 1), labels)
        torch.testing.assert_close(got, want)
        got.backward()
        want.backward()
        torch.testing.assert_close(a.grad, b.grad)


def test_the_shared_softmax_gives_each_term_its_own_value():
    torch.manual_seed(4)
    logits = torch.randn(2, 4, 3, 5, 2)
    target = torch.randint(0, 4, (2, 3, 5, 2))
    target[0, 1] = 255
    parts = occupancy_loss(logits, target, class_weights=None, sem_scal=1.0, geo_scal=1.0)
    torch.testing.assert_close(parts["lovasz"], lovasz_softmax(torch.softmax(logits, 1), target))
    torch.testing.assert_close(parts["sem_scal"], sem_scal_loss(logits, target))
    torch.testing.assert_close(parts["geo_scal"], geo_scal_loss(logits, target))
