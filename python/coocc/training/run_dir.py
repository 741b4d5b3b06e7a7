"""The files of a run directory that outlive one process: the lock that keeps a second
run out, and ``metrics.jsonl``, cut back to whole records on resume."""

from __future__ import annotations

import fcntl
import json
import math
import os
import socket
from pathlib import Path
from typing import Any

from coocc.atomic import write_text_atomic
from coocc.config import ConfigError


class RunDirInUseError(ConfigError):
    """Another run holds the lock of the run directory; the message names its pid and
    host."""


class RunDirLock:
    """An exclusive ``flock`` on ``OUT/.lock`` (which then holds ``{"pid", "host"}``),
    taken without waiting. The lock goes with the file descriptor, so a killed run never
    leaves it held; the file itself stays."""

    def __init__(self, out: Path, option: str = "--out") -> None:
        self.path = out / ".lock"
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _lock_holder(fd)
            os.close(fd)
            raise RunDirInUseError(
                f"{out} is in use by {holder}; wait for that run to end or pass another {option}"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode())
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)  # no stale holder for a reader that races the next run
        finally:
            os.close(fd)  # releases the flock


def _lock_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0))
        return f"pid {int(info['pid'])} (host {info['host']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"  # it has locked the file but not yet written to it


class JsonlLog:
    """metrics.jsonl, appended per record. On resume the file is rewritten (atomically)
    with only its complete, parseable records at or before the checkpoint's step, so it
    reads as one uninterrupted run; ``dropped`` counts the lines that were incomplete (a
    kill or a full disk in the middle of an append) or unreadable."""

    def __init__(self, path: Path, keep_until_step: int | None) -> None:
        self.path = path
        self.dropped = 0
        if keep_until_step is not None and path.is_file():
            lines = path.read_text(errors="replace").split("\n")
            if lines[-1]:
                self.dropped += 1  # the last line has no newline: an append cut short
            kept = []
            for line in lines[:-1]:
                if not line.strip():
                    continue
                record = _parse_record(line)
                if record is None:
                    self.dropped += 1
                elif _step_of(record) <= keep_until_step:
                    kept.append(line)
            write_text_atomic(path, "".join(f"{line}\n" for line in kept))
        elif keep_until_step is None:
            path.write_text("")

    def write(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")


def _parse_record(line: str) -> dict[str, Any] | None:
    try:
        record = json.loads(line)
    except ValueError:
        return None
    return record if isinstance(record, dict) else None


def _step_of(record: dict[str, Any]) -> float:
    step = record.get("step", 0)
    return step if isinstance(step, int | float) else math.inf


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The records of a metrics.jsonl; a last line still being written (no newline, not
    yet parseable) is left out."""
    text = Path(path).read_text()
    lines = text.split("\n")
    partial = lines.pop()
    records = [json.loads(line) for line in lines if line.strip()]
    if partial.strip() and (record := _parse_record(partial)) is not None:
        records.append(record)
    return records
