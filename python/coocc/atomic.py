"""Atomic file writes: a crash, kill or full disk never leaves half a file where a good
one was. Every writer of coocc (checkpoints, run side files, indexes, dataset files,
predictions) goes through :func:`replace_atomic`.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO


def replace_atomic(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Calls ``write`` on a temporary file beside ``path`` (``.NAME.XXXX.tmp``), fsyncs it
    and renames it over ``path`` (mode as for a new file under the umask); the temp file
    is removed if anything fails."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 would hide the run from others
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        if e.filename is None:  # a write or fsync error (a full disk) names no file: this one
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def replace_atomic_by_path(path: Path, write: Callable[[Path], object]) -> None:
    """As :func:`replace_atomic`, for a writer that opens the file itself (a library that
    takes a path, not a file object): ``write`` is given the temporary path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename is None:  # a write error (a full disk) names no file: this one
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _umask() -> int:
    """The process's umask, read without changing it where Linux reports it."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    """Makes a rename in ``folder`` durable (POSIX; a no-op where folders cannot be
    opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_files(path: str | Path) -> list[Path]:
    """The temporary files an atomic write of ``path`` leaves behind if the process is
    killed before its rename (``.NAME.XXXX.tmp`` beside it)."""
    path = Path(path)
    return sorted(path.parent.glob(f".{path.name}.*.tmp"))


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` atomically."""
    replace_atomic(Path(path), lambda f: f.write(data))


def write_text_atomic(path: str | Path, text: str) -> None:
    """Writes ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes_atomic(path, text.encode())


def check_writable(path: str | Path, *, directory: bool) -> None:
    """Raises the OSError that writing ``path`` would meet, before any work is done:
    a file where a folder is needed on the way, or no permission to create it. Creates
    nothing. ``directory``: ``path`` is a folder to write into (else a file to write)."""
    import errno

    p = Path(path).absolute()
    if p.exists():
        if directory and not p.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, "not a folder", str(p))
        if not directory and p.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(p))
        target = p if directory else p.parent
    else:
        target = p.parent
        while not target.exists():
            target = target.parent
        if not target.is_dir():
            raise NotADirectoryError(
                errno.ENOTDIR, "a file stands where a folder is needed", str(target)
            )
    if not os.access(target, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, "no permission to write here", str(target))
