"""Reading files written by ``torch.save`` without running code from them.

``torch.load(weights_only=True)`` refuses anything but tensors and plain containers;
its error message then suggests ``weights_only=False``, which would run the file's code.
:func:`load_plain` never passes that on: it says what is wrong in one line.
"""

from __future__ import annotations

import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch


class UnreadableTorchFileError(ValueError):
    """The file is not a plain ``torch.save`` archive; the message says why, in one line."""


def load_plain(path: Path, *, allowed: Sequence[Any] = ()) -> Any:
    """The object in ``path``, loaded to the CPU with ``weights_only=True``; ``allowed``
    adds classes and functions the unpickler may use (``torch.serialization.safe_globals``:
    each must be one that builds plain values, never one that runs code)."""
    try:
        with torch.serialization.safe_globals(list(allowed)):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for corrupt or unsafe files
        text = str(e)
        if isinstance(e, pickle.UnpicklingError) or "weights" in text.lower():
            raise UnreadableTorchFileError(
                "it holds objects other than tensors; refused, since loading it could run "
                "code from the file"
            ) from None
        reason = text.splitlines()[0][:200] if text else type(e).__name__
        raise UnreadableTorchFileError(f"not a readable torch file ({reason})") from None
