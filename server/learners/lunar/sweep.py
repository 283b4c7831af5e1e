"""`psnlab sweep --grid sweep.yaml`: LunarLander students over a grid (or a list) of parameter
sets and seeds, locally or on a Dask cluster (`--cluster ADDRESS`, server/learners/cluster.py).

The grid file:

    study: lunar
    seeds: 3            # seeds 0..2 of every parameter set
    episodes: 60
    grid:               # every combination (or `points:`, a list of parameter sets)
      method: [psn]
      psn.beam: [2, 3]  # a dotted name sets a field of a nested config (StudentConfig.psn)
      psn.alpha: [0.1, 0.3]

A parameter is `method` or a field of `StudentConfig` (student.py). Each (parameter set, seed)
is one task, `run_student(method, seed, config)`; its row is appended to `OUT/sweep.csv` as it
finishes (a rerun skips the rows already there). `OUT/summary.csv` has the mean and the standard
error over seeds of every parameter set, `OUT/sweep.png` the sets side by side (plots.py)."""

from __future__ import annotations

import itertools
import json
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from server.learners.lunar.methods import METHODS
from server.learners.lunar.student import StudentConfig

METRICS = ("unassisted_return", "assisted_return", "training_return", "landing_rate", "crashes")


def points_of(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The parameter sets of a grid file's `grid` (every combination) or `points` (a list)."""
    if ("grid" in spec) == ("points" in spec):
        raise ValueError("a sweep file has exactly one of `grid` and `points`")
    if "points" in spec:
        points = [dict(p) for p in spec["points"]]
    else:
        grid = {k: v if isinstance(v, list) else [v] for k, v in dict(spec["grid"]).items()}
        points = [
            dict(zip(grid, combo, strict=True)) for combo in itertools.product(*grid.values())
        ]
    if not points:
        raise ValueError("a sweep needs at least one parameter set")
    return points


def config_of(params: dict[str, Any], episodes: int) -> tuple[str, StudentConfig]:
    """The method and the student's config of one parameter set (ValueError on unknown names)."""
    method = str(params.get("method", "psn"))
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    if method == "blended_matched" and "matched_alpha" not in params:
        raise ValueError("blended_matched in a sweep needs a matched_alpha parameter")
    cfg = StudentConfig(episodes=episodes)
    for name, value in params.items():
        if name != "method":
            cfg = _set(cfg, name.split("."), value, name)
    return method, cfg


def _set(obj: Any, path: list[str], value: Any, full: str) -> Any:
    names = {f.name for f in fields(obj)}
    if path[0] not in names:
        raise ValueError(f"unknown parameter {full!r}")
    if len(path) == 1:
        return replace(obj, **{path[0]: value})
    inner = getattr(obj, path[0])
    if not is_dataclass(inner):
        raise ValueError(f"unknown parameter {full!r}")
    return replace(obj, **{path[0]: _set(inner, path[1:], value, full)})


def _key(params: dict[str, Any]) -> str:
    return json.dumps(params, sort_keys=True)


def main(
    grid: Path,
    out: Path = Path("results/sweep"),
    workers: int = 2,
    cluster: str | None = None,
    quiet: bool = False,
) -> pd.DataFrame:
    """Run the sweep of `grid` into `out`; returns the summary (one row per parameter set)."""
    from server.learners import cluster as engine
    from server.learners.lunar.study import _append_csv, run_student

    spec = yaml.safe_load(Path(grid).read_text())
    if spec.get("study", "lunar") != "lunar":
        raise ValueError("only the lunar study can be swept yet (study: lunar)")
    seeds, episodes = int(spec.get("seeds", 2)), int(spec.get("episodes", 300))
    if seeds < 1 or episodes < 1:
        raise ValueError("seeds and episodes must be at least 1")
    points = points_of(spec)
    configs = {_key(p): config_of(p, episodes) for p in points}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = out / "sweep.csv"
    done: set[tuple[str, int]] = set()
    if table.exists():
        prev = pd.read_csv(table)
        done = {
            (k, int(s))
            for k, s, e in zip(prev.params, prev.seed, prev.episodes, strict=True)
            if e == episodes
        }
    tasks: list[engine.Task] = []
    for p in points:
        k = _key(p)
        method, cfg = configs[k]
        tasks += [((k, s), (method, s, cfg)) for s in range(seeds) if (k, s) not in done]
    for key, res in engine.run(run_student, tasks, cluster, workers=workers):
        assert isinstance(key, tuple)
        k, seed = str(key[0]), int(key[1])
        params = {f"param_{n}": v for n, v in json.loads(k).items()}
        _append_csv(table, [{"params": k, **params, **res["summary"]}])
        if not quiet:
            print(f"{k} seed {seed}: {res['summary']['unassisted_return']:.2f}", flush=True)
    rows = pd.read_csv(table)
    rows = rows[rows.episodes == episodes]
    rows = rows[rows.params.isin(configs)]
    summary = summarise(rows)
    summary.to_csv(out / "summary.csv", index=False)
    if not rows.empty:
        from server.learners.lunar.plots import plot_sweep

        plot_sweep(rows, out / "sweep.png")
    if not quiet:
        print(format_summary(summary).to_string(index=False))
        print(f"\nwrote {table}, {out / 'summary.csv'} and {out / 'sweep.png'}")
    return summary


def summarise(rows: pd.DataFrame) -> pd.DataFrame:
    """Mean and standard error (ddof 1, over seeds) of each metric per parameter set."""
    out = []
    for k, g in rows.groupby("params", sort=True):
        r: dict[str, Any] = {"params": k, "n": len(g)}
        for m in METRICS:
            v = g[m].to_numpy(dtype=float)
            r[f"{m}_mean"] = float(v.mean())
            r[f"{m}_se"] = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")
        out.append(r)
    return pd.DataFrame(out)


def format_summary(summary: pd.DataFrame) -> pd.DataFrame:
    """The summary as `mean ± SE` strings, one column per metric."""
    shown = pd.DataFrame({"params": summary.params, "n": summary.n})
    for m in METRICS:
        shown[m] = [
            f"{a:.2f} ± {b:.2f}"
            for a, b in zip(summary[f"{m}_mean"], summary[f"{m}_se"], strict=True)
        ]
    return shown
