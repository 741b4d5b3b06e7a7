"""Checkpoints: written atomically (temp file in the same folder, fsync, rename), so a
crash or kill never leaves a half-written file in place of a good one; read with
``weights_only=True``, so loading never unpickles arbitrary objects.

A checkpoint is a dict of tensors, numbers, strings and nested dicts/lists of those:
``model``, ``optimizer``, ``scheduler``, ``scaler`` state dicts, ``rng`` (torch CPU and
CUDA generator states), ``progress`` (epoch, batch within the epoch, global step, best
score) and ``config`` (the full configuration as JSON).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: the message names the file and the reason."""


def save_atomic(state: dict[str, Any], path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for corrupt or unsafe files
        raise CheckpointError(f"{path}: not a readable coocc checkpoint ({e})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise CheckpointError(f"{path}: no 'model' entry; not a coocc checkpoint")
    return state


def load_model_state(model: nn.Module, state: dict[str, Any], path: str | Path) -> None:
    """Loads ``state["model"]`` strictly, turning key and shape mismatches into one message
    that says which preset the checkpoint came from."""
    expected = model.state_dict()
    got: dict[str, torch.Tensor] = state["model"]
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    shapes = [
        f"{k}: checkpoint {tuple(got[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in got and got[k].shape != v.shape
    ]
    if missing or unexpected or shapes:
        import json

        source = "unknown"
        if isinstance(state.get("config"), str):
            source = json.loads(state["config"]).get("name", "unknown")
        parts = []
        if shapes:
            parts.append(f"{len(shapes)} shape mismatch(es), e.g. {'; '.join(shapes[:3])}")
        if missing:
            parts.append(f"{len(missing)} missing key(s), e.g. {missing[:3]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s), e.g. {unexpected[:3]}")
        raise CheckpointError(
            f"{path}: the checkpoint (config {source!r}) does not fit this model: "
            + "; ".join(parts)
            + ". Use the config the checkpoint was trained with."
        )
    model.load_state_dict(got)


def rng_state() -> dict[str, Any]:
    out: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
