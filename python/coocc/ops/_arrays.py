"""Checking and converting the arrays handed to the kernels.

One place decides what the kernels accept (numpy arrays or torch tensors of an exact
dtype and shape, C-contiguous, finite where coordinates are expected) and raises a
``TypeError`` or :class:`InvalidArgumentError` (a ``ValueError``) that names the
argument otherwise. Nothing here copies a
valid input: CPU tensors are viewed as numpy arrays sharing their memory.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, TypeAlias, TypeVar

import numpy as np
import numpy.typing as npt
import torch

from coocc._native import InvalidArgumentError, RequestTooLargeError

__all__ = ["InvalidArgumentError", "RequestTooLargeError"]

Array: TypeAlias = npt.NDArray[Any] | torch.Tensor

#: The array type of one call: every output has the kind (numpy or tensor) of the input.
ArrayT = TypeVar("ArrayT", npt.NDArray[Any], torch.Tensor)

_TORCH_DTYPES = {
    np.dtype(np.float32): torch.float32,
    np.dtype(np.int64): torch.int64,
    np.dtype(np.int32): torch.int32,
    np.dtype(np.uint8): torch.uint8,
}


def is_tensor(x: object) -> bool:
    return isinstance(x, torch.Tensor)


def describe_dtype(x: Array) -> str:
    return str(x.dtype).removeprefix("torch.")


def check_array(
    name: str,
    x: object,
    dtype: type[np.generic],
    shape: Sequence[int | None],
    *,
    finite: bool = False,
) -> Array:
    """Checks type, dtype, shape (``None`` = any size) and contiguity of ``x``.

    Raises:
        TypeError: ``x`` is not an array/tensor, or has the wrong dtype.
        InvalidArgumentError: wrong shape, not C-contiguous, or (``finite=True``) NaN/inf values.
    """
    if not isinstance(x, np.ndarray | torch.Tensor):
        raise TypeError(
            f"argument '{name}': expected a numpy array or torch tensor, got {type(x).__name__}"
        )
    want = np.dtype(dtype)
    ok = x.dtype == _TORCH_DTYPES[want] if isinstance(x, torch.Tensor) else x.dtype == want
    if not ok:
        raise TypeError(
            f"argument '{name}': expected dtype {want.name}, got {describe_dtype(x)} "
            f"(convert with .astype(numpy.{want.name}) or .to(torch.{want.name}))"
        )
    got = tuple(x.shape)
    mismatch = len(got) != len(shape) or any(
        w is not None and g != w for g, w in zip(got, shape, strict=True)
    )
    if mismatch:
        pretty = ", ".join("n" if w is None else str(w) for w in shape)
        raise InvalidArgumentError(f"argument '{name}': expected shape ({pretty}), got {got}")
    contiguous = x.is_contiguous() if isinstance(x, torch.Tensor) else x.flags.c_contiguous
    if not contiguous:
        raise InvalidArgumentError(
            f"argument '{name}': array must be C-contiguous "
            "(use numpy.ascontiguousarray or tensor.contiguous())"
        )
    if finite:
        bad = (
            not bool(torch.isfinite(x).all())
            if isinstance(x, torch.Tensor)
            else not bool(np.isfinite(x).all())
        )
        if bad:
            raise InvalidArgumentError(f"argument '{name}': contains NaN or infinite values")
    return x


def check_batch_ids(name: str, ids: object, n: int) -> Array:
    """Batch ids: int64 of length ``n``, all >= 0."""
    arr = check_array(name, ids, np.int64, (None,))
    if arr.shape[0] != n:
        raise InvalidArgumentError(
            f"argument '{name}': length {arr.shape[0]} does not match {n} points"
        )
    if arr.shape[0] and int(arr.min()) < 0:
        raise InvalidArgumentError(f"argument '{name}': ids must be >= 0")
    return arr


def same_kind(name: str, reference_name: str, x: Array, reference: Array) -> None:
    """Arrays of one call must all be numpy or all be tensors on one device."""
    if is_tensor(x) != is_tensor(reference):
        raise TypeError(f"argument '{name}': mixes numpy and torch inputs with '{reference_name}'")
    if (
        isinstance(x, torch.Tensor)
        and isinstance(reference, torch.Tensor)
        and x.device != reference.device
    ):
        raise InvalidArgumentError(
            f"argument '{name}': on {x.device}, but '{reference_name}' is on {reference.device}"
        )


def to_numpy(x: Array) -> npt.NDArray[Any]:
    """A numpy view of a CPU tensor (shared memory) or the array itself."""
    if isinstance(x, torch.Tensor):
        return x.detach().numpy()
    return x


def to_torch(x: Array) -> torch.Tensor:
    return x if isinstance(x, torch.Tensor) else torch.from_numpy(x)


def check_positive_int(name: str, value: object, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"argument '{name}': expected an int, got {type(value).__name__}")
    if value < minimum:
        raise InvalidArgumentError(f"argument '{name}': must be >= {minimum}, got {value}")
    return int(value)


def check_float(name: str, value: object, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"argument '{name}': expected a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidArgumentError(f"argument '{name}': must be finite, got {v}")
    if positive and v <= 0:
        raise InvalidArgumentError(f"argument '{name}': must be > 0, got {v}")
    return v


def check_floats(name: str, values: object, n: int) -> tuple[float, ...]:
    if isinstance(values, int | float):
        values = (values,) * n if n == 3 else (values,)
    try:
        seq = [float(v) for v in values]  # type: ignore[attr-defined]
    except TypeError:
        raise TypeError(f"argument '{name}': expected {n} numbers") from None
    if len(seq) != n:
        raise InvalidArgumentError(f"argument '{name}': expected {n} numbers, got {len(seq)}")
    if not all(math.isfinite(v) for v in seq):
        raise InvalidArgumentError(f"argument '{name}': every entry must be finite, got {seq}")
    return tuple(seq)


def check_range(name: str, values: object) -> tuple[float, float, float, float, float, float]:
    """``[x_lo, y_lo, z_lo, x_hi, y_hi, z_hi]`` with hi > lo per axis."""
    r = check_floats(name, values, 6)
    for a in range(3):
        if r[a + 3] <= r[a]:
            raise InvalidArgumentError(
                f"argument '{name}': axis {a} upper bound {r[a + 3]} must exceed lower bound {r[a]}"
            )
    return (r[0], r[1], r[2], r[3], r[4], r[5])
