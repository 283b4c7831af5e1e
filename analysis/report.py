"""`psnlab report --study ID [--out DIR]`: a self-contained HTML report of a study (figures as
base64 PNG, tables, a methods paragraph with n per condition, the exclusions and the tests used)
and its tables as CSV, laid out like the paper's results section (Section 5)."""

from __future__ import annotations

import base64
import html
import io
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from analysis import plots, psn, retention
from analysis.dataset import StudyData, load, with_criteria
from analysis.gains import (
    EVALUATION_LABEL,
    EVALUATIONS,
    METRICS,
    PENALISED_METRICS,
    Results,
    analyse,
    metrics_for,
    penalised_trials,
    time_limit_s,
)
from analysis.world import outline

FIGURE_SAMPLE_ROWS = 400_000  # samples read for the maps and paths (a uniform subsample)
NOT_COMPUTED = "Could not compute"  # how every sentence of the report's gaps begins


def figure_samples(data: StudyData, max_rows: int = FIGURE_SAMPLE_ROWS) -> pd.DataFrame:
    """A uniform subsample (every k-th tick) of the study's positions, speed and phi_zpd:
    enough for the heatmaps and trajectories, without reading every sample."""
    n = data.n_samples()
    every = max(1, math.ceil(n / max_rows))
    return data.load_samples(columns=["x", "y", "vx", "vy", "phi_zpd"], every=every)


def make_figures(
    data: StudyData, results: Results, samples: pd.DataFrame | None = None
) -> dict[str, Figure]:
    """The report's figures, by name."""
    conds = data.conditions
    task = data.task
    samples = figure_samples(data) if samples is None else samples
    lines = outline(task)
    figs: dict[str, Figure] = {}
    for ev in EVALUATIONS.get(task, ("evaluation",)) if conds else ():
        figs[f"gains_{ev}"] = plots.gain_bars(
            results, conds, evaluation=ev, metrics=metrics_for(task), with_safety=ev == "evaluation"
        )
    figs["phi_zpd"] = plots.phi_zpd_map(samples, task, outline=lines)
    if conds:  # a panel per condition that has participants
        figs["trajectories"] = plots.trajectories(samples, data.trials, conds, outline=lines)
    metrics = [m for m in metrics_for(task) if m in data.trials.columns]
    if metrics and data.trials["included"].any():  # else not_computed() says why not
        figs["learning_curves"] = plots.learning_curves(data.trials, metrics, conds)
    return figs


def _png(fig: Figure, path: Path | None = None) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    if path is not None:
        path.write_bytes(buf.getvalue())
    return base64.b64encode(buf.getvalue()).decode()


def _lower(label: str) -> str:
    """Sentence case, keeping acronyms (DTW)."""
    return label if label[1:2].isupper() else label[:1].lower() + label[1:]


def _fmt_p(p: float) -> str:
    if not np.isfinite(p):
        return "n/a"
    return "< .001" if p < 0.001 else f"= {p:.3f}".replace("0.", ".", 1)


def _table(df: pd.DataFrame, floatfmt: str = "{:.3g}") -> str:
    def cell(v: object) -> str:
        if isinstance(v, float | np.floating):
            return "" if not np.isfinite(v) else floatfmt.format(v)
        return html.escape("" if v is None or v is pd.NA else str(v))

    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{cell(v)}</td>" for v in row) + "</tr>"
        for row in df.itertuples(index=False)
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _n_per_condition(data: StudyData) -> dict[str, tuple[int, int]]:
    p = data.participants
    out = {}
    for c in data.conditions:
        sel = p[p["condition"] == c]
        out[c] = (int((~sel["excluded"]).sum()), int(sel["excluded"].sum()))
    return out


def methods_paragraph(data: StudyData, holm_correction: bool = True) -> str:
    """The methods paragraph: design, n per condition, exclusions, metrics and tests."""
    proto = data.study.get("protocol") or {}
    phases = ", ".join(
        f"{ph.get('trials', 1)} {ph.get('name', '?').replace('_', ' ')}"
        for ph in proto.get("phases", [])
    )
    if proto.get("sessions"):  # sessions over days: each with its phases and its window
        names = [str(x.get("name") or f"Session {k}") for k, x in enumerate(proto["sessions"], 1)]
        of: dict[int, list[str]] = {}
        for ph in proto.get("phases", []):
            of.setdefault(int(ph.get("session") or 1), []).append(
                f"{ph.get('trials', 1)} {ph.get('name', '?').replace('_', ' ')}"
            )
        parts = []
        for k, x in enumerate(proto["sessions"], 1):
            when = (
                f" (opening {x['opens_after_h']:g} h after {names[k - 2]} ended, for "
                f"{x['window_h']:g} h)"
                if k > 1 and x.get("opens_after_h") is not None
                else ""
            )
            parts.append(f"{html.escape(names[k - 1])}{when}: {', '.join(of.get(k, []))}")
        phases = "; ".join(parts) + ";"
    n = _n_per_condition(data)
    total = sum(v[0] for v in n.values())
    per = "; ".join(f"{plots._label(c)} n = {v[0]}" for c, v in n.items())
    excl_p = data.participants[data.participants["excluded"]]
    excl_t = data.trials[data.trials["excluded"] & ~data.trials["participant_excluded"]]
    incomplete = data.trials[
        (data.trials["status"] != "completed")
        & ~data.trials["excluded"]
        & ~data.trials["participant_excluded"]
    ]
    reasons = ", ".join(sorted({str(r) for r in excl_p["exclusion_reason"].dropna()})) or "none"
    direction = {True: "baseline \u2212 evaluation", False: "evaluation \u2212 baseline"}
    metric_text = ", ".join(
        f"{_lower(METRICS[m].label)} ({direction[METRICS[m].lower_is_better]})"
        for m in metrics_for(data.task)
    )
    split = (
        " Parking gains are computed separately for the in-distribution and the "
        "out-of-distribution evaluation trials."
        if data.task == "parking"
        else ""
    )
    timed = [m for m in metrics_for(data.task) if m in PENALISED_METRICS]
    if timed:  # the unfinished-trial rule of analysis.gains, and how often it applied
        pen = penalised_trials(data)
        by = "; ".join(
            f"{plots._label(c)} {int((pen['condition'] == c).sum())}" for c in data.conditions
        )
        what = ", ".join(f"{_lower(METRICS[m].label)}: {PENALISED_METRICS[m]}" for m in timed)
        split += (
            f" A baseline or evaluation trial that ran to its end unfinished ({what}) "
            f"counts at the trial's time limit, {time_limit_s(data):g} s, so that no "
            f"participant drops out of the gain: {len(pen)} trial(s) were so penalised "
            f"({by}); the summary table gives the count beside each gain."
        )
    k = len(data.participants["condition"].cat.categories)  # the protocol's conditions
    pairs = {1: "the one pairwise comparison", 3: "the three pairwise comparisons"}.get(
        k * (k - 1) // 2, f"the {k * (k - 1) // 2} pairwise comparisons"
    )
    correction = (
        f"p-values are Holm-corrected within {pairs} of each metric"
        if holm_correction
        else "p-values are uncorrected"
    )
    if k < 2:
        correction = "with one condition there is no pairwise comparison"
    return (
        f"<p><b>Design.</b> Each participant completed {phases} trials ({data.task}); practice "
        f"trials were assisted according to the assigned condition, all other trials were "
        f"unassisted. We analysed {total} participants ({per}). "
        f"{len(excl_p)} participant(s) were excluded (reasons: {html.escape(reasons)}) and "
        f"{len(excl_t)} further trial(s) were excluded; {len(incomplete)} trial(s) did not "
        f"complete and were left out.</p>"
        f"<p><b>Measures.</b> The learning gain of a participant on a metric is the mean over "
        f"the baseline trials minus the mean over the evaluation trials, signed so that larger "
        f"values indicate stronger learning: {metric_text}.{split} Safety is the total number "
        f"of collisions during the practice trials (lower is safer). Per-trial metrics are "
        f"those the server computed at the end of each trial.</p>"
        f"<p><b>Statistics.</b> Conditions are compared pairwise with two-sided two-sample "
        f"Welch's t-tests (unequal variances, Welch\u2013Satterthwaite degrees of freedom); we "
        f"report the difference of means with its 95% confidence interval and Hedges' g "
        f"(pooled SD, small-sample corrected); {correction}. Bars show mean \u00b1 standard "
        f"error; * p &lt; .05, ** p &lt; .01, *** p &lt; .001.</p>"
    )


def results_sentences(data: StudyData, results: Results) -> str:
    """One sentence per significant comparison, in the paper's style."""
    out = []
    t = results.tests
    for _, r in t.iterrows():
        p = r["p_holm"] if np.isfinite(r["p_holm"]) else r["p"]
        if not np.isfinite(p) or p >= 0.05:
            continue
        what = (
            "practice collisions"
            if r["metric"] == "practice_collisions"
            else f"{_lower(METRICS[r['metric']].label)} gain"
        )
        if r["evaluation"] == "evaluation_ood":
            what += " (out-of-distribution)"
        # say it from the larger group's side: its mean first, a positive difference
        k = 1.0 if r["mean_diff"] > 0 else -1.0
        hi, lo = (r["a"], r["b"]) if k > 0 else (r["b"], r["a"])
        m_hi, m_lo = (r["mean_a"], r["mean_b"]) if k > 0 else (r["mean_b"], r["mean_a"])
        c_lo, c_hi = sorted((k * r["ci_low"], k * r["ci_high"]))
        word = "more" if r["metric"] == "practice_collisions" else "larger"
        out.append(
            f"{plots._label(hi)} had {word} {what} than {plots._label(lo)} "
            f"({m_hi:.3g} vs {m_lo:.3g}; difference {k * r['mean_diff']:.3g}, 95% CI "
            f"[{c_lo:.3g}, {c_hi:.3g}], t({r['df']:.1f}) = {k * r['t']:.2f}, "
            f"p {_fmt_p(p)}, g = {k * r['hedges_g']:.2f})."
        )
    if not out and not np.isfinite(t["p"].astype("float64")).any():
        return (
            f"<p>{NOT_COMPUTED} a pairwise test; <i>What could not be computed</i> below "
            "says why.</p>"
        )
    if not out:
        return "<p>No pairwise difference reached p &lt; .05.</p>"
    return "<ul>" + "".join(f"<li>{html.escape(s)}</li>" for s in out) + "</ul>"


def _summary_table(results: Results) -> pd.DataFrame:
    g = results.gain_summary.copy()
    g["quantity"] = [
        f"{METRICS[m].label} gain" + (" (OOD)" if e == "evaluation_ood" else "")
        for m, e in zip(g["metric"], g["evaluation"], strict=True)
    ]
    s = results.safety_summary.assign(quantity="Practice collisions")
    both = pd.concat([g, s], ignore_index=True)
    both["condition"] = both["condition"].map(plots._label)
    both["mean \u00b1 SE"] = [
        f"{m:.3g} \u00b1 {e:.2g}" if np.isfinite(e) else f"{m:.3g}"
        for m, e in zip(both["mean"], both["se"], strict=True)
    ]
    timed = both["metric"].isin(list(PENALISED_METRICS))  # unfinished trials at the time limit
    both.loc[timed, "mean \u00b1 SE"] += [
        f" ({int(k)} penalised)" for k in both.loc[timed, "n_penalised"]
    ]
    wide = both.pivot_table(
        index="quantity", columns="condition", values="mean \u00b1 SE", aggfunc="first", sort=False
    )
    return wide.reset_index()


def _test_table(results: Results) -> pd.DataFrame:
    t = results.tests.copy()
    t["comparison"] = [
        f"{plots._label(str(a))} \u2212 {plots._label(str(b))}"
        for a, b in zip(t["a"], t["b"], strict=True)
    ]
    t["95% CI"] = [
        f"[{lo:.3g}, {hi:.3g}]" if np.isfinite(lo) else ""
        for lo, hi in zip(t["ci_low"], t["ci_high"], strict=True)
    ]
    t["evaluation"] = t["evaluation"].map(lambda e: EVALUATION_LABEL.get(e, e))
    return t[
        [
            "metric",
            "evaluation",
            "comparison",
            "n_a",
            "n_b",
            "mean_diff",
            "95% CI",
            "t",
            "df",
            "p",
            "p_holm",
            "hedges_g",
            "stars",
        ]
    ]


def _exclusions(data: StudyData) -> pd.DataFrame:
    p = data.participants[data.participants["excluded"]]
    rows = [
        {
            "what": "participant",
            "participant_id": int(r.participant_id),
            "trial_id": "",
            "condition": plots._label(str(r.condition)),
            "reason": r.exclusion_reason,
        }
        for r in p.itertuples()
    ]
    t = data.trials[data.trials["excluded"] & ~data.trials["participant_excluded"]]
    rows += [
        {
            "what": "trial",
            "participant_id": int(r.participant_id),
            "trial_id": int(r.trial_id),
            "condition": plots._label(str(r.condition)),
            "reason": r.exclusion_reason,
        }
        for r in t.itertuples()
    ]
    return pd.DataFrame(rows, columns=["what", "participant_id", "trial_id", "condition", "reason"])


def _questionnaire(data: StudyData) -> pd.DataFrame:
    a = data.answers[~data.answers["participant_excluded"] & data.answers["value_num"].notna()]
    if a.empty:
        return pd.DataFrame()
    g = a.groupby(["item_id", "condition"], observed=True)["value_num"]
    s = pd.DataFrame({"n": g.count(), "mean": g.mean(), "sd": g.std(ddof=1)}).reset_index()
    s["condition"] = s["condition"].map(plots._label)
    return s


def _labels(conditions: list[str]) -> str:
    return ", ".join(plots._label(c) for c in conditions)


def _with_values(results: Results) -> pd.Series:
    """Per condition, the most participants that any gain or the safety total has a value of
    (0: nothing computed for that condition yet)."""
    n = pd.concat(
        [results.gain_summary[["condition", "n"]], results.safety_summary[["condition", "n"]]]
    )
    return n.groupby(n["condition"].astype(str))["n"].max()


def not_computed(data: StudyData, results: Results) -> list[str]:
    """What the report cannot compute from this study, and why: one sentence each, each
    beginning with NOT_COMPUTED (a study with one condition, one participant, no finished lap,
    no PSN trial, no trial that counts yet). Empty for a complete study."""
    notes: list[str] = []
    conds = [str(c) for c in data.participants["condition"].cat.categories]  # the protocol's
    trials = data.trials
    if not trials["included"].any():
        notes.append(
            f"{NOT_COMPUTED} a learning gain, a safety total or a test: no trial counts yet "
            f"({len(data.included_participants())} participant(s), {len(trials)} trial(s) "
            "recorded; a trial counts once it has completed and is not excluded)."
        )
    else:
        have = _with_values(results).reindex(conds).fillna(0).astype(int)
        if none := [c for c in conds if have[c] == 0]:
            notes.append(
                f"{NOT_COMPUTED} any result of {_labels(none)}: no participant of "
                "that condition has a trial that counts (none yet, or all excluded)."
            )
        if one := [c for c in conds if have[c] == 1]:
            each = " each" if len(one) > 1 else ""
            notes.append(
                f"{NOT_COMPUTED} a standard error of {_labels(one)}: one participant"
                f"{each} (SE needs at least 2), so the bars show the mean alone."
            )
        for (ev, m), g in results.gain_summary.groupby(["evaluation", "metric"], sort=False):
            if g["n"].sum() == 0:
                split = f" ({EVALUATION_LABEL[ev]})" if data.task == "parking" else ""
                notes.append(
                    f"{NOT_COMPUTED} the {_lower(METRICS[m].label)} gain{split}: no "
                    "participant has a baseline and an evaluation trial that count."
                )
        if results.safety_summary["n"].sum() == 0:
            notes.append(f"{NOT_COMPUTED} practice collisions: no practice trial counts.")
        timed = trials[
            trials["included"]
            & trials["phase"].isin(["baseline", *EVALUATIONS.get(data.task, ("evaluation",))])
        ]
        for m in metrics_for(data.task):
            if (
                m in PENALISED_METRICS
                and len(timed)
                and (m not in timed.columns or timed[m].isna().all())
            ):
                label = _lower(METRICS[m].label)
                notes.append(
                    f"{NOT_COMPUTED} a measured {label}: none of the {len(timed)} baseline and "
                    f"evaluation trial(s) that count has one ({PENALISED_METRICS[m]}); each "
                    f"counts at the {time_limit_s(data):g} s time limit, so the {label} gain "
                    "says nothing yet."
                )
        notes += _tests_not_computed(conds, have, results.tests)
    if psn.psn_trials(data).empty:
        notes.append(
            f"{NOT_COMPUTED} what PSN did: the study has no PSN practice trial"
            + (" yet." if "psn" in conds else ".")
        )
    elif psn.psn_decisions(data).empty:
        notes.append(
            f"{NOT_COMPUTED} which beam candidate PSN chose: no PSN decisions were recorded."
        )
    return notes


def _tests_not_computed(conds: list[str], have: pd.Series, tests: pd.DataFrame) -> list[str]:
    """The Welch tests that the study's data cannot give yet, and why."""
    if len(conds) < 2:
        return [
            f"{NOT_COMPUTED} a pairwise comparison: the study has one condition "
            f"({_labels(conds)}), and Welch's t-test compares two."
        ]
    p = tests["p"].astype("float64")
    if np.isfinite(p).all() and len(tests):
        return []
    so_far = "; ".join(f"{plots._label(c)} {have[c]}" for c in conds)
    if not np.isfinite(p).any():
        return [
            f"{NOT_COMPUTED} a pairwise comparison: Welch's t-test needs at least 2 "
            f"participants with a value in each of two conditions (so far: {so_far})."
        ]
    missing = tests[~np.isfinite(p)]
    small = missing[(missing["n_a"] < 2) | (missing["n_b"] < 2)]
    notes = []
    if len(small):
        notes.append(
            f"{NOT_COMPUTED} {len(small)} of the {len(tests)} Welch's t-tests: each "
            "needs at least 2 participants with a value per condition (so far: "
            f"{so_far})."
        )
    flat = missing.drop(small.index)
    if len(flat):
        what = ", ".join(
            dict.fromkeys(
                "practice collisions" if m == "practice_collisions" else _lower(METRICS[m].label)
                for m in flat["metric"]
            )
        )
        notes.append(
            f"{NOT_COMPUTED} {len(flat)} Welch's t-test(s) ({what}): both "
            "conditions' values are all equal (zero variance)."
        )
    return notes


CSS = """
body{font-family:Georgia,'Times New Roman',serif;max-width:1100px;margin:24px auto;color:#222;
line-height:1.45;padding:0 16px}
h1{font-size:24px;margin-bottom:2px}h2{font-size:19px;border-bottom:1px solid #ccc;
padding-bottom:3px;margin-top:28px}h3{font-size:16px}
.meta{color:#666;font-size:13px}figure{margin:14px 0}figure img{max-width:100%;
border:1px solid #eee}figcaption{font-size:13px;color:#333}
table{border-collapse:collapse;font-size:12px;font-family:Helvetica,Arial,sans-serif;
margin:8px 0}th,td{border:1px solid #ddd;padding:3px 6px;text-align:right}
th{background:#f4f4f4}td:first-child,th:first-child{text-align:left}
.warn{color:#8a4b00;background:#fff6e5;padding:4px 8px;border-left:3px solid #e0a030}
"""


@dataclass
class ReportOutput:
    html: Path
    csv: list[Path] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    not_computed: list[str] = field(default_factory=list)  # not_computed(): the report's gaps
    warnings: list[str] = field(default_factory=list)  # what a reader must know, e.g. mixed phi


def build_report(
    data: StudyData,
    out: str | Path,
    *,
    holm_correction: bool = True,
    samples: pd.DataFrame | None = None,
    exclude_trials_if: dict[str, Any] | None = None,
) -> ReportOutput:
    """Write report.html, the tables as CSV and the figures as PNG into `out`.
    `exclude_trials_if`: criteria on the trials' client conditions (analysis/client.py) in
    place of the protocol's `exclude_trials_if`."""
    if exclude_trials_if is not None:
        data = with_criteria(data, exclude_trials_if)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = analyse(data, holm_correction=holm_correction)
    t1 = time.perf_counter()
    figs = make_figures(data, results, samples)
    decisions = psn.psn_decisions(data)
    chosen = psn.chosen_counts(decisions)
    if not psn.psn_trials(data).empty:  # else the section says there is nothing to show
        figs["psn"] = plots.psn_behaviour(
            decisions, chosen, psn.psn_samples(data), outline(data.task)
        )
    t2 = time.perf_counter()
    est_rows, est_warnings = psn.estimators_used(data)
    report = ReportOutput(out / "report.html", not_computed=not_computed(data, results))
    report.warnings += est_warnings
    over_days = data.n_sessions > 1  # sessions over days: retention and attrition
    ret = retention.analyse_retention(data, holm_correction=holm_correction) if over_days else None
    if ret is not None:
        report.warnings += ret.warnings
        if retention.has_retention(data) and data.trials["included"].any():
            figs["retention_curves"] = retention.session_curves(data)
        elif not retention.has_retention(data):
            report.not_computed.append(
                f"{NOT_COMPUTED} retention: no delayed evaluation (a session after the last "
                "practice) has a trial that counts yet."
            )
    tables = {
        "gains": results.gains,
        "safety": results.safety,
        "gain_summary": results.gain_summary,
        "safety_summary": results.safety_summary,
        "tests": results.tests,
        "exclusions": _exclusions(data),
        "questionnaire": _questionnaire(data),
        "psn_chosen": chosen,
        "estimators": est_rows,
    }
    if ret is not None:
        tables.update(
            {
                "retention": ret.retention,
                "retention_summary": ret.summary,
                "retention_tests": ret.tests,
                "attrition": ret.attrition,
            }
        )
    for name, df in tables.items():
        path = out / f"{name}.csv"
        df.to_csv(path, index=False)
        report.csv.append(path)
    imgs = {}
    for name, fig in figs.items():
        path = out / f"{name}.png"
        imgs[name] = _png(fig, path)
        report.figures.append(path)
        fig.clf()
    study = data.study
    task = data.task
    title = "High Performance Racing" if task == "racing" else "Parallel Parking"
    fig_no = 1

    def figure(name: str, caption: str) -> str:
        nonlocal fig_no
        if name not in imgs:  # not drawn: not_computed() says why
            return ""
        s = (
            f'<figure><img alt="{name}" src="data:image/png;base64,{imgs[name]}">'
            f"<figcaption><b>Figure {fig_no}.</b> {caption}</figcaption></figure>"
        )
        fig_no += 1
        return s

    conds = ", ".join(plots._label(c) for c in data.conditions)
    parts = [
        f"<h1>{html.escape(str(study.get('name')))}: results</h1>",
        f"<div class='meta'>Study {study.get('id')} \u00b7 task {task} \u00b7 protocol "
        f"sha256 {str(study.get('protocol_hash', ''))[:12]}\u2026 \u00b7 conditions {conds} "
        f"\u00b7 source {html.escape(data.source)}</div>",
        "<h2>Methods</h2>",
        methods_paragraph(data, holm_correction),
        f"<h2>{title}: results</h2>",
        results_sentences(data, results),
    ]
    if report.not_computed:
        parts += [
            "<h3>What could not be computed</h3>",
            "<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in report.not_computed) + "</ul>",
        ]
    lower = ", ".join(_lower(METRICS[m].label) for m in metrics_for(task))
    parts.append(
        figure(
            "gains_evaluation",
            f"<b>{title} results.</b> Learning gains ({lower}; larger is stronger learning) and "
            "safety (total collisions during practice; lower is safer) per condition. Bars report "
            "mean \u00b1 standard error; brackets mark pairs that differ (two-sample Welch's "
            "t-test" + (", Holm-corrected" if holm_correction else "") + ").",
        )
    )
    if "gains_evaluation_ood" in imgs:
        parts.append(
            figure(
                "gains_evaluation_ood",
                "Learning gains on the out-of-distribution evaluation trials (starting angles not "
                "seen during the baseline trials).",
            )
        )
    where = (
        "across the track" if task == "racing" else "over the approach states near the target spot"
    )
    parts.append(
        figure(
            "phi_zpd",
            f"(Left) Mean logged \u03c6<sub>zpd</sub> {where}: green is higher predicted "
            "learnability. (Right) \u03c6<sub>zpd</sub> against speed: learnability depends on "
            "velocity as well as on place.",
        )
    )
    parts.append(
        figure(
            "trajectories",
            "Paths driven in the evaluation trials, per condition, over the region "
            "driven in the study (grey).",
        )
    )
    parts.append(
        figure(
            "learning_curves",
            "Per-trial metrics (mean \u00b1 SE) in protocol order; shading marks the phases.",
        )
    )
    parts += [
        "<h3>Per-condition summary (mean \u00b1 SE)</h3>",
        _table(_summary_table(results)),
        "<h3>Pairwise Welch's t-tests (difference a \u2212 b)</h3>",
        _table(_test_table(results))
        if len(results.tests)
        else f"<p>{NOT_COMPUTED} a pairwise test (see above).</p>",
        "<h3>Exclusions</h3>",
        _table(tables["exclusions"]) if len(tables["exclusions"]) else "<p>None.</p>",
    ]
    if ret is not None:
        parts += _retention_html(data, ret, figure, holm_correction)
    if len(tables["questionnaire"]):
        parts += ["<h3>Questionnaire (numeric items)</h3>", _table(tables["questionnaire"])]
    parts += ["<h2>What PSN did (practice trials)</h2>", psn.summary_html(data, decisions, chosen)]
    parts += [
        "<h3>The \u03c6<sub>zpd</sub> estimators the trials ran with</h3>",
        _table(est_rows) if len(est_rows) else "<p>No trial recorded its estimator.</p>",
        *(f"<p class='warn'>{html.escape(w)}</p>" for w in est_warnings),
    ]
    if "psn" in imgs:
        parts.append(
            figure(
                "psn",
                "(Left) How often each candidate of PSN's beam was chosen (Eq. 2: argmax "
                "of J = w<sub>1</sub> mean \u03c6<sub>zpd</sub> + w<sub>2</sub> R). (Middle) The "
                "assistance \u03b1\u2032 = \u03b1(1 \u2212 \u03c6<sub>zpd</sub>(s)) applied over "
                "the PSN practice trials. (Right) \u03c6<sub>zpd</sub> of the states the "
                "participants visited in them.",
            )
        )
    parts.append(
        "<p class='meta'>Tables as CSV next to this file: "
        + ", ".join(p.name for p in report.csv)
        + ".</p>"
    )
    doc = (
        "<!doctype html><html><head><meta charset='utf-8'><title>"
        f"{html.escape(str(study.get('name')))} \u2014 report</title><style>{CSS}</style>"
        "</head><body>" + "\n".join(parts) + "</body></html>"
    )
    report.html.write_text(doc, encoding="utf-8")
    report.seconds = {"analyse": t1 - t0, "figures": t2 - t1, "write": time.perf_counter() - t2}
    return report


def _retention_html(
    data: StudyData, ret: retention.RetentionResults, figure: Any, holm_correction: bool
) -> list[str]:
    """The report's section on a study over days: learning curves over sessions, the
    retention table (a row per arm and session), Welch's tests on retention, attrition."""
    kinds = "; ".join(f"<i>{k.replace('_', ' ')}</i> = {v}" for k, v in retention.KINDS.items())
    parts = [
        "<h2>Retention over sessions</h2>",
        "<p>Retention compares the evaluations of the sessions after the last practice (the "
        "retention tests) with the evaluation right after that practice (the immediate one) "
        f"and with the baseline, per participant and metric: {kinds}, each signed like the "
        "learning gains so that larger is better (0 on <i>retention change</i>: all was kept; "
        "negative: forgotten). Delays are hours from the end of the participant's last "
        "practice trial to the retention test. Conditions are compared with Welch's t-tests"
        + (", Holm-corrected within each metric, session and quantity" if holm_correction else "")
        + ".</p>",
        figure(
            "retention_curves",
            "Learning curves over sessions: the mean ± SE per condition of each metric "
            "per session and phase; dashed lines start each later session, with the median "
            "delay since the previous session ended.",
        ),
        "<h3>Retention per condition and session (mean ± SE)</h3>",
    ]
    table = retention.retention_table(data, ret)
    parts.append(_table(table) if len(table) else f"<p>{NOT_COMPUTED} retention yet.</p>")
    tests = retention.tests_table(ret)
    parts += ["<h3>Welch's t-tests on retention (difference a − b)</h3>"]
    parts.append(_table(tests) if len(tests) else f"<p>{NOT_COMPUTED} a test on retention.</p>")
    parts += [
        "<h3>Attrition per condition and session</h3>",
        "<p>Consented: took part in session 1; reached: the session was scheduled for them; "
        "missed: its window closed before they started it; withdrawn: withdrew before "
        "completing it; retention: completed / consented.</p>",
        _table(retention.attrition_table(ret)),
    ]
    parts += [f"<p class='warn'>{html.escape(w)}</p>" for w in ret.warnings]
    if not ret.warnings:
        parts.append(
            "<p>No differential attrition: the arms' attrition differs by less than "
            f"{retention.DIFFERENTIAL_PP:g} percentage points at every session and no test of "
            "completion across the arms gives p &lt; .05.</p>"
        )
    return parts


def main(
    study_id: int, out: Path | None = None, exclude_trials_if: dict[str, Any] | None = None
) -> Path:
    """Report on study `study_id` of the configured database (server.config)."""
    from server.config import get_settings

    try:
        data = load(get_settings().database_url, study_id=study_id)
    except LookupError as exc:  # one clear line, not a traceback
        raise SystemExit(f"psnlab report: {exc}") from None
    report = build_report(
        data, out or Path("reports") / f"study_{study_id}", exclude_trials_if=exclude_trials_if
    )
    print(f"wrote {report.html} and {len(report.csv)} CSV tables")
    for note in report.not_computed + report.warnings:
        print(note)
    return report.html
