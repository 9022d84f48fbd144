"""The paper's statistics: two-sample Welch t-tests, equivalence within a margin, and verdicts.

Every verdict of ``coexist results`` comes from here, over the per-training-seed means of a metric
(n = the training seeds), as the paper compares methods with "a two-sample t-test". The tests are
scipy's; nothing here is a hand-written distribution.

- :func:`welch` — is method A's mean different from B's? (``scipy.stats.ttest_ind``, unequal
  variances), with the difference's 95% interval.
- :func:`equivalence` — are they the same within ``margin``? Two one-sided Welch tests (TOST):
  equivalent when both ``H0: A − B ≤ −margin`` and ``H0: A − B ≥ margin`` are rejected.
- :func:`verdict` — what a claim "A > B" (or "A ≈ B") is, given the test: *reproduced*,
  *not reproduced* (no significant difference), or *reversed* (significant the other way).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

ALPHA = 0.05
"""The significance level of every verdict."""

REPRODUCED, NOT_REPRODUCED, REVERSED, NOT_MEASURED = (
    "reproduced", "not reproduced", "reversed", "not measured")


def _clean(values: Sequence[float] | np.ndarray) -> np.ndarray:
    return np.asarray([v for v in values if not math.isnan(float(v))], dtype=np.float64)


@dataclass(frozen=True)
class MeanCI:
    """A mean and the half-width of its 95% interval (Student's t over the values)."""

    mean: float
    ci95: float
    n: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def mean_ci(values: Sequence[float]) -> MeanCI:
    """The mean of ``values`` (NaN dropped) with a 95% Student-t interval; NaN where undefined."""
    from scipy import stats

    x = _clean(values)
    if x.size == 0:
        return MeanCI(math.nan, math.nan, 0)
    if x.size == 1:
        return MeanCI(float(x[0]), math.nan, 1)
    sem = float(x.std(ddof=1)) / math.sqrt(x.size)
    return MeanCI(float(x.mean()), float(stats.t.ppf(0.975, x.size - 1)) * sem, int(x.size))


@dataclass(frozen=True)
class Test:
    """A two-sample comparison of A against B."""

    test: str
    """``welch`` or ``tost`` (equivalence within ``margin``)."""
    diff: float
    """mean(A) − mean(B)."""
    p: float
    """Welch: two-sided p. TOST: the larger of the two one-sided p-values."""
    n_a: int
    n_b: int
    statistic: float = math.nan
    df: float = math.nan
    diff_ci95: tuple[float, float] = (math.nan, math.nan)
    margin: float | None = None

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["diff_ci95"] = list(self.diff_ci95)
        return out


def welch(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> Test:
    """Welch's two-sample t-test of A against B (two-sided), and the difference's 95% interval.

    With fewer than two values on a side, or no variance on either, there is no test: p is NaN
    (identical constants give ``p = 1``: nothing differs).
    """
    from scipy import stats

    x, y = _clean(a), _clean(b)
    if x.size < 2 or y.size < 2:
        diff = float(x.mean() - y.mean()) if x.size and y.size else math.nan
        return Test("welch", diff, math.nan, int(x.size), int(y.size))
    diff = float(x.mean() - y.mean())
    va, vb = float(x.var(ddof=1)) / x.size, float(y.var(ddof=1)) / y.size
    if va + vb == 0.0:
        return Test("welch", diff, 1.0 if diff == 0.0 else 0.0, int(x.size), int(y.size),
                    diff_ci95=(diff, diff))
    result = stats.ttest_ind(x, y, equal_var=False)
    df = (va + vb) ** 2 / (va**2 / (x.size - 1) + vb**2 / (y.size - 1))
    half = float(stats.t.ppf(0.975, df)) * math.sqrt(va + vb)
    return Test("welch", diff, float(result.pvalue), int(x.size), int(y.size),
                statistic=float(result.statistic), df=float(df), diff_ci95=(diff - half, diff + half))


def equivalence(a: Sequence[float], b: Sequence[float], margin: float) -> Test:
    """Two one-sided Welch tests (TOST): is |mean(A) − mean(B)| < ``margin``?

    p is the larger of the p-values of ``H0: A − B ≤ −margin`` and ``H0: A − B ≥ margin``;
    p < :data:`ALPHA` means equivalent within the margin.
    """
    from scipy import stats

    if margin <= 0:
        raise ValueError(f"an equivalence margin must be positive, got {margin}")
    x, y = _clean(a), _clean(b)
    base = welch(x, y)
    if x.size < 2 or y.size < 2:
        return Test("tost", base.diff, math.nan, int(x.size), int(y.size), margin=margin)
    if math.isnan(base.df):  # no variance at all: the difference is exact
        p = 0.0 if abs(base.diff) < margin else 1.0
        return Test("tost", base.diff, p, int(x.size), int(y.size), diff_ci95=base.diff_ci95, margin=margin)
    lower = stats.ttest_ind(x + margin, y, equal_var=False, alternative="greater")
    upper = stats.ttest_ind(x - margin, y, equal_var=False, alternative="less")
    return Test("tost", base.diff, float(max(lower.pvalue, upper.pvalue)), int(x.size), int(y.size),
                df=base.df, diff_ci95=base.diff_ci95, margin=margin)


def verdict(test: Test, expected: str) -> str:
    """The verdict on a claim given its test. ``expected``: ``greater`` (A > B), ``less`` (A < B)
    or ``equal`` (A ≈ B within the test's margin, a TOST)."""
    if math.isnan(test.p):
        return NOT_MEASURED
    if expected == "equal":
        if test.test != "tost":
            raise ValueError("a claim of equality needs an equivalence test")
        return REPRODUCED if test.p < ALPHA else NOT_REPRODUCED
    if expected not in ("greater", "less"):
        raise ValueError(f"expected must be greater, less or equal, got {expected!r}")
    if test.p >= ALPHA:
        return NOT_REPRODUCED
    right_way = test.diff > 0 if expected == "greater" else test.diff < 0
    return REPRODUCED if right_way else REVERSED
