"""The benchmark protocol's arithmetic on fixed numbers, and one contest end to end
(fresh processes, alternating order) at its smallest size."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from benchmarks.contests import Contest
from benchmarks.protocol import play, quartiles, verdict

ROOT = Path(__file__).resolve().parents[1]


def test_verdict_reads_the_lower_quartile():
    ratios = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]  # numpy's linear quartiles: 2.5, 4, 5.5
    assert quartiles(ratios) == (2.5, 4.0, 5.5)
    assert verdict(ratios, 2.5)["met"] is True
    assert verdict(ratios, 2.6)["met"] is False  # the median (4) clears it; the quartile not
    assert verdict(ratios, None)["met"] is None


def test_rounds_alternate_and_pair_within_a_round(monkeypatch):
    calls = []
    times = {"a": iter([10.0, 20.0, 40.0]), "b": iter([30.0, 20.0, 20.0])}

    def fake_probe(contest, impl, quick):
        calls.append(impl)
        return next(times[impl])

    monkeypatch.setattr("benchmarks.protocol.run_probe", fake_probe)
    c = Contest("x", lambda quick: {}, "a", {"b": 1.0})
    out = play(c, 3, True, lambda line: None)
    assert calls == ["a", "b", "b", "a", "a", "b"]
    assert out.ratios["b"] == [3.0, 1.0, 0.5]
    assert out.targets[0]["met"] is False  # lower quartile 0.75 < 1


@pytest.mark.parametrize("only", ["sparse kernel map SubM", "synth six-camera"])
def test_a_contest_runs_in_fresh_processes(tmp_path, only):
    out = tmp_path / "p.json"
    cmd = [sys.executable, "-m", "benchmarks.protocol", "--quick", "--pairs", "1"]
    subprocess.run([*cmd, "--only", only, "--json", str(out)], cwd=ROOT, check=True,
                   capture_output=True)  # fmt: skip
    (o,) = json.loads(out.read_text())["outcomes"]
    assert all(len(v) == 1 and v[0] > 0 for v in o["times_ms"].values())
    assert all(t["met"] in (True, False, None) for t in o["targets"])
