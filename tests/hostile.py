"""Hostile inputs for the tests of what a data file may cause (docs/design.md §4, threat
model): a hand assembler for pickle programs, and a runner that executes one ``coocc``
command in a fresh process and reports its exit status, output and the resident memory
it added."""

from __future__ import annotations

import io
import json
import pickle
import struct
import subprocess
import sys
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# One process runs a batch of commands, each measured from a reset of the peak. A process
# that ran other work holds freed memory that a new allocation may reuse unseen, so the
# bound is loose on purpose: the blow-ups it guards against were gigabytes.
_DRIVER = """
import importlib, json, sys
from click.testing import CliRunner
from coocc.peak_memory import peak_mb, reset_peak
from coocc.cli import main
job = json.load(open(sys.argv[1]))
for module in job["preload"]:  # imported before any peak is measured
    importlib.import_module(module)
out = []
for args in job["batch"]:
    mark = reset_peak()
    res = CliRunner().invoke(main, args)
    out.append({"exit": res.exit_code, "output": res.output, "added_mb": peak_mb() - mark,
                "raised": None if isinstance(res.exception, SystemExit) or res.exception is None
                else type(res.exception).__name__})
    with open(sys.argv[2], "w") as f:
        json.dump(out, f)
"""


@dataclass(frozen=True)
class Outcome:
    exit_code: int
    output: str
    added_mb: float
    raised: str | None  # an exception that escaped the command's handling


def run_measured(
    batch: list[list[str]], scratch: Path, preload: tuple[str, ...] = (), timeout: float = 600
) -> list[Outcome]:
    """``coocc ARGS`` for each ARGS of ``batch``, in order, in one fresh Python process
    (killed after ``timeout`` s) that first imports the modules of ``preload`` (so that
    their import is not counted); a command that kills the process ends the batch there,
    and it and the rest are reported as ``raised="died"``."""
    todo, report = scratch / "batch.json", scratch / "outcomes.json"
    todo.write_text(json.dumps({"batch": batch, "preload": list(preload)}))
    report.unlink(missing_ok=True)
    proc = subprocess.run(
        [sys.executable, "-c", _DRIVER, str(todo), str(report)],
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    done = json.loads(report.read_text()) if report.exists() else []
    outcomes = [Outcome(d["exit"], d["output"], d["added_mb"], d["raised"]) for d in done]
    died = Outcome(proc.returncode, proc.stdout + proc.stderr, float("nan"), "died")
    return outcomes + [died] * (len(batch) - len(outcomes))


def one_error_line(outcome: Outcome) -> str:
    """The message of a command that failed as coocc's errors should: exit 1, one
    ``Error:`` line, no traceback."""
    assert outcome.raised is None, outcome
    assert outcome.exit_code == 1, outcome
    assert "Traceback" not in outcome.output, outcome.output
    lines = outcome.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), outcome.output[:2000]
    return lines[0]


# --- a pickle assembler -----------------------------------------------------------------


def text(s: str) -> bytes:
    """SHORT_BINUNICODE / BINUNICODE of ``s``."""
    raw = s.encode()
    if len(raw) < 256:
        return pickle.SHORT_BINUNICODE + bytes([len(raw)]) + raw
    return pickle.BINUNICODE + struct.pack("<I", len(raw)) + raw


def data(b: bytes) -> bytes:
    """BINBYTES of ``b``."""
    return pickle.BINBYTES + struct.pack("<I", len(b)) + b


def integer(n: int) -> bytes:
    """BININT, or LONG1 beyond 32 bits."""
    if -(2**31) <= n < 2**31:
        return pickle.BININT + struct.pack("<i", n)
    raw = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return pickle.LONG1 + bytes([len(raw)]) + raw


def glob(module: str, name: str) -> bytes:
    """GLOBAL ``module.name`` (protocol 2 spelling)."""
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def call(func: bytes, *args: bytes) -> bytes:
    """``func(*args)`` through MARK ... TUPLE REDUCE."""
    return func + pickle.MARK + b"".join(args) + pickle.TUPLE + pickle.REDUCE


def tup(*items: bytes) -> bytes:
    return pickle.MARK + b"".join(items) + pickle.TUPLE


NONE = pickle.NONE
FALSE = pickle.NEWFALSE
TRUE = pickle.NEWTRUE


def dtype(typestr: str, state: bytes | None = None) -> bytes:
    """``numpy.dtype(typestr, False, True)``, with ``state`` BUILt onto it."""
    out = call(glob("numpy", "dtype"), text(typestr), FALSE, TRUE)
    return out + (state + pickle.BUILD if state is not None else b"")


def dtype_state(order: str = "<", names: bytes = NONE, fields: bytes = NONE,
                elsize: int = -1, alignment: int = -1, flags: int = 0) -> bytes:  # fmt: skip
    return tup(integer(3), text(order), NONE, names, fields, integer(elsize),
               integer(alignment), integer(flags))  # fmt: skip


def ndarray(dt: bytes, shape: tuple[int, ...], raw: bytes) -> bytes:
    """numpy's own pickle of an array: ``_reconstruct`` then BUILD of its state."""
    empty = call(glob("numpy.core.multiarray", "_reconstruct"), glob("numpy", "ndarray"),
                 tup(integer(0)), data(b"b"))  # fmt: skip
    state = tup(integer(1), tup(*(integer(n) for n in shape)), dt, FALSE, data(raw))
    return empty + state + pickle.BUILD


def program(body: bytes) -> bytes:
    """A protocol-2 pickle whose value is ``body``."""
    return pickle.PROTO + b"\x02" + body + pickle.STOP


def infos_with(value: bytes) -> bytes:
    """``{"infos": [value]}``: an old-layout info file whose one entry is ``value``."""
    return program(
        pickle.EMPTY_DICT + text("infos") + pickle.EMPTY_LIST + value + pickle.APPEND
        + pickle.SETITEM
    )  # fmt: skip


# --- files of the datasets' formats ------------------------------------------------------


def png_header(width: int, height: int) -> bytes:
    """A PNG that claims ``width`` × ``height`` pixels and holds none (a decoder would
    allocate the claimed size; a header read costs nothing)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b""))
            + chunk(b"IEND", b""))  # fmt: skip


def npy_header(shape: tuple[int, ...], descr: str = "<u1") -> bytes:
    """A version-1 .npy header claiming ``shape`` of ``descr`` (followed by no data)."""
    header = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


def npz(members: dict[str, bytes], method: int = zipfile.ZIP_DEFLATED) -> bytes:
    """An .npz archive whose ``name.npy`` members hold the given bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as z:
        for name, raw in members.items():
            z.writestr(f"{name}.npy", raw)
    return buf.getvalue()


def npy_bytes(array: object) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


def patch_central(archive: bytes, field_offset: int, value: int) -> bytes:
    """``archive`` with a 2-byte field of every central-directory entry set to ``value``
    (8: the flag bits, 10: the compression method)."""
    out = bytearray(archive)
    at = out.find(b"PK\x01\x02")
    while at >= 0:
        out[at + field_offset : at + field_offset + 2] = struct.pack("<H", value)
        at = out.find(b"PK\x01\x02", at + 4)
    return bytes(out)


def corrupt_first_member(archive: bytes) -> bytes:
    """``archive`` with the middle of its first member's compressed data overwritten."""
    out = bytearray(archive)
    name_len, extra_len = struct.unpack("<HH", out[26:30])
    size = struct.unpack("<I", out[18:22])[0]
    start = 30 + name_len + extra_len + size // 3
    out[start : start + 16] = b"\xff" * 16
    return bytes(out)


def sparse_file(path: Path, size: int) -> Path:
    """A file of ``size`` zero bytes that takes no disk (a hole)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        f.truncate(size)
    return path
