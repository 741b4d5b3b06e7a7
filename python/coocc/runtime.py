"""The process a coocc command runs in: the memory allocator and the CPU threads.

glibc hands every freed block above its mmap threshold (32 MB at most) back to the OS,
so a training step faults its large tensors in afresh each time (on the demo, ~370,000
minor page faults, 1.5 GB of zeroed pages, per step). The ``coocc`` command therefore
re-executes itself once, before torch is imported, with glibc's malloc tunables set so
that blocks come from the heap and freed memory stays with the process for the next
step (``mmap_max=0``, a high ``trim_threshold``). Memory then peaks where it peaked
before, and is reused instead of returned. ``COOCC_MALLOC=system`` keeps glibc's
defaults; a ``GLIBC_TUNABLES`` that already sets malloc tunables is left alone, and so
is any platform without glibc.

Threads: torch's intra-op pool defaults to one thread per core. With DataLoader workers
beside it the cores are oversubscribed, and OpenMP threads that wait for a busy core
spin instead of yielding; :func:`intra_op_threads` leaves one core per worker.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping

MALLOC_TUNABLES = "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=17179869184"
"""Heap-only allocation, and freed memory kept up to 16 GiB above the heap's top."""


def tuned_environment(env: Mapping[str, str]) -> dict[str, str] | None:
    """The environment to re-execute with, or None when there is nothing to change
    (not glibc, opted out, or malloc tunables already set)."""
    if env.get("COOCC_MALLOC", "tuned") == "system" or platform.libc_ver()[0] != "glibc":
        return None
    current = env.get("GLIBC_TUNABLES", "")
    if "glibc.malloc." in current:
        return None
    tuned = dict(env)
    tuned["GLIBC_TUNABLES"] = f"{current}:{MALLOC_TUNABLES}" if current else MALLOC_TUNABLES
    return tuned


def reexec_with_tuned_malloc() -> None:
    """Replaces this process by the same command under :func:`tuned_environment` (only
    from an entry point, before anything heavy is imported); returns when there is
    nothing to change or the exec fails."""
    env = tuned_environment(os.environ)
    if env is None:
        return
    try:
        os.execve(sys.executable, sys.orig_argv, env)
    except OSError:
        return  # run with glibc's defaults rather than not at all


def available_cores() -> int:
    """The cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def intra_op_threads(workers: int) -> int:
    """Torch threads for a process with ``workers`` DataLoader workers (one thread
    each) beside it: the remaining cores, at least one."""
    return max(1, available_cores() - workers)


MAX_AUTO_WORKERS = 8  # BEVDet-style pipelines feed a GPU with 4–8 workers


def loader_workers(setting: int | str, device_type: str) -> int:
    """DataLoader workers for ``data.workers``: a number as given; ``"auto"``: on CUDA the
    cores this process's share of the node (torchrun's ``LOCAL_WORLD_SIZE`` processes)
    leaves beside its own, at most 8; on CPU none (a worker would take a core the step
    needs)."""
    if setting != "auto":
        return int(setting)
    if device_type != "cuda":
        return 0
    try:
        processes = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        processes = 1
    share = available_cores() // processes
    return max(0, min(MAX_AUTO_WORKERS, share - 1))
