"""Arguments that no run can use are usage errors (exit status 2, one ``Error:`` line
naming the option, no traceback) before anything is read or written: NaN and infinite
calibration errors, negative seeds, split names that are paths."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from coocc.cli import main

CASES = {
    "rotation NaN": (["--miscalib-rot", "nan"], "--miscalib-rot"),
    "rotation 1e308": (["--miscalib-rot", "1e308"], "--miscalib-rot"),
    "translation inf": (["--miscalib-trans", "inf"], "--miscalib-trans"),
    "translation -1": (["--miscalib-trans", "-1"], "--miscalib-trans"),
    "a negative seed": (["--seed", "-1"], "--seed"),
}


@pytest.mark.parametrize("command", ["synth", "eval"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_an_unusable_argument_is_a_usage_error(tmp_path: Path, command: str, case: str):
    args, option = CASES[case]
    base = {
        "synth": ["synth", "--out", str(tmp_path / "out"), "--samples", "1"],
        "eval": ["eval", "--ckpt", str(tmp_path / "none.pt"), "--data", str(tmp_path)],
    }[command]
    res = CliRunner().invoke(main, [*base, *args])
    assert res.exit_code == 2 and "Traceback" not in res.output, res.output
    errors = [line for line in res.output.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and option in errors[0], res.output
    assert sorted(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize("split", ["/../../X", "../x", "a/b", ".hidden", "-x", "a\nb"])
def test_a_split_name_is_a_file_name(tmp_path: Path, split: str):
    res = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "o"), "--split", split])
    assert res.exit_code == 2 and "--split" in res.output and "plain name" in res.output
    assert sorted(tmp_path.iterdir()) == [] and not (tmp_path.parent / "X.json").exists()
