"""Retention and attrition of a study over days (a protocol with `sessions:`): the per-participant
retention quantities are analysis.gains' (`retention`, re-exported here), this module adds their
summaries and tests, the attrition and the learning curves over sessions.

Retention of participant p on metric m for a delayed session s (an evaluation in a session
after the last one with practice, `evaluation_role == "delayed"`, analysis.dataset), signed
like the learning gains so that larger is always better (lower-is-better metrics flip):
    retention_change = sign * (immediate - delayed)   the delayed evaluation against the
                       immediate one (the evaluation right after the last practice): 0 = all
                       kept, negative = forgotten, positive = better still
    retained_gain    = sign * (baseline - delayed)    what remains of the gain over the baseline
with each side the mean over p's included trials of that phase (the unfinished-trial rule of
analysis.gains applies: a lap not finished counts at the time limit). delay_h is the mean
delay since practice of p's delayed trials (hours). Parking splits in- and out-of-distribution
evaluations as its gains do.

Attrition: per condition and session, how many participants were assigned (consented),
reached the session (it was scheduled for them), started, completed, missed its window or
withdrew before completing it; retention_rate = completed / consented. Differential attrition
(arms losing participants at different rates) threatens the comparison (the participants who
stay are no longer randomised alike): `attrition_warnings` names each session where the rates
of two arms differ by 10 percentage points or more, or where Fisher's exact test of completed
versus not across the arms (two arms; a chi-square test for more) gives p < .05.

Tests: Welch's t-tests between conditions on both retention quantities, Holm-corrected within
each metric, session and quantity (analysis.stats.pairwise_welch), as for the gains."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy import stats as sps

from analysis import plots
from analysis.dataset import StudyData, session_names
from analysis.gains import (
    EVALUATIONS,
    KINDS,
    METRICS,
    long_values,
    metrics_for,
    penalised_values,
    retention,
    summary,
    time_limit_s,
)
from analysis.gains import has_retention as has_retention  # re-exported: the report uses it
from analysis.stats import pairwise_welch

SHORT = {"baseline": "base", "practice": "practice", "evaluation": "eval", "evaluation_ood": "OOD"}
DIFFERENTIAL_PP = 10.0  # percentage points between arms that earn a warning
LEVEL = 0.05


def retention_summary(ret: pd.DataFrame) -> pd.DataFrame:
    """Mean, SE, SD and n per (evaluation, metric, session, kind, condition), non-excluded."""
    v = long_values(ret)
    if v.empty:
        return pd.DataFrame(
            columns=["evaluation", "metric", "session", "kind", "condition", "n", "mean", "sd"]
        )
    return summary(v, "value", ["evaluation", "metric", "session", "kind", "condition"])


def retention_tests(
    data: StudyData, ret: pd.DataFrame, *, holm_correction: bool = True
) -> pd.DataFrame:
    """Welch's t-tests between every pair of conditions on each retention quantity, Holm
    within a metric x evaluation x session x kind."""
    v = long_values(ret)
    v = v[~v["excluded"].astype(bool)] if len(v) else v
    if v.empty:
        return pd.DataFrame()
    return pairwise_welch(
        v,
        groups=data.conditions,
        holm_correction=holm_correction,
        by=["evaluation", "session", "kind"],
    )


def attrition(data: StudyData) -> pd.DataFrame:
    """One row per condition x session: consented, reached, started, completed, missed,
    withdrawn (before completing it), retention_rate (completed / consented) and attrition
    (1 - retention_rate). Excluded participants are left out."""
    p = data.participants[~data.participants["excluded"].astype(bool)]
    consented = p[p["consent_at"].notna()]
    s = data.sessions
    s = s[s["participant_id"].isin(consented["participant_id"])] if len(s) else s
    names = dict(enumerate(session_names(data.study), 1))
    rows = []
    for cond in data.conditions:
        ids = set(consented.loc[consented["condition"] == cond, "participant_id"])
        withdrawn = set(
            p.loc[(p["status"] == "withdrawn") & p["participant_id"].isin(ids), "participant_id"]
        )
        for k in range(1, data.n_sessions + 1):
            sk = s[(s["session"] == k) & s["participant_id"].isin(ids)] if len(s) else s
            reached = set(sk["participant_id"]) if len(sk) else set()
            if k == 1:
                reached = set(ids)
            started = set(sk.loc[sk["status"].isin(["started", "completed"]), "participant_id"])
            completed = set(sk.loc[sk["status"] == "completed", "participant_id"])
            missed = set(sk.loc[sk["status"] == "missed", "participant_id"])
            rows.append(
                {
                    "condition": cond,
                    "session": k,
                    "session_name": names.get(k, f"Session {k}"),
                    "consented": len(ids),
                    "reached": len(reached),
                    "started": len(started),
                    "completed": len(completed),
                    "missed": len(missed),
                    "withdrawn": len((reached - completed) & withdrawn),
                    "retention_rate": len(completed) / len(ids) if ids else np.nan,
                }
            )
    out = pd.DataFrame(
        rows,
        columns=[
            "condition",
            "session",
            "session_name",
            "consented",
            "reached",
            "started",
            "completed",
            "missed",
            "withdrawn",
            "retention_rate",
        ],
    )
    out["attrition"] = 1.0 - out["retention_rate"]
    return out


def attrition_warnings(att: pd.DataFrame) -> list[str]:
    """A sentence per session whose attrition differs between the arms (module doc)."""
    out = []
    for k, g in att.groupby("session", sort=True):
        g = g[g["consented"] > 0]
        if len(g) < 2 or int(k) == 1 and (g["completed"] == g["consented"]).all():
            continue
        rates = (100.0 * g["attrition"]).to_numpy(float)
        spread = float(np.nanmax(rates) - np.nanmin(rates))
        table = np.array([g["completed"], g["consented"] - g["completed"]], dtype=float)
        p = np.nan
        if (table.sum(axis=1) > 0).all():
            if len(g) == 2:
                p = float(sps.fisher_exact(table.T)[1])
            else:
                p = float(sps.chi2_contingency(table, correction=False)[1])
        if spread >= DIFFERENTIAL_PP or (np.isfinite(p) and p < LEVEL):
            by = "; ".join(
                f"{plots._label(str(c))} {100 * a:.0f} %"
                for c, a in zip(g["condition"], g["attrition"], strict=True)
            )
            test = "Fisher's exact test" if len(g) == 2 else "chi-square test"
            ptxt = "n/a" if not np.isfinite(p) else f"{p:.3f}"
            name = g["session_name"].iloc[0]
            out.append(
                f"Differential attrition by {name} (session {int(k)}): {by} lost "
                f"(a spread of {spread:.0f} percentage points; {test} of completed vs not, "
                f"p = {ptxt}). The arms that remain may no longer be comparable: a threat "
                "to the validity of the retention comparison."
            )
    return out


def session_delays(data: StudyData) -> pd.Series:
    """Median hours from the previous session's end to each later session's start."""
    s = data.sessions
    if s.empty:
        return pd.Series(dtype="float64")
    return s.dropna(subset=["delay_h"]).groupby("session")["delay_h"].median()


def session_blocks(data: StudyData) -> pd.DataFrame:
    """Per participant, session and phase (protocol order): the mean of each metric over the
    included trials (unfinished ones at the time limit). The learning curves over sessions."""
    metrics = [m for m in metrics_for(data.task) if m in data.trials.columns]
    t = data.trials[data.trials["included"] & (data.trials["phase"] != "familiarisation")]
    values, _ = penalised_values(t, metrics, time_limit_s(data))
    t = t.assign(**{m: values[m] for m in metrics})
    t = t.assign(block=t["session"].astype(int).astype(str) + ":" + t["phase"].astype(str))
    order = t.sort_values("seq").drop_duplicates("block")[["block", "seq", "session", "phase"]]
    g = t.groupby(["participant_id", "condition", "block"], observed=True)[metrics].mean()
    out = g.reset_index().merge(order, on="block")
    return out.sort_values(["seq", "participant_id"]).reset_index(drop=True)


def session_curves(data: StudyData, metrics: list[str] | None = None) -> Figure:
    """Mean +/- SE per condition of each metric per session and phase block (baseline,
    practice and evaluation of day 1, ..., the retention test), sessions separated and their
    median delay since practice written at each later session's start."""
    metrics = metrics or [m for m in metrics_for(data.task) if m in data.trials.columns]
    blocks = session_blocks(data)
    order = blocks.drop_duplicates("block").sort_values("seq")
    pos = {b: i for i, b in enumerate(order["block"])}
    conds = data.conditions
    fig, axes = plots._subplots(1, len(metrics), (3.8 * len(metrics), 3.4))
    delays = session_delays(data)
    for ax, m in zip(axes[0], metrics, strict=True):
        prev = None
        for b, i in pos.items():
            k, ph = b.split(":", 1)
            ax.axvspan(i - 0.5, i + 0.5, color=plots.PHASE_COLOR.get(ph, "#ffffff"), zorder=0)
            if prev is not None and prev != k:
                ax.axvline(i - 0.5, color="#555555", linewidth=1.0, linestyle="--")
                d = delays.get(int(k))
                if d is not None and np.isfinite(d):
                    ax.text(
                        i - 0.45,
                        0.98,
                        f"+{d:.0f} h",
                        transform=ax.get_xaxis_transform(),
                        fontsize=7,
                        va="top",
                        color="#333333",
                    )
            prev = k
        for j, cond in enumerate(conds):
            sel = blocks[blocks["condition"] == cond]
            g = sel.groupby("block")[m]
            mean = g.mean()
            se = g.std(ddof=1) / np.sqrt(g.count())
            x = np.array([pos[b] for b in mean.index], float) + (j - (len(conds) - 1) / 2) * 0.08
            idx = np.argsort(x)
            ax.errorbar(
                x[idx],
                mean.to_numpy(float)[idx],
                yerr=se.to_numpy(float)[idx],
                marker="o",
                markersize=3.5,
                capsize=2,
                color=plots._color(cond),
                label=plots._label(cond),
                linewidth=1.2,
            )
        meta = METRICS.get(m)
        ax.set_title(meta.label if meta else m, fontsize=10)
        if meta:
            ax.set_ylabel(meta.unit, fontsize=8)
        names = session_names(data.study)
        labels = []
        for b in pos:
            k, ph = b.split(":", 1)
            labels.append(f"{names[int(k) - 1]}\n{SHORT.get(ph, ph)}")
        ax.set_xticks(list(pos.values()), labels, fontsize=6)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle("Learning curves over sessions: mean \u00b1 SE per session and phase", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return fig


@dataclass
class RetentionResults:
    """Everything the report shows of a study over days."""

    retention: pd.DataFrame
    summary: pd.DataFrame
    tests: pd.DataFrame
    attrition: pd.DataFrame
    warnings: list[str]


def analyse_retention(data: StudyData, *, holm_correction: bool = True) -> RetentionResults:
    ret = retention(data)
    att = attrition(data)
    return RetentionResults(
        ret,
        retention_summary(ret),
        retention_tests(data, ret, holm_correction=holm_correction),
        att,
        attrition_warnings(att),
    )


def _mean_se(m: float, se: float) -> str:
    if not np.isfinite(m):
        return ""
    return f"{m:.3g} \u00b1 {se:.2g}" if np.isfinite(se) else f"{m:.3g}"


def retention_table(data: StudyData, res: RetentionResults) -> pd.DataFrame:
    """One row per arm and session (the report's retention table): the session's role
    (interim, immediate or delayed evaluation), participants with an evaluation in it, the
    median delay since practice, and per metric the evaluation's mean \u00b1 SE and, for a
    delayed session, the retention change and retained gain (mean \u00b1 SE)."""
    metrics = [m for m in metrics_for(data.task) if m in data.trials.columns]
    splits = EVALUATIONS.get(data.task, ("evaluation",))
    t = data.trials[data.trials["included"] & data.trials["phase"].isin(list(splits))].copy()
    if t.empty:
        return pd.DataFrame(columns=["condition", "session", "role", "n"])
    values, _ = penalised_values(t, metrics, time_limit_s(data))
    t[metrics] = values[metrics]
    names = session_names(data.study)
    per = t.groupby(["condition", "session", "participant_id"], observed=True).agg(
        {**{m: "mean" for m in metrics}, "delay_since_practice_h": "mean"}
    )
    roles = t.groupby("session")["evaluation_role"].first()
    s = res.summary
    rows = []
    for (cond, k), g in per.groupby(level=["condition", "session"], observed=True):
        k = int(k)
        row: dict[str, object] = {
            "condition": plots._label(str(cond)),
            "session": f"{names[k - 1] if k <= len(names) else k} ({k})",
            "role": str(roles.get(k, "")),
            "n": int(len(g)),
            "delay since practice (h)": round(float(g["delay_since_practice_h"].median()), 1),
        }
        for m in metrics:
            v = g[m].astype("float64")
            se = float(v.std(ddof=1) / np.sqrt(v.count())) if v.count() > 1 else np.nan
            label = METRICS[m].label
            row[f"{label}: evaluation"] = _mean_se(float(v.mean()), se)
            for kind in KINDS:
                if s.empty:
                    continue
                x = s[
                    (s["condition"] == cond)
                    & (s["session"] == k)
                    & (s["metric"] == m)
                    & (s["kind"] == kind)
                    & (s["evaluation"] == splits[0])
                ]
                row[f"{label}: {kind.replace('_', ' ')}"] = (
                    _mean_se(float(x["mean"].iloc[0]), float(x["se"].iloc[0])) if len(x) else ""
                )
        rows.append(row)
    out = pd.DataFrame(rows)
    order = {plots._label(c): i for i, c in enumerate(data.conditions)}
    out["_k"] = [int(x.rsplit("(", 1)[1].rstrip(")")) for x in out["session"]]
    out["_c"] = out["condition"].map(order)
    return out.sort_values(["_k", "_c"]).drop(columns=["_k", "_c"]).reset_index(drop=True)


def tests_table(res: RetentionResults) -> pd.DataFrame:
    t = res.tests
    if t.empty:
        return t
    t = t.copy()
    t["quantity"] = t["kind"].map(KINDS)
    t["comparison"] = [
        f"{plots._label(str(a))} \u2212 {plots._label(str(b))}"
        for a, b in zip(t["a"], t["b"], strict=True)
    ]
    t["95% CI"] = [
        f"[{lo:.3g}, {hi:.3g}]" if np.isfinite(lo) else ""
        for lo, hi in zip(t["ci_low"], t["ci_high"], strict=True)
    ]
    cols = ["metric", "session", "quantity", "comparison", "n_a", "n_b", "mean_diff", "95% CI"]
    cols += ["t", "df", "p", "p_holm", "hedges_g", "stars"]
    return t[[c for c in cols if c in t.columns]]


def attrition_table(res: RetentionResults) -> pd.DataFrame:
    a = res.attrition.copy()
    a["condition"] = a["condition"].map(lambda c: plots._label(str(c)))
    a["session"] = [f"{n} ({k})" for n, k in zip(a["session_name"], a["session"], strict=True)]
    a["retention"] = ["" if not np.isfinite(r) else f"{100 * r:.0f} %" for r in a["retention_rate"]]
    return a[
        [
            "condition",
            "session",
            "consented",
            "reached",
            "started",
            "completed",
            "missed",
            "withdrawn",
            "retention",
        ]
    ]
