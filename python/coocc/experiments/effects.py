"""Paired effects between the rows of a table, and the verdicts a table prints.

Row A and row B trained with seed s see the same samples in the same order, so their
difference is read per seed: d_s = A_s − B_s over the seeds both rows have (n of them).

- Effect: the mean d̄ and its 95 % t interval d̄ ± t(0.975, n − 1)·SE, SE = s_d / √n.
- p: the two-sided paired t-test of "no difference" (t = d̄ / SE, n − 1 degrees of freedom).
- MDE: the smallest true difference these seeds would detect at 80 % power in that test,
  (t(0.975, n − 1) + t(0.80, n − 1))·SE.
- Verdict: Holm's step-down correction over the m comparisons a table makes (the family):
  the i-th smallest p (i = 1..m) is tested at 5 % / (m − i + 1), in order, until one
  fails. A comparison is "detected" when its test rejects, else "not detected (MDE x)"
  ("not detected after Holm's correction" when its own interval excludes zero).
  The interval is the uncorrected 95 % one; a comparison with fewer than two paired seeds
  has no test and is left out of the family.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from scipy import stats

ALPHA = 0.05
POWER = 0.80


@dataclass(frozen=True)
class PairedEffect:
    """A − B from its per-seed differences (the metric's units, percent in the tables)."""

    diffs: tuple[float, ...]

    @classmethod
    def of(cls, pairs: Sequence[tuple[float, float]]) -> PairedEffect:
        """From (a, b) values, one pair per seed."""
        return cls(tuple(a - b for a, b in pairs))

    @classmethod
    def by_seed(cls, a: Mapping[int, float | None], b: Mapping[int, float | None]) -> PairedEffect:
        """From seed → value of each row (None: no score), over the seeds both have, in
        a's order."""
        return cls.of([
            (va, vb) for seed, va in a.items()
            if va is not None and (vb := b.get(seed)) is not None
        ])  # fmt: skip

    @property
    def n(self) -> int:
        return len(self.diffs)

    @property
    def testable(self) -> bool:
        return self.n >= 2

    @property
    def mean(self) -> float:
        return statistics.fmean(self.diffs) if self.diffs else math.nan

    @property
    def se(self) -> float:
        return statistics.stdev(self.diffs) / math.sqrt(self.n) if self.testable else math.nan

    @property
    def dof(self) -> int:
        return self.n - 1

    def interval(self, alpha: float = ALPHA) -> tuple[float, float]:
        """The two-sided (1 − alpha) t interval of the mean difference (NaN below 2 seeds)."""
        if not self.testable:
            return math.nan, math.nan
        half = float(stats.t.ppf(1 - alpha / 2, self.dof)) * self.se
        return self.mean - half, self.mean + half

    @property
    def p_value(self) -> float:
        """Two-sided paired t-test of no difference (NaN below 2 seeds; with every
        difference equal, 0 when they are not zero and 1 when they are)."""
        if not self.testable:
            return math.nan
        if self.se == 0:
            return 0.0 if self.mean != 0 else 1.0
        return float(2 * stats.t.sf(abs(self.mean) / self.se, self.dof))

    def mde(self, alpha: float = ALPHA, power: float = POWER) -> float:
        """The smallest true difference this design detects with probability ``power`` in
        the two-sided level-``alpha`` test (NaN below 2 seeds)."""
        if not self.testable:
            return math.nan
        t_alpha = float(stats.t.ppf(1 - alpha / 2, self.dof))
        return (t_alpha + float(stats.t.ppf(power, self.dof))) * self.se


def seeds_for_mde(
    effect: PairedEffect, target: float, *, alpha: float = ALPHA, power: float = POWER,
    limit: int = 1000,
) -> int | None:  # fmt: skip
    """The fewest paired seeds n ≥ 2 whose MDE, (t(1 − α/2, n − 1) + t(power, n − 1))·s/√n
    with s the observed spread of the differences, is at most ``target``; None with fewer
    than two differences or when ``limit`` seeds would not reach it."""
    if not effect.testable:
        return None
    spread = statistics.stdev(effect.diffs)
    for n in range(2, limit + 1):
        t_sum = float(stats.t.ppf(1 - alpha / 2, n - 1)) + float(stats.t.ppf(power, n - 1))
        if t_sum * spread / math.sqrt(n) <= target:
            return n
    return None


def holm(p_values: Sequence[float], alpha: float = ALPHA) -> list[bool]:
    """Holm's step-down rejections, in the order given: the i-th smallest of the m p
    values (i = 1..m) is rejected when it and every smaller one are below alpha / (m − i
    + 1). NaN p values are not tested and do not count in m."""
    tested = sorted((p, i) for i, p in enumerate(p_values) if not math.isnan(p))
    m = len(tested)
    rejected = [False] * len(p_values)
    for rank, (p, i) in enumerate(tested):
        if p > alpha / (m - rank):
            break
        rejected[i] = True
    return rejected


def signed(value: float, digits: int = 1) -> str:
    """``+1.2`` / ``−1.2`` (a typographic minus)."""
    return f"{'−' if value < 0 else '+'}{abs(value):.{digits}f}"


@dataclass(frozen=True)
class Verdict:
    """One comparison of a family: its effect and whether Holm's procedure rejected "no
    difference" (None: too few seeds to test)."""

    effect: PairedEffect
    detected: bool | None

    def __str__(self) -> str:
        e = self.effect
        if not e.diffs:
            return "—"
        if self.detected is None:
            return f"{signed(e.mean)} (n={e.n})"
        lo, hi = e.interval()
        text = f"{signed(e.mean)} [{signed(lo)}, {signed(hi)}] (n={e.n})"
        if self.detected:
            return text + ", detected"
        # An interval clear of zero that the family's correction does not confirm.
        why = " after Holm's correction" if lo > 0 or hi < 0 else ""
        return text + f", not detected{why} (MDE {e.mde():.1f})"


def verdicts(effects: Sequence[PairedEffect], alpha: float = ALPHA) -> list[Verdict]:
    """The family's verdicts under Holm's correction, in the order given."""
    rejected = holm([e.p_value for e in effects], alpha)
    return [Verdict(e, r if e.testable else None) for e, r in zip(effects, rejected, strict=True)]


def family_note(family: Sequence[Verdict]) -> str:
    """The sentence a table prints under a family's verdicts (m: those with a test)."""
    m = sum(v.detected is not None for v in family)
    if m <= 1:
        return (
            "Paired by seed: mean [95 % t interval]; detected when the paired t-test rejects "
            "no difference at 5 %, else the MDE at 80 % power."
        )
    return (
        f"Paired by seed: mean [95 % t interval]; detected when the paired t-test rejects "
        f"no difference at 5 % after Holm's correction over these {m} comparisons, else the "
        "MDE at 80 % power."
    )
