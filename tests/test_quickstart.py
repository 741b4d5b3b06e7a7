"""The README's quick start, run as written: every command of its block, in a fresh
folder, in order; each must succeed and leave what the next one reads."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from click.testing import CliRunner

from coocc.cli import main

README = Path(__file__).parent.parent / "README.md"
MARKER = "<!-- quick start: tests/test_quickstart.py runs this block as written -->"


def quick_start() -> list[list[str]]:
    """The commands of the README's quick-start block, comments dropped."""
    text = README.read_text()
    assert MARKER in text, "the README lost its quick-start marker"
    block = re.search(r"```sh\n(.*?)```", text[text.index(MARKER) :], re.S)
    assert block is not None
    commands = [shlex.split(line, comments=True) for line in block.group(1).splitlines()]
    return [c for c in commands if c]


def test_the_quick_start_block_is_coocc_commands() -> None:
    commands = quick_start()
    assert [c[1] for c in commands[:5]] == ["synth", "synth", "train", "eval", "predict"]
    assert all(c[0] == "coocc" for c in commands)
    assert {c[2] for c in commands if c[1] == "viz"} == {"prediction", "rerun", "video"}


@pytest.mark.slow
def test_the_quick_start_runs_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for command in quick_start():
        result = CliRunner().invoke(main, command[1:])
        assert result.exit_code == 0, (command, result.output)
    assert (tmp_path / "runs/quick/last.pt").is_file()
    assert len(list((tmp_path / "preds/quick/dense").glob("*.npy"))) == 2
    assert list((tmp_path / "viz/quick").glob("*.png"))
    assert (tmp_path / "viz/quick.rrd").stat().st_size > 0
    assert (tmp_path / "viz/quick.gif").stat().st_size > 0
