"""The one path from a public op to an engine.

Every op in :mod:`coocc.ops` validates its arguments first (:mod:`coocc.ops._arrays`),
then calls :func:`dispatch`, which picks the engine, hands the arrays over in the form
that engine takes (numpy views for Rust, tensors for the torch twin) and builds the op's
result dataclass by field name. Both engines therefore see the same, already checked
input and return the same typed result, as numpy arrays for numpy input and tensors for
tensor input.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, TypeVar, cast

import numpy as np
import torch

from coocc.ops import _arrays as arr

ENGINES = ("auto", "native", "torch")


if TYPE_CHECKING:
    from _typeshed import DataclassInstance

R = TypeVar("R", bound="DataclassInstance")


def use_torch(engine: str, *arrays: arr.Array | None) -> bool:
    """Whether to run the torch twin: forced, or any input is a non-CPU tensor."""
    if engine not in ENGINES:
        raise arr.InvalidArgumentError(
            f"argument 'engine': unknown engine {engine!r}; choose 'auto', 'native' or 'torch'"
        )
    on_device = any(isinstance(a, torch.Tensor) and a.device.type != "cpu" for a in arrays)
    if engine == "native" and on_device:
        raise arr.InvalidArgumentError("argument 'engine': 'native' runs on CPU arrays only")
    return engine == "torch" or (engine == "auto" and on_device)


def dispatch(
    result: type[R],
    engine: str,
    arrays: Mapping[str, arr.Array | None],
    *,
    native: Callable[..., object],
    twin: Callable[..., DataclassInstance],
    **params: object,
) -> R:
    """Runs one op on the engine ``engine`` selects for ``arrays``.

    Args:
        result: the op's frozen result dataclass; the native result carries an
            attribute of the same name for each of its fields.
        engine: "auto" (Rust for numpy/CPU tensors, the twin for other devices),
            "native" or "torch".
        arrays: the op's array arguments by keyword (validated; ``None`` = not given).
            The first one decides the kind of the outputs (numpy or tensor).
        native: the Rust function in :mod:`coocc._native`.
        twin: the torch twin, taking the same keywords and returning ``result`` (of tensors).
        params: the op's other (validated) keyword arguments, passed to both engines.
    """
    given = [a for a in arrays.values() if a is not None]
    reference = given[0]
    if use_torch(engine, *given):
        out = twin(
            **{k: None if a is None else arr.to_torch(a) for k, a in arrays.items()}, **params
        )
        if isinstance(reference, torch.Tensor):
            return cast(R, out)
        converted = {
            f.name: getattr(out, f.name).cpu().numpy()
            for f in dataclasses.fields(out)
            if isinstance(getattr(out, f.name), torch.Tensor)
        }
        return cast(R, dataclasses.replace(out, **converted))
    raw = native(**{k: None if a is None else arr.to_numpy(a) for k, a in arrays.items()}, **params)
    as_tensor = isinstance(reference, torch.Tensor)
    fields = {}
    for f in dataclasses.fields(result):
        value = getattr(raw, f.name)
        if as_tensor and isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        fields[f.name] = value
    return result(**fields)
