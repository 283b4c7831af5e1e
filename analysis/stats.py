"""Welch's two-sample t-test (the paper's test for every bar of Figs. 3 and 4, Section 5) and
the tidy table of every metric x every pair of conditions, with optional Holm correction."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
from scipy import special, stats


@dataclass(frozen=True)
class WelchResult:
    """Welch's t-test of a vs b. `mean_diff` and `ci95` are for mean(a) - mean(b)."""

    t: float
    df: float  # Welch-Satterthwaite degrees of freedom
    p: float  # two-sided
    mean_diff: float
    ci95: tuple[float, float]
    hedges_g: float  # standardised mean difference (pooled SD), small-sample corrected
    n_a: int
    n_b: int
    mean_a: float
    mean_b: float
    se_diff: float


def _clean(x: Sequence[float] | np.ndarray | pd.Series, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float).ravel()
    arr = arr[np.isfinite(arr)]
    if arr.size < 2:
        raise ValueError(
            f"welch_ttest: group {name} needs at least 2 finite values, has {arr.size}"
        )
    return arr


def welch_t_df_p(
    mean_a: np.ndarray | float,
    var_a: np.ndarray | float,
    n_a: np.ndarray | int,
    mean_b: np.ndarray | float,
    var_b: np.ndarray | float,
    n_b: np.ndarray | int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Welch's t, Welch-Satterthwaite df and two-sided p from group summaries (vectorised; the
    one implementation of the formula, used by welch_ttest and by the power resampling)."""
    qa, qb = np.asarray(var_a, float) / n_a, np.asarray(var_b, float) / n_b
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (np.asarray(mean_a, float) - np.asarray(mean_b, float)) / np.sqrt(qa + qb)
        df = (qa + qb) ** 2 / (qa**2 / (np.asarray(n_a) - 1) + qb**2 / (np.asarray(n_b) - 1))
    p = 2.0 * stats.t.sf(np.abs(t), df)
    return t, df, p


def welch_ttest(
    a: Sequence[float] | np.ndarray | pd.Series, b: Sequence[float] | np.ndarray | pd.Series
) -> WelchResult:
    """Welch's unequal-variance t-test; NaN/inf values are dropped first.

    t = (mean_a - mean_b) / sqrt(v_a/n_a + v_b/n_b), df by Welch-Satterthwaite:
    df = (v_a/n_a + v_b/n_b)^2 / ((v_a/n_a)^2/(n_a-1) + (v_b/n_b)^2/(n_b-1)).
    Hedges' g = J * (mean_a - mean_b) / s_pooled with the exact correction
    J = Gamma(m/2) / (sqrt(m/2) Gamma((m-1)/2)), m = n_a + n_b - 2.
    When both groups have zero variance, t, p, df and g are NaN (as in scipy)."""
    xa, xb = _clean(a, "a"), _clean(b, "b")
    na, nb = xa.size, xb.size
    ma, mb = float(xa.mean()), float(xb.mean())
    va, vb = float(xa.var(ddof=1)), float(xb.var(ddof=1))
    qa, qb = va / na, vb / nb
    se = math.sqrt(qa + qb)
    diff = ma - mb
    if se == 0.0:
        nan = float("nan")
        return WelchResult(nan, nan, nan, diff, (diff, diff), nan, na, nb, ma, mb, 0.0)
    t, df, p = (float(v) for v in welch_t_df_p(ma, va, na, mb, vb, nb))
    half = float(stats.t.ppf(0.975, df)) * se
    m = na + nb - 2
    s_pooled = math.sqrt(((na - 1) * va + (nb - 1) * vb) / m)
    j = math.exp(special.gammaln(m / 2) - special.gammaln((m - 1) / 2)) / math.sqrt(m / 2)
    g = j * diff / s_pooled if s_pooled > 0 else float("nan")
    return WelchResult(
        float(t), float(df), p, diff, (diff - half, diff + half), float(g), na, nb, ma, mb, se
    )


def holm(pvalues: Sequence[float] | np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p-values (NaN stays NaN and is not counted in the family)."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full_like(p, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    if ok.size == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    m = order.size
    adjusted = np.maximum.accumulate((m - np.arange(m)) * p[order])
    out[order] = np.minimum(adjusted, 1.0)
    return out


def stars(p: float) -> str:
    """Significance marker used on the figures: *** p<.001, ** p<.01, * p<.05, else 'ns'."""
    if not np.isfinite(p):
        return ""
    return "***" if p < 0.001 else "**" if p < 0.01 else "*" if p < 0.05 else "ns"


TEST_COLUMNS = [
    "metric",
    "a",
    "b",
    "n_a",
    "n_b",
    "mean_a",
    "mean_b",
    "mean_diff",
    "ci_low",
    "ci_high",
    "t",
    "df",
    "p",
    "p_holm",
    "hedges_g",
    "stars",
]


def pairwise_welch(
    values: pd.DataFrame,
    *,
    value: str = "value",
    metric: str = "metric",
    group: str = "condition",
    groups: Sequence[str] | None = None,
    holm_correction: bool = True,
    by: Sequence[str] = (),
) -> pd.DataFrame:
    """Welch's t-test for every metric x every pair of groups, as one tidy row each.

    `values` is long: one row per (unit, metric) with columns `metric`, `group` and `value`
    (plus any `by` columns, e.g. the evaluation split of parking). The Holm family is the set of
    pairs of one metric (within one `by` cell): the question asked of a metric is "which
    conditions differ", so its pairwise comparisons are corrected together. `stars` uses p_holm
    when the correction is on, else p. A pair with fewer than 2 values in a group gets NaN."""
    missing = {value, metric, group, *by} - set(values.columns)
    if missing:
        raise ValueError(f"pairwise_welch: missing columns {sorted(missing)}")
    present = list(pd.unique(values[group].dropna()))
    order = [g for g in (groups or present) if g in present]
    rows: list[dict] = []
    keys = [*by, metric]
    for key, cell in values.groupby(keys, sort=False, observed=True):
        key = key if isinstance(key, tuple) else (key,)
        family: list[dict] = []
        for a, b in itertools.combinations(order, 2):
            row = dict(zip(keys, key, strict=True))
            row.update(a=a, b=b)
            try:
                r = welch_ttest(
                    cell.loc[cell[group] == a, value], cell.loc[cell[group] == b, value]
                )
                d = asdict(r)
                d["ci_low"], d["ci_high"] = d.pop("ci95")
                d.pop("se_diff")
                row.update(d)
            except ValueError:
                row.update(
                    n_a=int(cell.loc[cell[group] == a, value].notna().sum()),
                    n_b=int(cell.loc[cell[group] == b, value].notna().sum()),
                )
            family.append(row)
        p = np.array([r.get("p", np.nan) for r in family], dtype=float)
        adj = holm(p)
        for entry, pa in zip(family, adj, strict=True):
            entry["p_holm"] = float(pa) if holm_correction else np.nan
            entry["stars"] = stars(entry["p_holm"] if holm_correction else entry.get("p", np.nan))
        rows.extend(family)
    cols = [*by, *TEST_COLUMNS]
    out = pd.DataFrame(rows).reindex(columns=cols)
    for c in ("n_a", "n_b"):
        out[c] = out[c].astype("Int64")
    return out
