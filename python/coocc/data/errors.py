"""The one error of the data layer, a file that is not what its format says; the
one-line message of an error however it arrived (a DataLoader worker wraps it); and how a
message names a value from a file without repeating it."""

from __future__ import annotations

from pathlib import Path
from typing import Any


class DataFormatError(ValueError):
    """A data file is missing a field, truncated, or holds values out of range.

    The message names the file and the field, so that a bad sample never silently
    becomes zeros and the user knows which file to look at.
    """

    def __init__(self, path: str | Path, field: str | None = None, problem: str = "") -> None:
        if field is None:  # one finished message, as a DataLoader worker re-raises it
            self.path, self.field = None, None
            super().__init__(str(path))
            return
        self.path = Path(path)
        self.field = field
        super().__init__(f"{self.path}: {field}: {problem}")


def error_line(e: Exception) -> str:
    """The message of one of coocc's errors. Raised in a DataLoader worker, it arrives
    wrapped in the worker's traceback: its last line is the original message."""
    text = str(e)
    if "Original Traceback" not in text:
        return text
    last = [line for line in text.splitlines() if line.strip()][-1]
    kind, sep, message = last.partition(": ")
    return message if sep and kind.endswith(("Error", "Exception")) else last


def describe(value: Any) -> str:
    """A value from a file, named for a message by its type and size, never its contents
    (which may be huge, or hold line breaks): ``a str of length 5``, ``a <f8 array of
    shape (3, 3)``, ``null``."""
    if value is None:
        return "null"
    kind = type(value).__name__
    if isinstance(value, (str, bytes, bytearray, list, tuple, dict)):
        return f"a {kind} of length {len(value)}"
    shape, dtype = getattr(value, "shape", None), getattr(value, "dtype", None)
    if isinstance(shape, tuple) and dtype is not None:  # a numpy array
        return f"a {dtype.str} array of shape {shape}"
    return f"a {kind}"
