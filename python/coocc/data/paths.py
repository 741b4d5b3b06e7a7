"""Containment of the paths a data file names (docs/design.md §4, threat model).

An index or an info file names the files of a dataset by relative paths. A hostile one
could name ``../../etc/shadow`` or a symlink that leads out of the dataset, and have a
reader open it, render it, or report its size. Every such path is checked twice: by its
text (:func:`leads_out`: no absolute path, drive or ``..`` that climbs above the start)
when the file is read in, and by where it resolves (:func:`inside`, symlinks followed)
before its target is opened. Neither check looks at whether the target exists, so the
error says nothing about files outside.
"""

from __future__ import annotations

import os
import posixpath
from pathlib import Path

from coocc.data.errors import DataFormatError


def leads_out(rel: str) -> bool:
    """Whether the relative path ``rel`` (any separators) is absolute, names a drive, or
    climbs above its start."""
    text = rel.replace("\\", "/")
    if not text or text.startswith("/") or (len(text) > 1 and text[1] == ":") or "\0" in text:
        return True
    normal = posixpath.normpath(text)
    return normal == ".." or normal.startswith("../")


def inside(real_root: Path, path: Path) -> bool:
    """Whether ``path`` resolves (symlinks followed, existing or not) to ``real_root``
    (itself resolved) or below it."""
    real = os.path.realpath(path)
    base = str(real_root).rstrip(os.sep)
    return real == base or real.startswith(base + os.sep)


def contained(root: Path, rel: str, source: Path, field: str) -> Path:
    """``root / rel`` once it is known to stay inside ``root``; a DataFormatError naming
    ``source`` (the file that names the path) and ``field`` otherwise."""
    if leads_out(rel) or not inside(Path(os.path.realpath(root)), root / rel):
        raise DataFormatError(source, field, f"leads outside {root} (symlinks followed): refused")
    return root / rel
