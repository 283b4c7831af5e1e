"""`psnlab power --study ID`: participants per condition for 80 % power, per learning metric and
pair of conditions, by resampling the study's own gains (a pilot study's answer to "how many do
we need?").

For each n of a grid, `sims` times: draw n gains with replacement from each condition's observed
(non-excluded) gains, run Welch's test (analysis.stats.welch_t_df_p) and count p < alpha. Power
is that fraction; n_for_80 is the smallest n of the grid with power >= 0.8 (NaN if none)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import pandas as pd

from analysis.dataset import StudyData, load
from analysis.gains import analyse
from analysis.stats import welch_t_df_p

N_GRID = (5, 10, 15, 20, 25, 30, 40, 50, 60, 80, 100)


def _power(a: np.ndarray, b: np.ndarray, n: int, sims: int, alpha: float,
           rng: np.random.Generator) -> float:
    xa = rng.choice(a, size=(sims, n), replace=True)
    xb = rng.choice(b, size=(sims, n), replace=True)
    _, _, p = welch_t_df_p(xa.mean(1), xa.var(1, ddof=1), n, xb.mean(1), xb.var(1, ddof=1), n)
    return float(np.mean(np.nan_to_num(p, nan=1.0) < alpha))


def power_table(data: StudyData, n_grid: Sequence[int] = N_GRID, sims: int = 1000,
                alpha: float = 0.05, target: float = 0.8, seed: int = 0) -> pd.DataFrame:
    """One row per (evaluation, metric, pair): observed n and mean difference, power at each n of
    the grid (columns `power_n<k>`) and `n_for_80`. Safety (practice collisions) included."""
    if any(n < 2 for n in n_grid):
        raise ValueError("every n of the grid must be >= 2")
    res = analyse(data)
    g = res.gains[~res.gains["excluded"].astype(bool)].rename(columns={"gain": "value"})
    s = res.safety[~res.safety["excluded"].astype(bool)].rename(
        columns={"practice_collisions": "value"}).assign(metric="practice_collisions",
                                                         evaluation="practice")
    values = pd.concat([g, s], ignore_index=True)
    rng = np.random.default_rng(seed)
    rows = []
    for (ev, metric), cell in values.groupby(["evaluation", "metric"], sort=False):
        for a, b in itertools.combinations(data.conditions, 2):
            xa = cell.loc[cell["condition"] == a, "value"].dropna().to_numpy(float)
            xb = cell.loc[cell["condition"] == b, "value"].dropna().to_numpy(float)
            row: dict[str, object] = {"evaluation": ev, "metric": metric, "a": a, "b": b,
                                      "n_a": len(xa), "n_b": len(xb)}
            if len(xa) < 2 or len(xb) < 2:
                rows.append(row)
                continue
            row["mean_diff"] = float(xa.mean() - xb.mean())
            need = np.nan
            for n in n_grid:
                pw = _power(xa, xb, int(n), sims, alpha, rng)
                row[f"power_n{n}"] = pw
                if np.isnan(need) and pw >= target:
                    need = int(n)
            row["n_for_80"] = need
            rows.append(row)
    return pd.DataFrame(rows)


def main(study_id: int) -> pd.DataFrame:
    """Print the power table of study `study_id` of the configured database."""
    from server.bench.report import table
    from server.config import get_settings

    try:
        data = load(get_settings().database_url, study_id=study_id)
    except LookupError as exc:
        raise SystemExit(f"psnlab power: {exc}") from None
    out = power_table(data)
    show = out[["evaluation", "metric", "a", "b", "n_a", "n_b", "mean_diff", "power_n20",
                "n_for_80"]].fillna("")
    print(f"Participants per condition for 80 % power (Welch, alpha = .05, resampling the "
          f"observed gains of study {study_id}; '' = not reached by n = {N_GRID[-1]}):")
    print(table(show.to_dict("records")))
    return out
