"""`psnlab power --study ID`: how many participants per condition give 80 % power, per learning
metric and pair of conditions, under the two-sample Welch's t-test at alpha = 0.05.

Method (a resampling power analysis): the study's per-participant learning gains
(`analysis.gains.learning_gains`) and practice collisions (`analysis.gains.safety`) of condition
a and condition b are taken as the populations. For a candidate n, R times: draw n gains from a's
and n from b's with replacement (bootstrap), run `analysis.stats.welch_ttest`, count p < 0.05;
power(n) is the share. Unfinished trials count at the time limit (the rule of `analysis.gains`,
the same gains as the report); n_penalised_a / n_penalised_b say how many of each group's trials
were so counted. n* = the smallest n with power >= 0.8: the grid N_GRID is walked up to the
first n that reaches it, then refined by bisection below it (power grows with n). NaN (printed
">300") when even the grid's largest n does not reach 80 % (no effect worth the study), and NaN
(printed "-") when a group has fewer than 2 finite values. The bootstrap treats the simulated
effect sizes as truth; with few participants per condition they are themselves uncertain, so n*
is an estimate.

Studies over days: the retention quantities of analysis/retention.py (retention change =
delayed - immediate evaluation, retained gain = delayed evaluation - baseline, per delayed
session) are resampled the same way, as `evaluation` = "retention_change, session K" /
"retained_gain, session K"."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.dataset import StudyData
from analysis.gains import learning_gains, safety, time_limit_s
from analysis.stats import welch_ttest

POWER = 0.8
LEVEL = 0.05
N_GRID = (5, 10, 15, 20, 30, 40, 60, 80, 100, 150, 200, 300)
SIMS = 400


def _power(
    a: np.ndarray, b: np.ndarray, n: int, sims: int, level: float, rng: np.random.Generator
) -> float:
    """Share of `sims` bootstrap studies with n per condition where Welch's p < level."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    hits = 0
    for _ in range(sims):
        r = welch_ttest(rng.choice(a, n), rng.choice(b, n))
        hits += bool(r.p < level)  # NaN (both resamples constant) counts as no detection
    return hits / sims


def n_for_power(
    a: np.ndarray,
    b: np.ndarray,
    rng: np.random.Generator,
    n_grid: tuple[int, ...] = N_GRID,
    sims: int = SIMS,
    power: float = POWER,
    level: float = LEVEL,
) -> tuple[float, dict[int, float]]:
    """(smallest n per condition with power >= `power`, NaN if the grid's largest does not
    reach it; power at each grid n). Between the first grid n that reaches the power and the one
    before it, n is refined by bisection (power grows with n)."""
    at = {n: _power(a, b, n, sims, level, rng) for n in n_grid}
    found = next((n for n in n_grid if at[n] >= power), None)
    if found is None:
        return float("nan"), at
    k = n_grid.index(found)
    lo, hi = (n_grid[k - 1] if k else 1), found
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if _power(a, b, mid, sims, level, rng) >= power:
            hi = mid
        else:
            lo = mid
    return float(hi), at


def _values(data: StudyData) -> pd.DataFrame:
    """Long table: condition, metric, evaluation, value, n_penalised (trials counted at the time
    limit; included participants only)."""
    g = learning_gains(data, keep_excluded=False)
    g = g[["participant_id", "condition", "metric", "evaluation", "gain", "n_penalised"]].rename(
        columns={"gain": "value"}
    )
    s = safety(data, keep_excluded=False)
    s = s.assign(
        metric="practice_collisions",
        evaluation="practice",
        value=s["practice_collisions"],
        n_penalised=0,
    )[g.columns]
    parts = [g, s]
    from analysis.retention import long_values, retention

    r = long_values(retention(data, keep_excluded=False))
    if len(r):
        r = r.assign(
            evaluation=[
                f"{kind}, session {int(k)}" for kind, k in zip(r["kind"], r["session"], strict=True)
            ]
        )
        parts.append(r[g.columns])
    out = pd.concat(parts, ignore_index=True)
    out["value"] = out["value"].astype("float64")
    return out[np.isfinite(out["value"])]


def power_table(
    data: StudyData, n_grid: tuple[int, ...] = N_GRID, sims: int = SIMS, seed: int = 0
) -> pd.DataFrame:
    """One row per (metric, evaluation, condition pair a < b in the protocol's order):
    n_a, n_b, n_penalised_a, n_penalised_b (trials counted at the time limit), mean_a, mean_b,
    hedges_g, p_observed, n_for_80 (NaN: not within the grid) and power_n<N> for every grid N."""
    rng = np.random.default_rng(seed)
    vals = _values(data)
    present = set(vals["condition"].astype(str))
    conds = [c for c in data.conditions if c in present]
    rows = []
    for (metric, ev), grp in vals.groupby(["metric", "evaluation"], sort=False):
        by = {c: grp.loc[grp["condition"].astype(str) == c, "value"].to_numpy() for c in conds}
        pen = {
            c: int(grp.loc[grp["condition"].astype(str) == c, "n_penalised"].sum()) for c in conds
        }
        for i, ca in enumerate(conds):
            for cb in conds[i + 1 :]:
                a, b = by[ca], by[cb]
                row: dict[str, object] = {
                    "metric": metric,
                    "evaluation": ev,
                    "a": ca,
                    "b": cb,
                    "n_a": len(a),
                    "n_b": len(b),
                    "n_penalised_a": pen[ca],
                    "n_penalised_b": pen[cb],
                }
                if len(a) < 2 or len(b) < 2:
                    rows.append({**row, "n_for_80": float("nan")})
                    continue
                obs = welch_ttest(a, b)
                n, at = n_for_power(a, b, rng, n_grid, sims)
                rows.append(
                    {
                        **row,
                        "mean_a": obs.mean_a,
                        "mean_b": obs.mean_b,
                        "hedges_g": obs.hedges_g,
                        "p_observed": obs.p,
                        "n_for_80": n,
                        **{f"power_n{k}": v for k, v in at.items()},
                    }
                )
    return pd.DataFrame(rows)


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3g}"
    return str(v)


def main(study_id: int, out: Path | None = None, sims: int = SIMS) -> pd.DataFrame:
    from analysis.dataset import load
    from server.config import get_settings
    from server.learners.simulate import results_dir

    try:
        data = load(get_settings().database_url, study_id=study_id)
    except LookupError as exc:
        raise SystemExit(f"psnlab power: {exc}") from None
    table = power_table(data, sims=sims, seed=study_id)
    if table.empty:
        raise SystemExit(f"psnlab power: study {study_id} has no learning gains to resample")
    out = out or results_dir(data.task, study_id)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "power.csv", index=False)
    enough = (table["n_a"] >= 2) & (table["n_b"] >= 2)
    table = table.assign(
        n_per_condition=[
            "-" if not ok else f">{N_GRID[-1]}" if math.isnan(v) else str(int(v))
            for v, ok in zip(table["n_for_80"], enough, strict=True)
        ]
    )
    cols = [
        "metric",
        "evaluation",
        "a",
        "b",
        "n_a",
        "n_b",
        "n_penalised_a",
        "n_penalised_b",
        "mean_a",
        "mean_b",
        "hedges_g",
        "p_observed",
        "n_per_condition",
    ]
    cols = [c for c in cols if c in table.columns]
    widths = {c: max(len(c), *(len(_fmt(v)) for v in table[c])) for c in cols}
    print(
        f"Participants per condition for {POWER:.0%} power (Welch, alpha = {LEVEL}), "
        f"{sims} bootstrap resamples per n; study {study_id}"
    )
    print(
        f"Unfinished laps / failed parking attempts count at the time limit, "
        f"{time_limit_s(data):g} s (n_penalised_a, n_penalised_b: trials so counted)"
    )
    print("  ".join(c.ljust(widths[c]) for c in cols))
    for _, r in table.iterrows():
        print("  ".join(_fmt(r[c]).ljust(widths[c]) for c in cols))
    print(f"wrote {out / 'power.csv'}")
    return table
