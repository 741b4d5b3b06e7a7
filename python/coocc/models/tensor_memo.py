"""A small memo for a pure function of tensors: the results of the last few calls, given
again when a call's tensors are the same ones unchanged or equal to them."""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from typing import Generic, NamedTuple, TypeVar

import torch

T = TypeVar("T")


class _Entry(NamedTuple):
    key: tuple[torch.Tensor, ...]
    versions: tuple[int, ...]
    extra: Hashable
    value: object
    value_version: int | None


def _same(kept: torch.Tensor, version: int, t: torch.Tensor) -> bool:
    if kept._version != version:  # changed in place since: its value no longer holds
        return False
    if kept.shape != t.shape or kept.dtype != t.dtype or kept.device != t.device:
        return False
    if kept.data_ptr() == t.data_ptr() and kept.stride() == t.stride():
        return True  # the same memory, unchanged (it shares kept's version counter)
    return torch.equal(kept, t)


class TensorMemo(Generic[T]):
    """Up to ``capacity`` entries (the oldest dropped first), each a key (tensors and a
    hashable extra) and its value. Key tensors are kept by detached reference with their
    version counters: the same memory unchanged is a hit without reading it, an equal copy
    (same shape, dtype, device and values) a hit after comparing, and a key changed in
    place since a miss, as is a tensor value changed in place."""

    def __init__(self, capacity: int = 1) -> None:
        if capacity < 1:
            raise ValueError(f"argument 'capacity': {capacity} is not at least 1")
        self.capacity = capacity
        self._entries: list[_Entry] = []

    def get(self, tensors: Sequence[torch.Tensor], extra: Hashable = None) -> T | None:
        """The value stored for these tensors and ``extra``, or None."""
        for e in self._entries:
            if e.extra != extra or len(e.key) != len(tensors):
                continue
            if not all(_same(k, v, t) for k, v, t in zip(e.key, e.versions, tensors, strict=True)):
                continue
            if isinstance(e.value, torch.Tensor) and e.value._version != e.value_version:
                continue  # a caller changed the value in place
            return e.value  # type: ignore[return-value]
        return None

    def put(self, tensors: Sequence[torch.Tensor], value: T, extra: Hashable = None) -> T:
        """Keeps ``value`` for these tensors and ``extra`` and returns it."""
        key = tuple(t.detach() for t in tensors)
        version = value._version if isinstance(value, torch.Tensor) else None
        self._entries.append(_Entry(key, tuple(k._version for k in key), extra, value, version))
        del self._entries[: -self.capacity]
        return value

    def clear(self) -> None:
        self._entries.clear()
