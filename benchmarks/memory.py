"""Peak resident memory that one piece of work adds, measured in a fresh process.

``ru_maxrss`` survives ``execve`` on Linux (a child started by a large benchmark process
reports the parent's peak), so a probe resets the high-water mark itself
(``/proc/self/clear_refs``) once its inputs exist, and reads ``VmHWM`` afterwards.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

_STATUS = Path("/proc/self/status")


def _status_mb(field: str) -> float:
    match = re.search(rf"^{field}:\s+(\d+) kB", _STATUS.read_text(), re.MULTILINE)
    if match is None:
        raise RuntimeError(f"/proc/self/status has no {field} (memory probes need Linux)")
    return int(match.group(1)) / 1024


def reset_peak() -> float:
    """Resets the peak to the current resident memory and returns it (MB)."""
    Path("/proc/self/clear_refs").write_text("5")
    return _status_mb("VmRSS")


def peak_mb() -> float:
    """The peak resident memory since the last :func:`reset_peak` (MB)."""
    return _status_mb("VmHWM")


def report(before: float) -> None:
    """Prints the probe's result: the peak added since ``before`` (MB)."""
    print(json.dumps({"mb": peak_mb() - before}))


def probe(script: str, *args: str) -> float:
    """Runs ``script`` (which ends with :func:`report`) in a fresh interpreter (MB)."""
    out = subprocess.run(
        [sys.executable, "-c", script, *args], capture_output=True, text=True, check=True
    )
    return float(json.loads(out.stdout.strip().splitlines()[-1])["mb"])
