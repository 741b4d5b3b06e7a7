"""Small helpers shared by the format modules: checked reads, and the atomic writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coocc.atomic import write_bytes_atomic as write_atomic
from coocc.data.errors import DataFormatError

__all__ = ["read_bytes", "read_records", "save_npy_atomic", "write_atomic"]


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


def save_npy_atomic(path: str | Path, array: np.ndarray) -> None:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    write_atomic(path, buf.getvalue())
