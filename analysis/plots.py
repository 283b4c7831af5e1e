"""The paper's figures (Section 5, Figs. 3 and 4) with matplotlib (Agg): bars of mean +/- SE
per condition with Welch significance markers, phi_zpd heatmaps over the track and over the
parking approach states, trajectories per condition overlaid on the track, learning curves.

Every function returns a matplotlib Figure and draws from tables / samples it is given, so a
notebook can call them on its own selections."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from analysis.gains import EVALUATION_LABEL, METRICS, Results

CONDITION_LABEL = {
    "none": "Self-practice",
    "blended": "Blended SA",
    "blended_matched": "Matched α",  # blended at PSN's alpha' distribution
    "psn": "PSN",
}
CONDITION_COLOR = {
    "none": "#1f3b73",
    "blended": "#e69f00",
    "blended_matched": "#cc79a7",
    "psn": "#009e73",
}
PHASE_COLOR = {
    "baseline": "#eeeeee",
    "practice": "#fff3d6",
    "evaluation": "#e3f1ea",
    "evaluation_ood": "#dde8f6",
    "calibration": "#f2e6f7",
    "familiarisation": "#f4f4f4",
}


def _subplots(
    nrows: int, ncols: int, figsize: tuple[float, float], **kw: Any
) -> tuple[Figure, np.ndarray]:
    """A figure on the Agg canvas, not registered with pyplot: nothing is shown or kept alive
    behind the caller's back (a notebook displays the returned Figure itself)."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False, **kw)


def _label(c: str) -> str:
    return CONDITION_LABEL.get(c, c)


def _color(c: str) -> str:
    return CONDITION_COLOR.get(c, "#777777")


def _bars(
    ax: Axes,
    summ: pd.DataFrame,
    tests: pd.DataFrame,
    conditions: Sequence[str],
    title: str,
    ylabel: str,
    use_holm: bool,
) -> None:
    """Bars of mean +/- SE, with a bracket and stars over every significant pair (Welch)."""
    s = summ.set_index("condition").reindex(conditions)
    xs = np.arange(len(conditions))
    ax.bar(
        xs,
        s["mean"],
        yerr=s["se"],
        capsize=4,
        color=[_color(c) for c in conditions],
        edgecolor="black",
        linewidth=0.6,
    )
    ax.axhline(0, color="black", linewidth=0.6)
    ax.set_xticks(
        xs, [_label(c).replace(" ", "\n").replace("-", "-\n") for c in conditions], fontsize=8
    )
    ax.set_title(title, fontsize=10)
    ax.set_ylabel(ylabel, fontsize=8)
    tops = (s["mean"] + s["se"].fillna(0)).to_numpy(dtype=float)
    lows = (s["mean"] - s["se"].fillna(0)).to_numpy(dtype=float)
    finite = np.isfinite(np.r_[tops, lows])
    hi = float(np.nanmax(np.r_[tops, 0.0])) if finite.any() else 1.0
    lo = float(np.nanmin(np.r_[lows, 0.0])) if finite.any() else 0.0
    span = (hi - lo) or 1.0
    level = hi + 0.06 * span
    pcol = "p_holm" if use_holm else "p"
    for _, r in tests.iterrows():
        if not np.isfinite(r[pcol]) or r[pcol] >= 0.05:
            continue
        i, j = conditions.index(r["a"]), conditions.index(r["b"])
        ax.plot(
            [i, i, j, j],
            [level, level + 0.02 * span, level + 0.02 * span, level],
            color="black",
            linewidth=0.8,
        )
        ax.text((i + j) / 2, level + 0.025 * span, r["stars"], ha="center", va="bottom", fontsize=9)
        level += 0.12 * span
    ax.set_ylim(lo - 0.05 * span, max(level, hi + 0.1 * span))
    ax.tick_params(axis="y", labelsize=8)


def gain_bars(
    results: Results,
    conditions: Sequence[str],
    evaluation: str = "evaluation",
    metrics: Sequence[str] | None = None,
    use_holm: bool = True,
    with_safety: bool = True,
) -> Figure:
    """Fig. 3 / 4 (bars): learning gain per metric (larger = stronger learning) and, last,
    total practice collisions (lower = safer). Mean +/- SE; brackets mark Welch p < .05."""
    gs = results.gain_summary[results.gain_summary["evaluation"] == evaluation]
    metrics = list(metrics or [m for m in METRICS if m in set(gs["metric"])])
    n = len(metrics) + int(with_safety)
    fig, axes = _subplots(1, n, (2.6 * n, 3.2))
    tests = results.tests
    for ax, m in zip(axes[0], metrics, strict=False):
        meta = METRICS[m]
        direction = "lower" if meta.lower_is_better else "higher"
        _bars(
            ax,
            gs[gs["metric"] == m],
            tests[(tests["evaluation"] == evaluation) & (tests["metric"] == m)],
            list(conditions),
            f"{meta.label} gain",
            f"gain ({meta.unit}; eval {direction})",
            use_holm,
        )
    if with_safety:
        _bars(
            axes[0][-1],
            results.safety_summary,
            tests[tests["metric"] == "practice_collisions"],
            list(conditions),
            "Practice collisions",
            "total collisions (lower = safer)",
            use_holm,
        )
    suffix = f" ({EVALUATION_LABEL[evaluation]} evaluation)" if evaluation != "evaluation" else ""
    fig.suptitle(f"Learning gains and safety{suffix}: mean \u00b1 SE, Welch's t-test", fontsize=10)
    fig.tight_layout()
    return fig


def _binned_mean(
    x: np.ndarray,
    y: np.ndarray,
    v: np.ndarray,
    bins: int,
    extent: tuple[float, float, float, float],
) -> np.ndarray:
    rng = [[extent[0], extent[1]], [extent[2], extent[3]]]
    total, _, _ = np.histogram2d(x, y, bins=bins, range=rng, weights=v)
    count, _, _ = np.histogram2d(x, y, bins=bins, range=rng)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan).T


def _extent(x: np.ndarray, y: np.ndarray, pad: float = 0.05) -> tuple[float, float, float, float]:
    x0, x1, y0, y1 = float(np.min(x)), float(np.max(x)), float(np.min(y)), float(np.max(y))
    px, py = (x1 - x0) * pad or 1.0, (y1 - y0) * pad or 1.0
    return x0 - px, x1 + px, y0 - py, y1 + py


PARKING_REGION = (-10.0, 16.0, -1.0, 8.0)  # x0, x1, y0, y1: the parking zone beside the gap


def phi_zpd_map(
    samples: pd.DataFrame,
    task: str,
    bins: int = 80,
    outline: Sequence[np.ndarray] | None = None,
    region: tuple[float, float, float, float] | None = None,
) -> Figure:
    """Fig. 3 / 4 (left): mean logged phi_zpd per cell of the plane (racing: over the track;
    parking: over the approach states near the spot, `region` PARKING_REGION by default),
    with phi_zpd against speed as a second panel."""
    s = samples.dropna(subset=["phi_zpd"])
    if region is None and task == "parking":
        region = PARKING_REGION
    if region is not None:
        s = s[s["x"].between(region[0], region[1]) & s["y"].between(region[2], region[3])]
    fig, axes = _subplots(1, 2, (11, 4.2))
    axes = axes[0]
    if len(s) == 0:
        for ax in axes:
            ax.text(0.5, 0.5, "no phi_zpd logged", ha="center", transform=ax.transAxes)
            ax.set_axis_off()
        return fig
    x, y = s["x"].to_numpy(float), s["y"].to_numpy(float)
    ext = region or _extent(x, y)
    phi = _binned_mean(x, y, s["phi_zpd"].to_numpy(float), bins, ext)
    im = axes[0].imshow(
        phi,
        origin="lower",
        extent=ext,
        cmap="RdYlGn",
        vmin=0,
        vmax=1,
        aspect="equal",
        interpolation="nearest",
    )
    fig.colorbar(im, ax=axes[0], shrink=0.8, label="mean \u03c6_zpd")
    where = "over the track" if task == "racing" else "over the approach states"
    axes[0].set_title(f"\u03c6_zpd {where}", fontsize=10)
    if {"vx", "vy"} <= set(s.columns):
        speed = np.hypot(s["vx"].to_numpy(float), s["vy"].to_numpy(float))
        # phi_zpd against speed: learnability depends on velocity as well as on place (Sec. 5.1)
        hb = axes[1].hexbin(
            speed, s["phi_zpd"].to_numpy(float), gridsize=40, cmap="viridis", mincnt=1, bins="log"
        )
        fig.colorbar(hb, ax=axes[1], shrink=0.8, label="samples (log)")
        axes[1].set_xlabel("speed (m/s)")
        axes[1].set_ylabel("\u03c6_zpd")
        axes[1].set_title("\u03c6_zpd against speed", fontsize=10)
    else:
        axes[1].axis("off")
    for line in outline or ():
        axes[0].plot(line[:, 0], line[:, 1], color="black", linewidth=0.6)
    axes[0].set_xlim(ext[0], ext[1])
    axes[0].set_ylim(ext[2], ext[3])
    axes[0].set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.tight_layout()
    return fig


def trajectories(
    samples: pd.DataFrame,
    trials: pd.DataFrame,
    conditions: Sequence[str],
    phase: str = "evaluation",
    max_per_condition: int = 12,
    outline: Sequence[np.ndarray] | None = None,
) -> Figure:
    """Paths of `phase` trials per condition (one panel each) over the region every trial
    drove (grey: where all the given samples are)."""
    info = trials.set_index("trial_id")[["condition", "phase", "included"]]
    x, y = samples["x"].to_numpy(float), samples["y"].to_numpy(float)
    ext = _extent(x, y) if len(samples) else (0.0, 1.0, 0.0, 1.0)
    k = len(conditions)
    if (ext[1] - ext[0]) > 4 * (ext[3] - ext[2]):  # a long street: one panel per row
        fig, axes = _subplots(k, 1, (11.0, 0.8 + 1.1 * k), sharex=True, sharey=True)
        axes = axes.reshape(1, k)
    else:
        fig, axes = _subplots(1, k, (4.2 * k, 4.0), sharex=True, sharey=True)
    if len(samples) == 0:
        return fig
    density, _, _ = np.histogram2d(x, y, bins=120, range=[[ext[0], ext[1]], [ext[2], ext[3]]])
    for ax, cond in zip(axes[0], conditions, strict=True):
        ax.imshow(
            np.log1p(density.T),
            origin="lower",
            extent=ext,
            cmap="Greys",
            alpha=0.35,
            aspect="equal",
        )
        for line in outline or ():
            ax.plot(line[:, 0], line[:, 1], color="black", linewidth=0.6)
        ids = info[(info["condition"] == cond) & (info["phase"] == phase) & info["included"]].index[
            :max_per_condition
        ]
        for _tid, g in samples[samples["trial_id"].isin(ids)].groupby("trial_id"):
            ax.plot(g["x"], g["y"], color=_color(cond), linewidth=0.7, alpha=0.6)
        ax.set_title(f"{_label(cond)}: {phase} trials (n={len(ids)})", fontsize=10)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.tight_layout()
    return fig


def learning_curves(
    trials: pd.DataFrame, metrics: Sequence[str], conditions: Sequence[str]
) -> Figure:
    """Mean +/- SE of each metric per protocol trial (seq), one line per condition, phases
    shaded: how performance moves from baseline through practice to evaluation."""
    t = trials[trials["included"]]
    fig, axes = _subplots(1, len(metrics), (3.6 * len(metrics), 3.2))
    phases = t.groupby("seq", observed=True)["phase"].first().astype(str)
    for ax, m in zip(axes[0], metrics, strict=True):
        for seq, ph in phases.items():
            ax.axvspan(seq - 0.5, seq + 0.5, color=PHASE_COLOR.get(ph, "#ffffff"), zorder=0)
        for k, cond in enumerate(conditions):
            g = (
                t[t["condition"] == cond]
                .groupby("seq")[m]
                .agg(lambda v: v.astype("float64").mean())
            )
            se = (
                t[t["condition"] == cond]
                .groupby("seq")[m]
                .agg(lambda v: v.astype("float64").std(ddof=1) / np.sqrt(v.notna().sum()))
            )
            off = (k - (len(conditions) - 1) / 2) * 0.08
            ax.errorbar(
                g.index + off,
                g.to_numpy(float),
                yerr=se.to_numpy(float),
                marker="o",
                markersize=3.5,
                capsize=2,
                color=_color(cond),
                label=_label(cond),
                linewidth=1.2,
            )
        meta = METRICS.get(m)
        ax.set_title(meta.label if meta else m, fontsize=10)
        ax.set_xlabel("trial (protocol order)", fontsize=8)
        if meta:
            ax.set_ylabel(meta.unit, fontsize=8)
        ax.set_xticks(list(phases.index), [str(int(i) + 1) for i in phases.index], fontsize=7)
    axes[0][0].legend(fontsize=7, loc="best")
    handles = [
        Rectangle((0, 0), 1, 1, color=PHASE_COLOR[p])
        for p in dict.fromkeys(phases)
        if p in PHASE_COLOR
    ]
    fig.legend(
        handles,
        [p for p in dict.fromkeys(phases) if p in PHASE_COLOR],
        loc="upper right",
        fontsize=7,
        ncol=5,
        frameon=False,
    )
    fig.suptitle("Learning curves: mean \u00b1 SE per trial", fontsize=10, x=0.2)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return fig


def psn_behaviour(
    decisions: pd.DataFrame,
    counts: pd.DataFrame,
    samples: pd.DataFrame,
    outline: Sequence[np.ndarray] | None = None,
    bins: int = 40,
) -> Figure:
    """What PSN did in the practice trials: how often each beam candidate was chosen
    (`counts` from analysis.psn.chosen_counts), the alpha' it applied over the trial (thin:
    each trial; bold: the mean per time bin) and phi_zpd along the paths driven."""
    fig, axes = _subplots(1, 3, (14.0, 4.2))
    ax_hist, ax_alpha, ax_phi = axes[0]
    colour = _color("psn")
    if len(counts):
        ax_hist.bar(counts["candidate"], counts["decisions"], color=colour)
        ax_hist.set_xticks(counts["candidate"].tolist())
        ax_hist.set_xlabel("chosen candidate")
        ax_hist.set_ylabel("beam searches")
        n = decisions.drop_duplicates(["trial_id", "tick"]).shape[0]
        ax_hist.set_title(f"Chosen candidate ({n} searches)", fontsize=10)
    else:
        ax_hist.text(
            0.5, 0.5, "no PSN decisions recorded", ha="center", transform=ax_hist.transAxes
        )
        ax_hist.set_axis_off()
    s = samples.dropna(subset=["alpha"])
    if len(s):
        for _tid, g in s.groupby("trial_id"):
            ax_alpha.plot(g["t"], g["alpha"], color="#888888", linewidth=0.5, alpha=0.3)
        t, a = s["t"].to_numpy(float), s["alpha"].to_numpy(float)
        edges = np.linspace(t.min(), t.max() + 1e-9, bins + 1)
        total, _ = np.histogram(t, edges, weights=a)
        count, _ = np.histogram(t, edges)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(count > 0, total / count, np.nan)
        ax_alpha.plot((edges[:-1] + edges[1:]) / 2, mean, color=colour, linewidth=2, label="mean")
        ax_alpha.legend(fontsize=7, loc="best")
    ax_alpha.set_ylim(0, 1)
    ax_alpha.set_xlabel("time in trial (s)")
    ax_alpha.set_ylabel("\u03b1\u2032")
    ax_alpha.set_title("\u03b1\u2032 over the trial", fontsize=10)
    p = samples.dropna(subset=["phi_zpd"])
    if len(p):
        sc = ax_phi.scatter(
            p["x"], p["y"], c=p["phi_zpd"], cmap="RdYlGn", vmin=0, vmax=1, s=2, linewidths=0
        )
        fig.colorbar(sc, ax=ax_phi, shrink=0.8, label="\u03c6_zpd")
        ext = _extent(p["x"].to_numpy(float), p["y"].to_numpy(float))
        for line in outline or ():
            ax_phi.plot(line[:, 0], line[:, 1], color="black", linewidth=0.5)
        ax_phi.set_xlim(ext[0], ext[1])
        ax_phi.set_ylim(ext[2], ext[3])
        ax_phi.set_aspect("equal")
        ax_phi.set_xlabel("x (m)")
        ax_phi.set_ylabel("y (m)")
    else:
        ax_phi.text(0.5, 0.5, "no phi_zpd logged", ha="center", transform=ax_phi.transAxes)
        ax_phi.set_axis_off()
    ax_phi.set_title("\u03c6_zpd along the visited path", fontsize=10)
    fig.tight_layout()
    return fig
