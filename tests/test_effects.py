"""Paired effects, Holm's correction and the verdicts a table prints, against hand
computations on fixed numbers (and scipy's paired t-test for the p values)."""

import math
from pathlib import Path

import pytest
from rich.console import Console
from scipy import stats

from coocc.evaluation import CLEAN, Scores
from coocc.experiments.effects import PairedEffect, Verdict, holm, seeds_for_mde, verdicts
from coocc.experiments.report import Report
from coocc.experiments.runner import Experiment, RunRecord, TableRunner
from coocc.experiments.tables import Row, Table


def test_the_effect_its_interval_and_mde_by_hand() -> None:
    # Differences 1, 2, 3: mean 2, s = 1, SE = 1/√3 = 0.5774, ν = 2;
    # t(0.975, 2) = 4.3027 → half width 2.4841; t(0.80, 2) = 1.0607 → MDE 3.0966.
    e = PairedEffect.of([(11.0, 10.0), (22.0, 20.0), (33.0, 30.0)])
    assert e.diffs == (1.0, 2.0, 3.0) and e.n == 3 and e.mean == 2.0
    assert e.se == pytest.approx(0.57735, abs=1e-5)
    lo, hi = e.interval()
    assert (lo, hi) == (pytest.approx(-0.4841, abs=1e-4), pytest.approx(4.4841, abs=1e-4))
    assert e.mde() == pytest.approx(3.0966, abs=1e-4)
    # t = 2 / 0.5774 = 3.4641 on 2 dof: p = 0.0742 (and scipy's paired t-test agrees).
    assert e.p_value == pytest.approx(0.0742, abs=1e-4)
    ref = stats.ttest_rel([11.0, 22.0, 33.0], [10.0, 20.0, 30.0])
    assert e.p_value == pytest.approx(float(ref.pvalue), rel=1e-9)


def test_the_degenerate_effects() -> None:
    one = PairedEffect.of([(1.0, 2.0)])
    assert not one.testable and math.isnan(one.p_value) and math.isnan(one.mde())
    assert str(Verdict(one, None)) == "−1.0 (n=1)" and str(Verdict(PairedEffect(()), None)) == "—"
    same = PairedEffect((0.5, 0.5, 0.5))  # no spread: certain, and zero MDE
    assert same.p_value == 0.0 and same.mde() == 0.0
    assert PairedEffect((0.0, 0.0)).p_value == 1.0


def test_holm_steps_down_and_skips_untested() -> None:
    # m = 4: 0.005 ≤ 0.05/4, 0.01 ≤ 0.05/3, 0.03 > 0.05/2 → stop (0.04 not rejected even
    # though it is below 0.05).
    assert holm([0.01, 0.04, 0.03, 0.005]) == [True, False, False, True]
    # NaN is not a test: m = 2, 0.02 ≤ 0.025 and 0.04 ≤ 0.05.
    assert holm([0.04, math.nan, 0.02]) == [True, False, True]
    assert holm([0.04]) == [True] and holm([0.06]) == [False] and holm([]) == []


def test_a_two_row_two_seed_table_prints_the_hand_computed_verdict(tmp_path: Path) -> None:
    """Row b − row a per seed: 1.0 and 3.0 mIoU (percent). Mean 2, s = √2, SE = 1, ν = 1:
    t(0.975, 1) = 12.706 → [−10.7, +14.7]; t(0.80, 1) = 1.3764 → MDE 14.08; one comparison,
    so Holm is the plain test (p = 0.295): not detected."""
    table = Table("two", "Two rows", (Row("a"), Row("b", ("fusion.k=1",))), (CLEAN,),
                  compare="a")  # fmt: skip
    miou = {("a", 0): 0.10, ("b", 0): 0.11, ("a", 1): 0.20, ("b", 1): 0.23}
    records = [
        RunRecord(row, seed, evals={"clean": Scores(v, 0.5, {}, 1)})
        for (row, seed), v in miou.items()
    ]
    x = Experiment(base="tiny-synth", data=tmp_path, out=tmp_path, runs=tmp_path, seeds=2)
    text = Report(x, table, records, None, "coocc experiment two").markdown()
    assert (
        "| b | 17.0 ± 8.5 | 50.0 ± 0.0 | +2.0 [−10.7, +14.7] (n=2), not detected (MDE 14.1) |"
        in text
    )
    assert "paired t-test rejects no difference at 5 %, else the MDE at 80 % power" in text
    # Scaled down tenfold in spread, the same mean is detected.
    tight = {("a", 0): 0.10, ("b", 0): 0.119, ("a", 1): 0.20, ("b", 1): 0.221}
    records = [
        RunRecord(row, seed, evals={"clean": Scores(v, 0.5, {}, 1)})
        for (row, seed), v in tight.items()
    ]
    text = Report(x, table, records, None, "coocc experiment two").markdown()
    assert "+2.0 [+0.7, +3.3] (n=2), detected" in text


def test_a_family_is_corrected_together() -> None:
    # (1.3, 2, 2.7): mean 2, s = 0.7, SE = 0.4041, t = 4.949 on 2 dof → p = 0.0385.
    middling = PairedEffect((1.3, 2.0, 2.7))
    assert middling.p_value == pytest.approx(0.0385, abs=1e-4)
    assert verdicts([middling])[0].detected is True  # alone: 0.0385 ≤ 0.05
    # Two such: the smaller is tested at 0.05 / 2 = 0.025 and fails, so neither is detected.
    pair = verdicts([middling, PairedEffect((1.3, 2.0, 2.7))])
    assert [v.detected for v in pair] == [False, False]
    assert str(pair[0]) == (
        f"+2.0 [+0.3, +3.7] (n=3), not detected after Holm's correction (MDE {middling.mde():.1f})"
    )
    # Beside a certain effect it is the second step, tested at 0.05 again: detected.
    certain = PairedEffect((2.0, 2.0, 2.0))
    assert [v.detected for v in verdicts([certain, middling])] == [True, True]


def test_the_seeds_an_mde_needs_by_hand() -> None:
    # s = 1: MDE(n) = (t(0.975, n−1) + t(0.80, n−1)) / √n; n = 9: (2.306 + 0.889) / 3 =
    # 1.065; n = 10: (2.262 + 0.883) / 3.162 = 0.995 — ten seeds for an MDE of 1.0.
    spread_one = PairedEffect((1.0, 2.0, 3.0))
    assert seeds_for_mde(spread_one, 1.0) == 10
    assert seeds_for_mde(spread_one, 1.0, limit=9) is None
    assert seeds_for_mde(spread_one, 3.1) == 3  # its own MDE is 3.0966
    assert seeds_for_mde(PairedEffect((1.0,)), 1.0) is None


def _records(values: dict[tuple[str, int], float]) -> list[RunRecord]:
    return [
        RunRecord(row, seed, evals={"clean": Scores(v / 100, 0.5, {}, 1)})
        for (row, seed), v in values.items()
    ]


def test_a_target_mde_adds_seeds_to_the_headline_rows_only(tmp_path: Path) -> None:
    rows = (Row("a"), Row("b", ("fusion.k=1",)), Row("c", ("fusion.k=3",)))
    table = Table("three", "Three rows", rows, (CLEAN,), headline=(("b", "a"),))
    # b − a = 1, 2, 3 (spread 1): ten seeds for an MDE of 1.0.
    spread = {(r, s): v for s in range(3) for r, v in (("a", 10.0), ("b", 11.0 + s), ("c", 9.0))}

    def more(target: float | None, max_seeds: int = 20) -> list[tuple[str, int]]:
        x = Experiment(base="tiny-synth", data=tmp_path, out=tmp_path, runs=tmp_path, seeds=3,
                       target_mde=target, max_seeds=max_seeds)  # fmt: skip
        runner = TableRunner(x, table, Console(quiet=True))
        return [(row.label, seed) for row, seed in runner.more_seeds(_records(spread))]

    assert more(1.0) == [(label, s) for s in range(3, 10) for label in ("a", "b")]
    assert more(1.0, max_seeds=5) == [("a", 3), ("b", 3), ("a", 4), ("b", 4)]
    assert more(3.1) == [] and more(None) == []  # reached; no target
    with pytest.raises(ValueError, match="headline"):
        Table("bad", "Bad", rows, headline=(("a", "z"),))


def test_a_row_versus_another_is_compared_with_it_not_the_row_above(tmp_path: Path) -> None:
    """c replaces b rather than adding to it: its Δ is c − a (+1.0 on both seeds, an
    interval of zero width), not c − b (−1.0)."""
    rows = (Row("a"), Row("b", ("fusion.k=1",)), Row("c", ("fusion.k=3",), versus="a"))
    table = Table("three", "Three rows", rows, (CLEAN,), compare="previous")
    miou = {("a", 0): 0.10, ("b", 0): 0.12, ("c", 0): 0.11,
            ("a", 1): 0.20, ("b", 1): 0.22, ("c", 1): 0.21}  # fmt: skip
    records = [
        RunRecord(row, seed, evals={"clean": Scores(v, 0.5, {}, 1)})
        for (row, seed), v in miou.items()
    ]
    x = Experiment(base="tiny-synth", data=tmp_path, out=tmp_path, runs=tmp_path, seeds=2)
    text = Report(x, table, records, None, "coocc experiment three").markdown()
    assert "| c | 16.0 ± 7.1 | 50.0 ± 0.0 | +1.0 [+1.0, +1.0] (n=2), detected (vs a) |" in text
    assert "| b | 17.0 ± 7.1 | 50.0 ± 0.0 | +2.0 [+2.0, +2.0] (n=2), detected |" in text
    with pytest.raises(ValueError, match="versus 'd'"):
        Table("bad", "Bad", (Row("a"), Row("c", versus="d")), (CLEAN,), compare="previous")
    # Without its reference, the row falls back to the table's rule.
    assert table.only(("b", "c")).rows[1].versus is None
