"""The peak resident memory a piece of work adds, on Linux.

``ru_maxrss`` survives ``execve`` (a child started by a large process reports the
parent's peak) and never goes down, so the high-water mark is reset through
``/proc/self/clear_refs`` once the inputs exist, and ``VmHWM`` read afterwards.
"""

from __future__ import annotations

import re
from pathlib import Path

_STATUS = Path("/proc/self/status")


def _status_mb(field: str) -> float:
    match = re.search(rf"^{field}:\s+(\d+) kB", _STATUS.read_text(), re.MULTILINE)
    if match is None:
        raise RuntimeError(f"/proc/self/status has no {field} (memory probes need Linux)")
    return int(match.group(1)) / 1024


def reset_peak() -> float:
    """Resets the peak to the current resident memory and returns that mark (MB)."""
    Path("/proc/self/clear_refs").write_text("5")
    # The mark the kernel set, not a second VmRSS read, which may already differ.
    return _status_mb("VmHWM")


def peak_mb() -> float:
    """The peak resident memory since the last :func:`reset_peak` (MB). The kernel
    folds the current RSS into VmHWM lazily, so the larger of the two is the peak."""
    return max(_status_mb("VmHWM"), _status_mb("VmRSS"))
