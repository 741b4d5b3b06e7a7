"""Small helpers shared by the format modules: checked reads and atomic writes."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from coocc.data.errors import DataFormatError


def read_bytes(path: str | Path, field: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise DataFormatError(p, field, "file not found")
    return p.read_bytes()


def read_records(path: str | Path, field: str, dtype: np.dtype, width: int) -> np.ndarray:
    """(n, width) records of ``dtype``; a length that is not a whole number of records is
    a truncated file."""
    raw = read_bytes(path, field)
    record = np.dtype(dtype).itemsize * width
    if len(raw) % record:
        raise DataFormatError(
            path, field, f"{len(raw)} bytes is not a whole number of {record}-byte records"
        )
    return np.frombuffer(raw, dtype=dtype).reshape(-1, width).copy()


def write_atomic(path: str | Path, data: bytes) -> None:
    """Writes to a temporary file beside ``path`` and renames it: never half a file."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_npy_atomic(path: str | Path, array: np.ndarray) -> None:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    write_atomic(path, buf.getvalue())
