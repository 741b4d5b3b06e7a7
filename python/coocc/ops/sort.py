"""Row-wise descending argsort: ``coocc.ops.argsort_descending``.

The Lovasz-softmax loss sorts every voxel's error once per class, a large part of a CPU
training step. The native kernel is a parallel LSD radix sort of order-preserving float
keys. Ties keep ascending index order (a stable descending sort) and ``-0.0 == 0.0``,
on both engines.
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
class _Order(Generic[ArrayT]):
    """(R, N) int64 column indices per row."""

    indices: ArrayT


def argsort_descending(values: ArrayT, *, engine: str = "auto") -> ArrayT:
    """(R, N) float32 → (R, N) int64: per row, the column indices by descending value.

    Args:
        values: finite float32, C-contiguous.
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    v = arr.check_array("values", values, np.float32, (None, None), finite=True)
    order: _Order[ArrayT] = dispatch(
        _Order, engine, {"values": v}, native=_native.argsort_descending, twin=_argsort_torch
    )
    return order.indices


def _argsort_torch(values: torch.Tensor) -> _Order[torch.Tensor]:
    """The torch twin of :func:`argsort_descending`: torch's stable sort."""
    return _Order(indices=torch.sort(values, dim=1, descending=True, stable=True).indices)
