"""Peak resident memory that one piece of work adds, measured in a fresh process: the
probe resets the high-water mark itself (:mod:`coocc.peak_memory`) once its inputs exist."""

from __future__ import annotations

import json
import subprocess
import sys

from coocc.peak_memory import peak_mb, reset_peak

__all__ = ["probe", "report", "reset_peak"]


def report(before: float) -> None:
    """Prints the probe's result: the peak added since ``before`` (MB)."""
    print(json.dumps({"mb": peak_mb() - before}))


def probe(script: str, *args: str) -> float:
    """Runs ``script`` (which ends with :func:`report`) in a fresh interpreter (MB)."""
    out = subprocess.run(
        [sys.executable, "-c", script, *args], capture_output=True, text=True, check=True
    )
    return float(json.loads(out.stdout.strip().splitlines()[-1])["mb"])
