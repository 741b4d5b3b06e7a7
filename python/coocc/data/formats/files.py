"""The checked file helpers every reader and writer of a dataset format uses (the format
modules, the synthetic writers, predictions): reads whose size is checked against the
format before anything is read (a hostile file cannot ask for more memory than its
format allows), ``.npy`` / ``.npz`` arrays read member by member with their headers
checked first, and the atomic writer."""

from __future__ import annotations

import io
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import IO

import numpy as np

from coocc.atomic import write_bytes_atomic as write_atomic
from coocc.data.errors import DataFormatError

__all__ = [
    "read_bytes", "read_npy", "read_npz", "read_records", "save_npy_atomic", "write_atomic",
]  # fmt: skip

# numpy's own limit on a .npy header (np.load's max_header_size default).
_MAX_NPY_HEADER = 10_000
_KIND_WORDS = {"b": "bool", "i": "int", "u": "uint", "f": "float"}


def _size(path: Path, field: str) -> int:
    if not path.is_file():  # also refuses devices and pipes (/dev/zero is no file)
        raise DataFormatError(path, field, "file not found")
    return path.stat().st_size


def read_bytes(path: str | Path, field: str, max_bytes: int) -> bytes:
    """The whole file, which may hold at most ``max_bytes`` (checked before reading)."""
    p = Path(path)
    size = _size(p, field)
    if size > max_bytes:
        raise DataFormatError(p, field, f"{size} bytes, more than this format's {max_bytes}")
    return p.read_bytes()


def read_records(
    path: str | Path, field: str, dtype: np.dtype, width: int, max_records: int
) -> np.ndarray:
    """(n, width) records of ``dtype``, n ≤ ``max_records``; the file's size is checked
    (a whole number of records, not too many) before it is read. A length that is not a
    whole number of records is a truncated file."""
    p = Path(path)
    size = _size(p, field)
    record = np.dtype(dtype).itemsize * width
    if size % record:
        raise DataFormatError(
            p, field, f"{size} bytes is not a whole number of {record}-byte records"
        )
    if size // record > max_records:
        raise DataFormatError(
            p, field, f"{size // record} records, more than this format's {max_records}"
        )
    return np.fromfile(p, dtype=dtype).reshape(-1, width)


def _npy(f: IO[bytes], size: int, path: Path, field: str, kinds: str, max_bytes: int) -> np.ndarray:
    """One ``.npy`` stream of ``size`` bytes: its header checked (a plain ``kinds`` dtype,
    at most ``max_bytes`` of data, exactly the bytes that follow) before the data is
    read."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f, _MAX_NPY_HEADER)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f, _MAX_NPY_HEADER)
        else:
            raise ValueError(f"unknown .npy version {version}")
    except (ValueError, EOFError, OSError, SyntaxError) as e:
        raise DataFormatError(path, field, f"not a readable .npy array ({str(e)[:80]})") from None
    if dtype.hasobject:
        raise DataFormatError(
            path, field, "holds a pickled (object) array; only plain arrays are read"
        )
    if dtype.fields is not None or dtype.kind not in kinds:
        words = ", ".join(_KIND_WORDS[k] for k in kinds)
        raise DataFormatError(path, field, f"dtype {dtype.str}; expected {words}")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    nbytes = count * dtype.itemsize
    if nbytes > max_bytes:
        raise DataFormatError(
            path, field, f"shape {shape} of {dtype.str} holds {nbytes} bytes, more than "
            f"this format's {max_bytes}",
        )  # fmt: skip
    if size - f.tell() != nbytes:
        raise DataFormatError(
            path, field, f"its header says {nbytes} bytes of data, the file holds "
            f"{size - f.tell()} (truncated or padded)",
        )  # fmt: skip
    raw = f.read(nbytes)
    if len(raw) != nbytes:
        raise DataFormatError(path, field, "truncated")
    flat = np.frombuffer(raw, dtype=dtype)
    return flat.reshape(shape, order="F" if fortran else "C")


def read_npy(path: str | Path, field: str, kinds: str, max_bytes: int) -> np.ndarray:
    """One ``.npy`` array (never a pickle) of a dtype of ``kinds`` (numpy kind letters),
    its header checked against ``max_bytes`` before the data is read."""
    p = Path(path)
    size = _size(p, field)
    with p.open("rb") as f:
        if f.read(4) == b"PK\x03\x04":
            raise DataFormatError(p, field, "not a readable .npy array (an .npz archive)")
        f.seek(0)
        return _npy(f, size, p, field, kinds, max_bytes)


def write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    """A compressed ``.npz`` of ``arrays``, written atomically."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    write_atomic(path, buf.getvalue())


def read_npz(
    path: str | Path, field: str, members: Iterable[tuple[str, str]], max_bytes: int
) -> dict[str, np.ndarray]:
    """The named members of an ``.npz`` (``(name, kinds)`` pairs; the others are never
    read), each checked as :func:`read_npy` checks a file. A member that is missing is
    left out of the result; an encrypted one, one of an unknown compression or a corrupt
    one is a DataFormatError."""
    p = Path(path)
    _size(p, field)
    with p.open("rb") as f:
        if f.read(6) == b"\x93NUMPY":
            raise DataFormatError(p, field, "a single .npy array; expected an .npz")
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(p) as z:
            names = set(z.namelist())
            for name, kinds in members:
                member = f"{name}.npy"
                if member not in names:
                    continue
                info = z.getinfo(member)
                where = name
                if info.flag_bits & 0x1:
                    raise DataFormatError(p, where, "encrypted")
                if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise DataFormatError(
                        p, where, f"compression method {info.compress_type} (numpy writes "
                        "stored or deflated members)",
                    )  # fmt: skip
                if info.file_size > max_bytes + _MAX_NPY_HEADER:
                    raise DataFormatError(
                        p, where, f"{info.file_size} bytes, more than this format's {max_bytes}"
                    )
                with z.open(info) as f:
                    out[name] = _npy(f, info.file_size, p, where, kinds, max_bytes).copy()
    except DataFormatError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError,
            NotImplementedError, ValueError) as e:  # fmt: skip
        raise DataFormatError(
            p, field, f"not a readable .npz ({type(e).__name__}: {str(e)[:80]})"
        ) from None
    return out


def save_npy_atomic(path: str | Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    write_atomic(path, buf.getvalue())
