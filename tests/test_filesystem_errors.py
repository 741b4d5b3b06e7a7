"""File-system trouble is one line naming the path, found before the work where it can
be: a file where a folder is needed, an unwritable --json, a full disk while saving."""

from __future__ import annotations

import errno
import shutil
from collections import namedtuple
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from coocc.atomic import check_writable, temp_files
from coocc.cli import main
from coocc.training import checkpoint as ckpt
from tests.test_training import FAST, data, sets

__all__ = ["data"]  # the module-scoped synthetic dataset fixture


def _one_line_error(res) -> str:
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit)  # handled by click, not a crash
    lines = res.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.output
    return lines[0]


def test_check_writable_names_the_blocking_path(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(NotADirectoryError) as e:
        check_writable(blocker / "run", directory=True)
    assert e.value.filename == str(blocker)
    with pytest.raises(NotADirectoryError):
        check_writable(blocker, directory=True)
    with pytest.raises(IsADirectoryError):
        check_writable(tmp_path, directory=False)
    check_writable(tmp_path / "new" / "deeper", directory=True)
    assert not (tmp_path / "new").exists()  # nothing created


@pytest.mark.parametrize(
    "command",
    [
        ["train", "--config", "tiny-synth", "--out", "{blocker}/run"],
        ["eval", "--ckpt", "{tmp}/none.pt", "--json", "{blocker}/eval.json"],
        ["predict", "--ckpt", "{tmp}/none.pt", "--out", "{blocker}/pred"],
        ["viz", "prediction", "--ckpt", "{tmp}/none.pt", "--out", "{blocker}/png"],
    ],
    ids=["train", "eval-json", "predict", "viz"],
)
def test_output_under_a_file_is_refused_before_any_work(command: list[str], tmp_path: Path):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder")
    args = [a.format(tmp=tmp_path, blocker=blocker) for a in command]
    # The checkpoint and data do not exist: the output check comes first.
    res = CliRunner().invoke(main, [*args, "--data", str(tmp_path / "data")])
    line = _one_line_error(res)
    assert str(blocker) in line and "folder" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker"]


def test_full_disk_while_saving_keeps_the_old_checkpoint(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "last.pt"
    ckpt.save_atomic({"model": {"w": torch.ones(3)}}, path)
    good = path.read_bytes()

    def failing_save(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos 64 vs 0")

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(torch, "save", failing_save)
    monkeypatch.setattr(shutil, "disk_usage", lambda _: usage(10, 10, 0))
    with pytest.raises(OSError) as e:
        ckpt.save_atomic({"model": {"w": torch.zeros(3)}}, path)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(path)
    assert path.read_bytes() == good and temp_files(path) == []


def test_full_disk_during_training_is_one_line(data: Path, tmp_path: Path, monkeypatch) -> None:
    real_save = torch.save

    def save_then_full(obj, f, *args, **kwargs):
        if isinstance(obj, dict) and "optimizer" in obj:
            raise RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos")
        return real_save(obj, f, *args, **kwargs)

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(torch, "save", save_then_full)
    monkeypatch.setattr(shutil, "disk_usage", lambda _: usage(10, 10, 0))
    out = tmp_path / "run"
    res = CliRunner().invoke(
        main,
        ["train", "--config", "tiny-synth", *sets(*FAST, "train.max_steps=1"), "--data",
         str(data), "--out", str(out), "--no-progress", "--val-split", ""],
    )  # fmt: skip
    line = _one_line_error(res)
    assert line == f"Error: {out / 'last.pt'}: no space left on the device"
    assert not (out / "last.pt").exists() and temp_files(out / "last.pt") == []


def test_read_only_output_is_refused_before_any_work(tmp_path: Path, monkeypatch) -> None:
    # Root may write anywhere, so the permission answer is simulated: what matters is
    # that the command asks before it works and says where it cannot write.
    import os

    readonly = tmp_path / "readonly"
    readonly.mkdir()
    real_access = os.access
    monkeypatch.setattr(
        os, "access", lambda p, mode: False if Path(p) == readonly else real_access(p, mode)
    )
    res = CliRunner().invoke(
        main,
        ["train", "--config", "tiny-synth", "--data", str(tmp_path / "data"), "--out",
         str(readonly / "run")],
    )  # fmt: skip
    line = _one_line_error(res)
    assert line == f"Error: {readonly}: no permission to write here"
    assert list(readonly.iterdir()) == []


def test_a_full_disk_in_any_atomic_write_names_the_file(tmp_path: Path) -> None:
    """synth, predict and eval write through replace_atomic: ENOSPC from write() carries no
    file name, and the message must name the one being written."""
    from coocc.atomic import replace_atomic

    target = tmp_path / "eval.json"

    def full(f) -> None:
        f.write(b"{")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError) as e:
        replace_atomic(target, full)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(target)
    assert not target.exists() and temp_files(target) == []
    from coocc.cli import os_error_line

    assert os_error_line(e.value) == f"{target}: no space left on the device"
