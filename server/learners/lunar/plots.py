"""Figures of the LunarLander study: the paper's bars (Figure, right: mean and standard error over
seeds, no assistance as a navy dashed line), the phi_zpd heatmap over (x, y) after 90 episodes
(Figure, left) and the learning curves."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

LABELS = {
    "none": "No AI assistance",
    "blended": "Blended (α=0.1)",
    "bragg": "Bragg et al. 2020",
    "reddy": "Reddy et al. 2018",
    "psn": "PSN (ours)",
    "psn_w1_0": "PSN, w1 = 0",
    "psn_phi_shuffled": "PSN, φ shuffled",
    "blended_matched": "Blended, matched α",
}
COLORS = {
    "blended": "#8da0cb",
    "bragg": "#66c2a5",
    "reddy": "#fc8d62",
    "psn": "#e5c494",
    "psn_w1_0": "#b3b3b3",
    "psn_phi_shuffled": "#a6d854",
    "blended_matched": "#e78ac3",
}
METRICS = [
    ("unassisted_return", "Unassisted return"),
    ("landing_rate", "Successful landings (unassisted, %)"),
    ("assisted_return", "Assisted return"),
    ("crashes", "Crashes during learning"),
]


def summary_table(results: pd.DataFrame) -> pd.DataFrame:
    """Mean and standard error over seeds of each metric, per method."""
    cols = [m for m, _ in METRICS] + ["training_return", "override_rate"]
    cols += [c for c in ("alpha_mean",) if c in results.columns]  # not in the earlier results
    g = results.groupby("method")[cols]
    mean, se = g.mean(), g.sem()
    table = pd.concat({"mean": mean, "se": se}, axis=1).swaplevel(axis=1).sort_index(axis=1)
    table[("seeds", "")] = results.groupby("method").seed.nunique()
    order = [m for m in LABELS if m in table.index]
    return table.loc[order]


def welch_tests(results: pd.DataFrame) -> pd.DataFrame:
    """Welch's t-test of every metric for every pair of methods over seeds (the analysis
    package's implementation), Holm-corrected within a metric; `mean_diff` is a − b."""
    from analysis.stats import pairwise_welch

    cols = [m for m, _ in METRICS]
    long = results.melt(id_vars=["method", "seed"], value_vars=cols, var_name="metric")
    return pairwise_welch(long, group="method", groups=["psn", *[m for m in LABELS if m != "psn"]])


def plot_results(results: pd.DataFrame, path: Path) -> None:
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.9))
    bars = [m for m in LABELS if m != "none" and m in set(results.method)]
    n_seeds = results.groupby("method").seed.nunique()
    for ax, (col, title) in zip(axes, METRICS, strict=True):
        scale = 100.0 if col == "landing_rate" else 1.0
        g = results.groupby("method")[col]
        mean, se = g.mean() * scale, g.sem().fillna(0.0) * scale
        ax.bar(
            range(len(bars)),
            [mean[m] for m in bars],
            yerr=[se[m] for m in bars],
            color=[COLORS[m] for m in bars],
            capsize=4,
            edgecolor="black",
            linewidth=0.6,
        )
        if "none" in mean:
            ax.axhline(
                mean["none"], color="navy", linestyle="--", linewidth=1.5, label=LABELS["none"]
            )
        ax.set_xticks(
            range(len(bars)), [LABELS[m] for m in bars], rotation=30, ha="right", fontsize=8
        )
        ax.set_title(title, fontsize=10)
        ax.axhline(0, color="grey", linewidth=0.5)
    axes[0].legend(fontsize=8, loc="best")
    seeds = ", ".join(f"{m} {n}" for m, n in n_seeds.items())
    fig.suptitle(
        f"LunarLander, {int(results.episodes.iloc[0])} training episodes; mean ± SE "
        f"over seeds ({seeds})",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_heatmap(files: list[Path], path: Path, bins: tuple[int, int] = (24, 16)) -> None:
    """Mean phi_zpd of evaluation-rollout states per (x, y) cell, pooled over PSN's seeds."""
    xy = np.concatenate([np.load(f)["xy"] for f in files])
    phi = np.concatenate([np.load(f)["phi"] for f in files])
    episode = int(np.load(files[0])["episode"])
    x_edges, y_edges = np.linspace(-1, 1, bins[0] + 1), np.linspace(-0.2, 1.6, bins[1] + 1)
    s, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], (x_edges, y_edges), weights=phi)
    n, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], (x_edges, y_edges))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    fig, ax = plt.subplots(figsize=(6, 4.2))
    im = ax.imshow(
        mean.T,
        origin="lower",
        extent=(-1, 1, -0.2, 1.6),
        aspect="auto",
        cmap="viridis",
        vmin=0,
        vmax=1,
    )
    fig.colorbar(im, ax=ax, label="φ_zpd (mean per cell)")
    ax.plot([-0.2, 0.2], [0, 0], color="yellow", linewidth=3, label="landing pad")
    ax.plot(0, 1.4, marker="v", color="red", markersize=9, linestyle="none", label="start")
    ax.set_xlabel("x (observation units)")
    ax.set_ylabel("y (observation units)")
    ax.set_title(
        f"φ_zpd after {episode} episodes, {len(files)} PSN seed(s), {len(phi)} states", fontsize=10
    )
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_curves(curves: pd.DataFrame, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, col in zip(axes, ("unassisted_return", "assisted_return"), strict=True):
        for m in LABELS:
            c = curves[curves.method == m]
            if c.empty:
                continue
            g = c.groupby("episode")[col]
            mean, se = g.mean(), g.sem().fillna(0.0)
            color = "navy" if m == "none" else COLORS[m]
            ax.plot(
                mean.index,
                mean.values,
                label=LABELS[m],
                color=color,
                linestyle="--" if m == "none" else "-",
            )
            ax.fill_between(mean.index, mean - se, mean + se, color=color, alpha=0.2)
        ax.set_xlabel("training episode")
        ax.set_title(col.replace("_", " "), fontsize=10)
    axes[0].set_ylabel("greedy evaluation return")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_all(out: Path, episodes: int) -> None:
    results = pd.read_csv(out / "results.csv")
    results = results[results.episodes == episodes]
    if results.empty:
        raise ValueError(f"no results for {episodes} episodes in {out / 'results.csv'}")
    plot_results(results, out / "lunar_results.png")
    if results.groupby("method").seed.nunique().min() >= 2:
        welch_tests(results).to_csv(out / "tests.csv", index=False)
    curves = pd.read_csv(out / "curves.csv")
    plot_curves(curves[curves.episodes == episodes], out / "lunar_curves.png")
    heat = sorted(out.glob(f"phi_heatmap_seed*_ep{episodes}.npz"))
    if heat:
        plot_heatmap(heat, out / "lunar_phi_heatmap.png")


SWEEP_METRICS = [
    ("unassisted_return", "Unassisted return"),
    ("landing_rate", "Successful landings (unassisted, %)"),
    ("crashes", "Crashes during learning"),
]


def plot_sweep(rows: pd.DataFrame, path: Path) -> list[str]:
    """A sweep's parameter sets side by side: each seed a dot, mean ± SE over seeds a bar
    (`rows`: sweep.csv's rows of one episode count). Returns the sets' labels, in order."""
    keys = sorted(rows.params.unique())
    params = [c for c in rows.columns if c.startswith("param_")]
    varying = [c for c in params if rows[c].nunique() > 1] or params
    first = rows.drop_duplicates("params").set_index("params")
    labels = [
        "\n".join(f"{c.removeprefix('param_')} = {first.loc[k, c]}" for c in varying) for k in keys
    ]
    fig, axes = plt.subplots(1, len(SWEEP_METRICS), figsize=(4.2 * len(SWEEP_METRICS), 3.9))
    for ax, (col, title) in zip(axes, SWEEP_METRICS, strict=True):
        scale = 100.0 if col == "landing_rate" else 1.0
        for i, k in enumerate(keys):
            v = rows.loc[rows.params == k, col].to_numpy(dtype=float) * scale
            se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0
            ax.bar(i, v.mean(), yerr=se, color="#8da0cb", capsize=4, edgecolor="black", lw=0.6)
            ax.plot(np.full(len(v), i), v, "o", color="black", markersize=3)
        ax.set_xticks(range(len(keys)), labels, fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.axhline(0, color="grey", linewidth=0.5)
    n = rows.groupby("params").seed.nunique()
    fig.suptitle(
        f"LunarLander sweep, {int(rows.episodes.iloc[0])} training episodes; mean ± SE over "
        f"{n.min()}–{n.max()} seeds per parameter set (dots: seeds)"
        if n.min() != n.max()
        else f"LunarLander sweep, {int(rows.episodes.iloc[0])} training episodes; mean ± SE "
        f"over {n.min()} seeds per parameter set (dots: seeds)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return labels
