"""Row-wise descending argsort: ``coocc.ops.argsort_descending``.

The Lovasz-softmax loss sorts every voxel's error once per class; on CPU a comparison
sort of those rows took a third of a training step. The native kernel is a parallel LSD
radix sort of order-preserving float keys. Ties keep ascending index order (a stable
descending sort) and ``-0.0 == 0.0``, on both engines.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from coocc import _native
from coocc.ops import _arrays as arr


def argsort_descending(values: arr.Array, *, engine: str = "auto") -> Any:
    """(R, N) float32 → (R, N) int64: per row, the column indices by descending value.

    Args:
        values: finite float32, C-contiguous.
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
    """
    v = arr.check_array("values", values, np.float32, (None, None), finite=True)
    if arr.use_torch(engine, v):
        t = arr.to_torch(v)
        order = torch.sort(t, dim=1, descending=True, stable=True).indices
        return arr.from_torch_like(v, order)
    return arr.like(v, _native.argsort_descending(arr.to_numpy(v)))
