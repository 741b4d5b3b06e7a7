"""One run per run directory: the trainer's lock on OUT/.lock (docs/design.md §1,
Training)."""

from __future__ import annotations

import json
import os
import re
import socket
from pathlib import Path

import pytest

from coocc.config import ConfigError, load_config
from coocc.training.run_dir import RunDirInUseError, RunDirLock
from coocc.training.trainer import Trainer
from tests.test_training import FAST, coocc, data, losses, sets

__all__ = ["data"]  # the module-scoped synthetic dataset fixture


def test_a_held_run_dir_refuses_a_second_run_until_released(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    cfg = load_config("tiny-synth", [*FAST, "train.max_steps=1"])
    first = Trainer(cfg, data, run, val_split=None, progress=False)
    holder = json.loads((run / ".lock").read_text())
    assert holder == {"pid": os.getpid(), "host": socket.gethostname()}
    config_before = (run / "config.json").read_bytes()

    # In the same process (flock is per open file, not per process) ...
    with pytest.raises(RunDirInUseError, match=rf"is in use by pid {os.getpid()} \(host "):
        Trainer(cfg, data, run, val_split=None, progress=False)
    # ... and from the command line: one line, exit status 1, nothing in the folder touched.
    args = ["--data", str(data), "--out", str(run), "--no-progress", "--val-split", ""]
    proc = coocc("train", *args, *sets("train.max_steps=1"), check=False)
    assert proc.returncode == 1
    message = proc.stderr.strip()
    assert "\n" not in message, message
    assert re.fullmatch(
        rf"Error: {re.escape(str(run))} is in use by pid {os.getpid()} \(host .+\); .*--out",
        message,
    ), message
    assert (run / "config.json").read_bytes() == config_before
    assert not (run / "last.pt").exists()

    first.fit()  # releases the lock when it ends
    assert (run / ".lock").read_text() == ""
    assert sorted(losses(run)) == [1]
    coocc("train", "--resume", *args, *sets("train.max_steps=2"))
    assert sorted(losses(run)) == [1, 2]

    # A refused start (a run is already there) releases the lock it took.
    with pytest.raises(ConfigError, match="already holds a run"):
        Trainer(cfg, data, run, val_split=None, progress=False)
    RunDirLock(run).release()


def test_a_dead_holder_leaves_no_lock(tmp_path: Path) -> None:
    # A killed run leaves .lock with its pid, but the kernel dropped its flock.
    (tmp_path / ".lock").write_text(json.dumps({"pid": 999_999_999, "host": "gone"}))
    lock = RunDirLock(tmp_path)
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    with pytest.raises(RunDirInUseError, match=rf"{re.escape(str(tmp_path))} is in use by pid"):
        RunDirLock(tmp_path)
    lock.release()
    lock.release()  # idempotent
    RunDirLock(tmp_path).release()


def test_a_lock_taken_but_not_yet_written_names_another_process(tmp_path: Path) -> None:
    import fcntl

    fd = os.open(tmp_path / ".lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RunDirInUseError, match="is in use by another process"):
            RunDirLock(tmp_path)
    finally:
        os.close(fd)
