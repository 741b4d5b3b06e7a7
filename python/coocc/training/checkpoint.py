"""Checkpoints: written atomically (temp file in the same folder, fsync, rename), so a
crash or kill never leaves a half-written file in place of a good one; read with
``weights_only=True``, so loading never unpickles arbitrary objects.

A checkpoint is a dict of tensors, numbers, strings and nested dicts/lists of those:
``model``, ``optimizer``, ``scheduler``, ``scaler`` state dicts, ``rng`` (torch CPU and
CUDA generator states), ``progress`` (epoch, batch within the epoch, global step, best
score) and ``config`` (the full configuration as JSON). :func:`save_atomic` adds
``digest``, a SHA-256 over everything else (:func:`digest`), which :func:`load` checks:
torch does not verify the archive's CRCs, so without it a changed byte inside a tensor
would load silently.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from coocc.atomic import replace_atomic
from coocc.torch_files import UnreadableTorchFileError, load_plain

DIGEST_KEY = "digest"
_DIGEST_PREFIX = "sha256:"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: the message names the file and the reason."""


def digest(state: dict[str, Any]) -> str:
    """``"sha256:HEX"`` over ``state`` without its ``digest`` entry. The state is walked in
    a fixed order (dict keys sorted); each tensor contributes its name (its path in the
    state), dtype, shape and bytes, every other value a canonical JSON of it."""
    h = hashlib.sha256()
    _feed(h, "", {k: v for k, v in state.items() if k != DIGEST_KEY})
    return _DIGEST_PREFIX + h.hexdigest()


def _feed(h: Any, name: str, obj: Any) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach()
        if t.layout != torch.strided:
            t = t.to_dense()
        t = t.cpu().contiguous()
        h.update(f"tensor {name} {t.dtype} {tuple(t.shape)}\n".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().data)
    elif isinstance(obj, dict):
        h.update(f"dict {name} {len(obj)}\n".encode())
        for k in sorted(obj, key=lambda k: (type(k).__name__, repr(k))):
            _feed(h, f"{name}/{k!r}", obj[k])
    elif isinstance(obj, list | tuple):
        h.update(f"list {name} {len(obj)}\n".encode())
        for i, v in enumerate(obj):
            _feed(h, f"{name}[{i}]", v)
    else:
        value = json.dumps(obj, sort_keys=True, default=repr)
        h.update(f"value {name} {value}\n".encode())


def save_atomic(state: dict[str, Any], path: str | Path) -> None:
    """Saves ``state`` with its :func:`digest` under ``"digest"`` (an existing ``digest``
    entry is replaced; ``state`` itself is not changed)."""
    full = {**state, DIGEST_KEY: digest(state)}
    path = Path(path)
    try:
        replace_atomic(path, lambda f: torch.save(full, f))
    except RuntimeError as e:  # torch reports a failed write (e.g. a full disk) this way
        import errno
        import shutil

        free = shutil.disk_usage(path.parent).free
        if free < 64 << 20:
            raise OSError(errno.ENOSPC, "no space left on the device", str(path)) from None
        raise CheckpointError(
            f"{path}: writing the checkpoint failed ({str(e).splitlines()[0][:200]}); "
            "the previous file is kept"
        ) from None


def load(path: str | Path) -> dict[str, Any]:
    """The checkpoint's dict, its digest checked and removed. A checkpoint without a
    digest (written before checkpoints carried one) loads without a content check."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = load_plain(path)
    except UnreadableTorchFileError as e:
        raise CheckpointError(f"{path}: not a readable coocc checkpoint: {e}") from None
    if not isinstance(state, dict) or "model" not in state:
        raise CheckpointError(f"{path}: no 'model' entry; not a coocc checkpoint")
    if DIGEST_KEY in state:
        stored = state.pop(DIGEST_KEY)
        if not isinstance(stored, str) or not stored.startswith(_DIGEST_PREFIX):
            raise CheckpointError(f"{path}: unknown digest {stored!r}; not a coocc checkpoint")
        if digest(state) != stored:
            raise CheckpointError(f"{path}: contents do not match their digest (corrupted)")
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
