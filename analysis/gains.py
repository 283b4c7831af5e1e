"""Learning gains and safety (paper, Section 5).

Learning gain of participant p on metric m = mean over p's baseline trials - mean over p's
evaluation trials ("the difference between average baseline and evaluation performance, so
larger values indicate stronger learning gains", Sec. 5.2), signed so that larger is always
stronger learning:
    lap_time_s, dtw, jerk, parking_time_s, collisions: lower is better -> gain = baseline - eval
    success (rate): higher is better                                   -> gain = eval - baseline
For parking the evaluation is split: in-distribution (`evaluation`) and out-of-distribution
(`evaluation_ood`) starting states, each its own gain.
Safety = total collisions over p's practice trials (lower is safer).

Only included trials count (completed, last attempt, trial and participant not excluded); the
rows of excluded participants are kept in the tables with `excluded=True` and left out of the
statistics.

Unfinished trials (the one rule, used by the report and by `psnlab power`): an included trial
that ran to its end without finishing its lap (racing: `lap_time_s` missing, the trial hit its
time limit) or without parking (parking: `parking_time_s` missing, the attempt failed: time
limit or left the street) counts on that time metric at a penalty equal to the trial's time
limit, the protocol's `trial.time_limit_s` (`time_limit_s(data)`; 180 s by default), so the
participant keeps a gain instead of silently dropping out. The limit is a lower bound on the
time such a trial would have taken, never better than a finished one. How many trials were
penalised is reported beside each gain: `n_penalised_baseline`, `n_penalised_evaluation` and
`n_penalised` per participant row, `n_penalised` per condition in the summary. Interrupted
trials (aborted, disconnected, ...: status not completed) are not the participant's failure
and stay out, as before; the other metrics of an unfinished trial (DTW, jerk, collisions,
success) are measured as recorded.

Retention (studies over days), per participant, metric and delayed session (an evaluation in
a session after the last one with practice), signed like the gains so that larger is better:
    retention_change = sign * (immediate - delayed)   0 = all kept, negative = forgotten
    retained_gain    = sign * (baseline - delayed)    what remains of the gain
(`retention(data)`; the same unfinished-trial rule).

Sessions over days: the evaluation of a learning gain is the immediate one, the evaluation
trials of the last session with practice (`evaluation_role == "immediate"`, analysis.dataset;
in a one-session protocol every evaluation trial). Evaluations of later sessions are retention
tests (analysis/retention.py), those of earlier sessions interim ones (the learning curves
show them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from analysis.dataset import StudyData
from analysis.stats import pairwise_welch
from server.study.protocol import Protocol, TrialSettings


@dataclass(frozen=True)
class Metric:
    name: str  # the stored metric key
    label: str
    unit: str
    lower_is_better: bool

    @property
    def sign(self) -> int:
        """+1: gain = baseline - evaluation; -1: gain = evaluation - baseline."""
        return 1 if self.lower_is_better else -1


METRICS: dict[str, Metric] = {
    "lap_time_s": Metric("lap_time_s", "Lap time", "s", True),
    "dtw": Metric("dtw", "DTW to expert", "m", True),
    # control jerk = mean |d^2u/dt^2| of the controls (server/sim/metrics.py:control_jerk)
    "jerk": Metric("jerk", "Control jerk", "1/s\u00b2", True),
    "collisions": Metric("collisions", "Collisions", "count", True),
    "parking_time_s": Metric("parking_time_s", "Parking time", "s", True),
    "success": Metric("success", "Success rate", "fraction", False),
}
TASK_METRICS: dict[str, tuple[str, ...]] = {
    "racing": ("lap_time_s", "dtw", "jerk", "collisions"),
    "parking": ("parking_time_s", "collisions", "success"),
}
EVALUATIONS: dict[str, tuple[str, ...]] = {
    "racing": ("evaluation",),
    "parking": ("evaluation", "evaluation_ood"),
}
EVALUATION_LABEL = {"evaluation": "in-distribution", "evaluation_ood": "out-of-distribution"}
# Time metrics that an unfinished trial lacks; they count at the trial's time limit (module doc).
PENALISED_METRICS: dict[str, str] = {
    "lap_time_s": "lap not finished",
    "parking_time_s": "not parked",
}


def metrics_for(task: str) -> tuple[str, ...]:
    if task not in TASK_METRICS:
        raise ValueError(f"unknown task {task!r}; known: {sorted(TASK_METRICS)}")
    return TASK_METRICS[task]


def time_limit_s(data: StudyData) -> float:
    """The trials' time limit [s], what an unfinished trial counts as: the study protocol's
    `failure_penalty_s()` (its `trial.time_limit_s`), the penalty phi_zpd's training uses too;
    the protocol default (180 s) without a stored protocol."""
    stored = data.study.get("protocol")
    if not stored:
        return float(TrialSettings().time_limit_s)
    return Protocol.model_validate(stored).failure_penalty_s()


def immediate(trials: pd.DataFrame) -> pd.DataFrame:
    """`trials` with only the immediate evaluations counting: a delayed (retention) or interim
    evaluation trial is not `included` in the learning gain."""
    if "evaluation_role" not in trials:
        return trials
    other = trials["evaluation_role"].notna() & (trials["evaluation_role"] != "immediate")
    if not other.any():
        return trials
    out = trials.copy()
    out["included"] = out["included"] & ~other.astype(bool)
    return out


def penalised_values(
    trials: pd.DataFrame, metrics: list[str], limit: float
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(metric values as float64 with the time metric of every included unfinished trial set to
    `limit`, the boolean frame of the cells so penalised); same index as `trials`."""
    values = trials[metrics].astype("float64")
    penalised = pd.DataFrame(False, index=trials.index, columns=metrics)
    for m in metrics:
        if m in PENALISED_METRICS:
            missing = values[m].isna() & trials["included"].astype(bool)
            values.loc[missing, m] = limit
            penalised[m] = missing
    return values, penalised


def penalised_trials(data: StudyData) -> pd.DataFrame:
    """The included trials of the baseline and evaluation phases counted at the time limit:
    trial_id, participant_id, condition, phase, metric (one row per trial and metric)."""
    metrics = [
        m for m in metrics_for(data.task) if m in PENALISED_METRICS and m in data.trials.columns
    ]
    trials = immediate(data.trials)
    trials = trials[
        trials["phase"].isin(["baseline", *EVALUATIONS.get(data.task, ("evaluation",))])
    ]
    _, penalised = penalised_values(trials, metrics, time_limit_s(data))
    rows = [
        trials.loc[penalised[m], ["trial_id", "participant_id", "condition", "phase"]].assign(
            metric=m
        )
        for m in metrics
    ]
    cols = ["trial_id", "participant_id", "condition", "phase", "metric"]
    return pd.concat(rows, ignore_index=True)[cols] if rows else pd.DataFrame(columns=cols)


def _per_participant_means(
    trials: pd.DataFrame,
    values: pd.DataFrame,
    penalised: pd.DataFrame,
    phase: str,
    metrics: list[str],
) -> pd.DataFrame:
    sel = (trials["phase"] == phase) & trials["included"]
    who = trials.loc[sel, "participant_id"]
    v, pen = values.loc[sel, metrics], penalised.loc[sel, metrics].astype(int)
    return pd.concat(
        {
            "mean": v.groupby(who).mean(),
            "n": v.groupby(who).count(),
            "penalised": pen.groupby(who).sum(),
        },
        axis=1,
    )


def learning_gains(data: StudyData, *, keep_excluded: bool = True) -> pd.DataFrame:
    """Long table, one row per participant x metric x evaluation split: participant_id,
    condition, excluded, metric, evaluation, baseline_mean, evaluation_mean, n_baseline,
    n_evaluation, n_penalised_baseline, n_penalised_evaluation, n_penalised (unfinished trials
    counted at the time limit, see the module doc), gain (NaN when either side has no included
    trial)."""
    task = data.task
    metrics = [m for m in metrics_for(task) if m in data.trials.columns]
    # Excluded participants are scored on all their trials (flagged), so their row shows what
    # was left out; their trials are otherwise not `included`.
    trials = data.trials.copy()
    if keep_excluded:
        own = trials["participant_excluded"] & ~trials["excluded"]
        trials["included"] = trials["included"] | (own & (trials["status"] == "completed"))
    trials = immediate(trials)  # the evaluation right after the last practice (sessions)
    values, penalised = penalised_values(trials, metrics, time_limit_s(data))
    base = _per_participant_means(trials, values, penalised, "baseline", metrics)
    people = data.participants.set_index("participant_id")[["condition", "excluded"]]
    if not keep_excluded:
        people = people[~people["excluded"]]
    frames = []
    for ev in EVALUATIONS.get(task, ("evaluation",)):
        evm = _per_participant_means(trials, values, penalised, ev, metrics)
        for m in metrics:
            sign = METRICS[m].sign
            df = pd.DataFrame(index=people.index)
            df["baseline_mean"] = base["mean"][m] if len(base) else np.nan
            df["evaluation_mean"] = evm["mean"][m] if len(evm) else np.nan
            df["n_baseline"] = base["n"][m] if len(base) else 0
            df["n_evaluation"] = evm["n"][m] if len(evm) else 0
            df["n_penalised_baseline"] = base["penalised"][m] if len(base) else 0
            df["n_penalised_evaluation"] = evm["penalised"][m] if len(evm) else 0
            df["gain"] = sign * (df["baseline_mean"] - df["evaluation_mean"])
            df["metric"], df["evaluation"] = m, ev
            frames.append(df)
    out = pd.concat(frames).join(people).reset_index()
    counts = ["n_baseline", "n_evaluation", "n_penalised_baseline", "n_penalised_evaluation"]
    out[counts] = out[counts].fillna(0).astype(int)
    out["n_penalised"] = out["n_penalised_baseline"] + out["n_penalised_evaluation"]
    cols = [
        "participant_id",
        "condition",
        "excluded",
        "metric",
        "evaluation",
        "baseline_mean",
        "evaluation_mean",
        "n_baseline",
        "n_evaluation",
        "n_penalised_baseline",
        "n_penalised_evaluation",
        "n_penalised",
        "gain",
    ]
    return (
        out[cols]
        .sort_values(["evaluation", "metric", "participant_id"], kind="stable")
        .reset_index(drop=True)
    )


def safety(data: StudyData, *, keep_excluded: bool = True) -> pd.DataFrame:
    """One row per participant: practice_collisions (sum over included practice trials),
    n_practice, condition, excluded."""
    trials = data.trials
    ok = trials["included"] | (
        keep_excluded
        & trials["participant_excluded"]
        & ~trials["excluded"]
        & (trials["status"] == "completed")
    )
    sel = trials[(trials["phase"] == "practice") & ok]
    people = data.participants.set_index("participant_id")[["condition", "excluded"]]
    if not keep_excluded:
        people = people[~people["excluded"]]
    col = sel["collisions"].astype("float64") if "collisions" in sel else pd.Series(dtype=float)
    total = col.groupby(sel["participant_id"]).sum(min_count=1)
    n = col.groupby(sel["participant_id"]).count()
    out = people.copy()
    out["practice_collisions"] = total
    out["n_practice"] = n.reindex(out.index).fillna(0).astype(int)
    return out.reset_index()[
        ["participant_id", "condition", "excluded", "practice_collisions", "n_practice"]
    ]


def summary(values: pd.DataFrame, value: str, by: list[str]) -> pd.DataFrame:
    """Mean, standard error (sd / sqrt(n)), sd and n of `value` per group (non-excluded), and
    n_penalised (trials counted at the time limit) when `values` has that column."""
    v = values[~values["excluded"].astype(bool)]
    g = v.groupby(by, observed=True)[value]
    out = pd.DataFrame({"n": g.count(), "mean": g.mean(), "sd": g.std(ddof=1)})
    out["se"] = out["sd"] / np.sqrt(out["n"])
    if "n_penalised" in v.columns:
        out["n_penalised"] = v.groupby(by, observed=True)["n_penalised"].sum().astype(int)
    return out.reset_index()


@dataclass
class Results:
    """Everything the figures and the report show."""

    gains: pd.DataFrame
    safety: pd.DataFrame
    gain_summary: pd.DataFrame
    safety_summary: pd.DataFrame
    tests: pd.DataFrame  # Welch, every metric x every pair of conditions (+ safety)


def analyse(data: StudyData, *, holm_correction: bool = True) -> Results:
    """Gains, safety, their per-condition summaries and the pairwise Welch tests."""
    gains = learning_gains(data)
    saf = safety(data)
    conds = data.conditions
    incl = gains[~gains["excluded"].astype(bool)]
    tests = pairwise_welch(
        incl.rename(columns={"gain": "value"}),
        groups=conds,
        holm_correction=holm_correction,
        by=["evaluation"],
    )
    s = saf[~saf["excluded"].astype(bool)].assign(
        metric="practice_collisions", evaluation="practice"
    )
    safety_tests = pairwise_welch(
        s.rename(columns={"practice_collisions": "value"}),
        groups=conds,
        holm_correction=holm_correction,
        by=["evaluation"],
    )
    tests = pd.concat([tests, safety_tests], ignore_index=True)
    tests.insert(
        0, "quantity", np.where(tests["metric"] == "practice_collisions", "safety", "learning gain")
    )
    return Results(
        gains,
        saf,
        summary(gains, "gain", ["evaluation", "metric", "condition"]),
        summary(saf, "practice_collisions", ["condition"]),
        tests,
    )


# -- retention (studies over days; analysis/retention.py has the tests, attrition, figure) --

KINDS = {
    "retention_change": "delayed \u2212 immediate evaluation",
    "retained_gain": "delayed evaluation \u2212 baseline",
}


def has_retention(data: StudyData) -> bool:
    role = data.trials.get("evaluation_role")
    return role is not None and bool((role == "delayed").any())


def _means(
    trials: pd.DataFrame, values: pd.DataFrame, penalised: pd.DataFrame, sel: pd.Series, m: str
) -> pd.DataFrame:
    who = trials.loc[sel, "participant_id"]
    v = values.loc[sel, m]
    return pd.DataFrame(
        {
            "mean": v.groupby(who).mean(),
            "n": v.groupby(who).count(),
            "penalised": penalised.loc[sel, m].astype(int).groupby(who).sum(),
        }
    )


def retention(data: StudyData, *, keep_excluded: bool = True) -> pd.DataFrame:
    """Long table, one row per participant x metric x evaluation split x delayed session:
    participant_id, condition, excluded, metric, evaluation, session, session_name, delay_h,
    baseline_mean, immediate_mean, delayed_mean, n_baseline, n_immediate, n_delayed,
    n_penalised, retention_change, retained_gain (NaN where a side has no included trial)."""
    cols = [
        "participant_id",
        "condition",
        "excluded",
        "metric",
        "evaluation",
        "session",
        "session_name",
        "delay_h",
        "baseline_mean",
        "immediate_mean",
        "delayed_mean",
        "n_baseline",
        "n_immediate",
        "n_delayed",
        "n_penalised",
        "retention_change",
        "retained_gain",
    ]
    if not has_retention(data):
        return pd.DataFrame(columns=cols)
    metrics = [m for m in metrics_for(data.task) if m in data.trials.columns]
    trials = data.trials.copy()
    if keep_excluded:
        own = trials["participant_excluded"] & ~trials["excluded"]
        trials["included"] = trials["included"] | (own & (trials["status"] == "completed"))
    values, penalised = penalised_values(trials, metrics, time_limit_s(data))
    people = data.participants.set_index("participant_id")[["condition", "excluded"]]
    if not keep_excluded:
        people = people[~people["excluded"]]
    inc = trials["included"].astype(bool)
    role = trials["evaluation_role"]
    delayed_sessions = sorted(int(k) for k in trials.loc[role == "delayed", "session"].unique())
    names = dict(zip(trials["session"].astype(int), trials["session_name"], strict=True))
    frames = []
    for ev in EVALUATIONS.get(data.task, ("evaluation",)):
        base_sel = inc & (trials["phase"] == "baseline")
        imm_sel = inc & (trials["phase"] == ev) & (role == "immediate")
        for k in delayed_sessions:
            del_sel = inc & (trials["phase"] == ev) & (role == "delayed") & (trials["session"] == k)
            delay = trials.loc[del_sel].groupby("participant_id")["delay_since_practice_h"].mean()
            for m in metrics:
                sign = METRICS[m].sign
                b = _means(trials, values, penalised, base_sel, m)
                i = _means(trials, values, penalised, imm_sel, m)
                d = _means(trials, values, penalised, del_sel, m)
                df = pd.DataFrame(index=people.index)
                df["baseline_mean"], df["n_baseline"] = b["mean"], b["n"]
                df["immediate_mean"], df["n_immediate"] = i["mean"], i["n"]
                df["delayed_mean"], df["n_delayed"] = d["mean"], d["n"]
                df["n_penalised"] = (
                    b["penalised"].reindex(df.index).fillna(0)
                    + i["penalised"].reindex(df.index).fillna(0)
                    + d["penalised"].reindex(df.index).fillna(0)
                )
                df["delay_h"] = delay
                df["retention_change"] = sign * (df["immediate_mean"] - df["delayed_mean"])
                df["retained_gain"] = sign * (df["baseline_mean"] - df["delayed_mean"])
                df["metric"], df["evaluation"], df["session"] = m, ev, k
                df["session_name"] = names.get(k, f"Session {k}")
                frames.append(df)
    out = pd.concat(frames).join(people).reset_index()
    counts = ["n_baseline", "n_immediate", "n_delayed", "n_penalised"]
    out[counts] = out[counts].fillna(0).astype(int)
    return out[cols].sort_values(
        ["evaluation", "metric", "session", "participant_id"], kind="stable"
    )


def long_values(ret: pd.DataFrame) -> pd.DataFrame:
    """The two retention quantities stacked: one row per participant x metric x session x
    kind, `value` the quantity."""
    if ret.empty:
        return pd.DataFrame(
            columns=[
                "participant_id",
                "condition",
                "excluded",
                "metric",
                "evaluation",
                "session",
                "session_name",
                "kind",
                "value",
                "n_penalised",
            ]
        )
    parts = []
    for kind in KINDS:
        part = ret.drop(columns=[k for k in KINDS if k != kind]).rename(columns={kind: "value"})
        parts.append(part.assign(kind=kind))
    return pd.concat(parts, ignore_index=True)
