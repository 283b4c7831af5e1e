"""Welch's t-test against scipy and against the values R 4.2.2 prints for the same data."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from analysis.stats import holm, pairwise_welch, stars, welch_ttest

A1 = [12.1, 9.8, 14.3, 11.0, 10.7, 13.9, 8.4]
B1 = [7.2, 9.9, 6.1, 8.8, 5.0, 7.7, 10.4, 6.6, 9.1]
A2 = [0.31, -1.2, 2.4, 0.05, 1.7]
B2 = [-3.1, 4.2, 0.9, -0.4, 6.5, 2.2, -2.8, 1.1, 0.0, 3.3, -1.9]
A3 = [101, 103, 99, 102, 100, 104]
B3 = [80, 85, 78, 83]

# Produced with R 4.2.2 (Debian r-base-core), for each pair:
#   r <- t.test(a, b, var.equal=FALSE)
#   print(sprintf("%.17g", c(r$statistic, r$parameter, r$p.value, r$conf.int)))
# e.g. Rscript -e 'a <- c(12.1, 9.8, 14.3, 11.0, 10.7, 13.9, 8.4);
#   b <- c(7.2, 9.9, 6.1, 8.8, 5.0, 7.7, 10.4, 6.6, 9.1); r <- t.test(a, b, var.equal=FALSE);
#   print(sprintf("%.17g", c(r$statistic, r$parameter, r$p.value, r$conf.int)))'
R_VALUES = [
    (
        A1,
        B1,
        3.5603487673837177,
        11.838866399261203,
        0.0040010809982838477,
        1.3899049815253439,
        5.7910473994270362,
    ),
    (
        A2,
        B2,
        -0.2328320255809001,
        13.862772251561754,
        0.81929436946130108,
        -2.6275452404447015,
        2.113363422262883,
    ),
    (
        A3,
        B3,
        11.547005383792516,
        4.4669117647058831,
        0.00017044769655442737,
        15.382955039832423,
        24.617044960167579,
    ),
]


@pytest.mark.parametrize(("a", "b", "t", "df", "p", "lo", "hi"), R_VALUES)
def test_welch_matches_r(a, b, t, df, p, lo, hi) -> None:
    r = welch_ttest(a, b)
    assert r.t == pytest.approx(t, abs=1e-10)
    assert r.df == pytest.approx(df, abs=1e-10)
    assert r.p == pytest.approx(p, abs=1e-10)
    assert r.ci95[0] == pytest.approx(lo, abs=1e-10)
    assert r.ci95[1] == pytest.approx(hi, abs=1e-10)
    assert r.mean_diff == pytest.approx(np.mean(a) - np.mean(b), abs=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_welch_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = rng.normal(1.0, 2.0, size=rng.integers(3, 30))
    b = rng.normal(0.0, 0.5, size=rng.integers(3, 30))
    ref = sps.ttest_ind(a, b, equal_var=False)
    r = welch_ttest(a, b)
    assert r.t == pytest.approx(ref.statistic, abs=1e-10)
    assert r.p == pytest.approx(ref.pvalue, abs=1e-10)
    assert r.df == pytest.approx(ref.df, abs=1e-10)
    ci = ref.confidence_interval(0.95)
    assert r.ci95 == pytest.approx((ci.low, ci.high), abs=1e-10)


def test_hedges_g_by_definition_and_sign() -> None:
    r = welch_ttest(A1, B1)
    na, nb = len(A1), len(B1)
    sp = math.sqrt(((na - 1) * np.var(A1, ddof=1) + (nb - 1) * np.var(B1, ddof=1)) / (na + nb - 2))
    d = (np.mean(A1) - np.mean(B1)) / sp
    m = na + nb - 2
    j = math.gamma(m / 2) / (math.sqrt(m / 2) * math.gamma((m - 1) / 2))
    assert r.hedges_g == pytest.approx(j * d, rel=1e-12)
    assert 0 < r.hedges_g < d  # the correction shrinks towards zero
    assert welch_ttest(B1, A1).hedges_g == pytest.approx(-r.hedges_g)


def test_bad_input_is_a_clear_error_and_nan_is_dropped() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        welch_ttest([1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="group b"):
        welch_ttest([1.0, 2.0], [np.nan, 3.0])
    assert welch_ttest([*A1, np.nan], B1).t == pytest.approx(welch_ttest(A1, B1).t)
    r = welch_ttest([1.0, 1.0], [1.0, 1.0])
    assert math.isnan(r.p) and r.mean_diff == 0.0


def test_holm_against_hand_computation() -> None:
    p = [0.01, 0.04, 0.03, np.nan]
    # sorted 0.01, 0.03, 0.04 times 3, 2, 1 -> 0.03, 0.06, 0.04 -> monotone 0.03, 0.06, 0.06
    assert np.allclose(holm(p)[:3], [0.03, 0.06, 0.06])
    assert np.isnan(holm(p)[3])
    assert holm([0.9, 0.8])[0] == 1.0
    assert stars(0.0004) == "***" and stars(0.2) == "ns" and stars(0.049) == "*"


def test_pairwise_table_every_metric_and_pair() -> None:
    rng = np.random.default_rng(1)
    rows = []
    for cond, shift in (("none", 0.0), ("blended", 0.1), ("psn", 3.0)):
        for metric in ("lap_time_s", "dtw"):
            rows += [
                {"condition": cond, "metric": metric, "value": v}
                for v in rng.normal(shift, 1.0, 12)
            ]
    table = pairwise_welch(pd.DataFrame(rows), groups=["none", "blended", "psn"])
    assert len(table) == 2 * 3
    assert set(zip(table.a, table.b, strict=True)) == {
        ("none", "blended"),
        ("none", "psn"),
        ("blended", "psn"),
    }
    psn = table[(table.b == "psn")]
    assert (psn.p_holm < 0.001).all() and (psn.mean_diff < -2).all()
    assert (table.p_holm >= table.p).all()
    one = table.iloc[0]
    cell = pd.DataFrame(rows)
    ref = welch_ttest(
        cell[(cell.metric == one.metric) & (cell.condition == one.a)].value,
        cell[(cell.metric == one.metric) & (cell.condition == one.b)].value,
    )
    assert one.t == pytest.approx(ref.t) and one.ci_low == pytest.approx(ref.ci95[0])
    with pytest.raises(ValueError, match="missing columns"):
        pairwise_welch(pd.DataFrame({"x": [1]}))
