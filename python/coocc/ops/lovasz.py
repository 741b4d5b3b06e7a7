"""The weights of the Lovasz-softmax loss: ``coocc.ops.lovasz_weights``.

For class c, with errors e_i = |[t_i = c] − p_ic| in stable descending order, the
Lovasz extension of the Jaccard loss is Σ_k e_(k) · (J_k − J_(k−1)), where
J_k = 1 − (gts − f_k) / (gts + k − f_k) after k elements (f_k of them foreground, gts
in all). The weights are those steps, written back at each element's position:
loss_c = Σ_i e_i · g_i, and g is the loss's gradient in e. The native kernel sorts each
class on one thread (classes in parallel); the torch twin is the same computation in
torch ops. Ties keep ascending index order on both engines.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic

import numpy as np
import torch

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops._arrays import ArrayT
from coocc.ops._dispatch import dispatch


@dataclass(frozen=True)
class _Weights(Generic[ArrayT]):
    weights: ArrayT


def lovasz_weights(errors: ArrayT, labels: ArrayT, *, engine: str = "auto") -> ArrayT:
    """(C, N) float32 errors, (N,) int64 labels in [0, C) → (C, N) float32 weights.

    Args:
        errors: finite, C-contiguous; row c holds |[t = c] − p_c| (any finite values sort).
        labels: the class of each element (ignored elements already dropped).
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    e = arr.check_array("errors", errors, np.float32, (None, None), finite=True)
    t = arr.check_array("labels", labels, np.int64, (e.shape[1],))
    arr.same_kind("labels", "errors", t, e)
    if len(t) and (int(t.min()) < 0 or int(t.max()) >= e.shape[0]):
        raise arr.InvalidArgumentError(
            f"argument 'labels': labels must lie in [0, {e.shape[0]}), got "
            f"[{int(t.min())}, {int(t.max())}]"
        )
    out: _Weights[ArrayT] = dispatch(
        _Weights,
        engine,
        {"errors": e, "labels": t},
        native=_native.lovasz_weights,
        twin=lovasz_weights_torch,
    )
    return out.weights


def lovasz_weights_torch(errors: torch.Tensor, labels: torch.Tensor) -> _Weights[torch.Tensor]:
    """The torch twin of :func:`lovasz_weights`, for any float dtype."""
    c, n = errors.shape
    perm = torch.sort(errors, dim=1, descending=True, stable=True).indices
    fg = labels[None, :] == torch.arange(c, device=labels.device)[:, None]
    fg_sorted = fg.gather(1, perm).to(errors.dtype)
    gts = fg_sorted.sum(1, keepdim=True)
    seen = fg_sorted.cumsum_(1)
    k = torch.arange(1, n + 1, device=errors.device, dtype=errors.dtype)
    jaccard = 1.0 - (gts - seen) / (gts + k - seen)
    steps = torch.diff(jaccard, dim=1, prepend=torch.zeros_like(jaccard[:, :1]))
    return _Weights(weights=torch.empty_like(errors).scatter_(1, perm, steps))
