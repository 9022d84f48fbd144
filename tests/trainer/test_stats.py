"""The statistics behind every verdict of `coexist results` (trainer/stats.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from trainer import stats


def test_welch_is_scipys_unequal_variance_test_with_the_differences_interval() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 1.0, 10), rng.normal(0.0, 3.0, 12)
    test = stats.welch(a, b)
    expected = sps.ttest_ind(a, b, equal_var=False)
    assert test.p == pytest.approx(expected.pvalue, rel=1e-12)
    assert test.statistic == pytest.approx(expected.statistic, rel=1e-12)
    assert test.diff == pytest.approx(a.mean() - b.mean())
    low, high = test.diff_ci95
    assert low < test.diff < high
    # The interval and the test agree: 0 lies outside it exactly when p < 0.05.
    assert (low > 0 or high < 0) == (test.p < 0.05)
    assert (test.n_a, test.n_b) == (10, 12)


def test_verdicts_read_the_direction_and_the_significance() -> None:
    high, low = [5.0, 5.2, 4.9, 5.1, 5.3], [1.0, 1.1, 0.9, 1.2, 1.0]
    assert stats.verdict(stats.welch(high, low), "greater") == stats.REPRODUCED
    assert stats.verdict(stats.welch(low, high), "greater") == stats.REVERSED
    assert stats.verdict(stats.welch(low, high), "less") == stats.REPRODUCED
    noisy = [1.0, 9.0, 2.0, 8.0, 5.0]
    assert stats.verdict(stats.welch(noisy, [5.0, 4.0, 6.0, 5.5, 4.5]), "greater") == stats.NOT_REPRODUCED
    assert stats.verdict(stats.welch([1.0], low), "greater") == stats.NOT_MEASURED  # one seed: no test
    with pytest.raises(ValueError, match="equivalence"):
        stats.verdict(stats.welch(high, low), "equal")


def test_equivalence_needs_both_one_sided_tests_within_the_margin() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(0.0, 0.01, 20)
    b = rng.normal(0.002, 0.01, 20)
    close = stats.equivalence(a, b, margin=0.05)
    assert close.test == "tost" and close.p < 0.001
    assert stats.verdict(close, "equal") == stats.REPRODUCED
    # Shifted by twice the margin: not equivalent, however small the noise.
    far = stats.equivalence(a + 0.1, b, margin=0.05)
    assert far.p > 0.5 and stats.verdict(far, "equal") == stats.NOT_REPRODUCED
    # The p-value is the larger one-sided test's, computed by scipy on the shifted samples.
    upper = sps.ttest_ind(a - 0.05, b, equal_var=False, alternative="less").pvalue
    lower = sps.ttest_ind(a + 0.05, b, equal_var=False, alternative="greater").pvalue
    assert close.p == pytest.approx(max(upper, lower))
    # Too few seeds to tell: equivalence is not claimed.
    assert stats.verdict(stats.equivalence([0.0], [0.0, 0.0], 0.05), "equal") == stats.NOT_MEASURED
    with pytest.raises(ValueError, match="positive"):
        stats.equivalence(a, b, margin=0.0)


def test_constants_are_exact_rather_than_nan() -> None:
    same = stats.welch([1.0, 1.0, 1.0], [1.0, 1.0])
    assert same.p == 1.0 and same.diff == 0.0
    apart = stats.welch([2.0, 2.0], [1.0, 1.0])
    assert apart.p == 0.0 and stats.verdict(apart, "greater") == stats.REPRODUCED
    assert stats.verdict(stats.equivalence([1.0, 1.0], [1.0, 1.0], 0.05), "equal") == stats.REPRODUCED
    assert stats.verdict(stats.equivalence([1.0, 1.0], [1.2, 1.2], 0.05), "equal") == stats.NOT_REPRODUCED


def test_mean_ci_is_students_interval_and_drops_nan() -> None:
    values = [1.0, 2.0, 3.0, 4.0, math.nan]
    ci = stats.mean_ci(values)
    x = np.array(values[:4])
    assert ci.n == 4 and ci.mean == pytest.approx(2.5)
    assert ci.ci95 == pytest.approx(sps.t.ppf(0.975, 3) * x.std(ddof=1) / 2.0)
    assert math.isnan(stats.mean_ci([7.0]).ci95) and stats.mean_ci([]).n == 0
