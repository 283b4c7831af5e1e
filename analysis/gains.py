"""Learning gains and safety (paper, Section 6).

Learning gain of participant p on metric m = mean over p's baseline trials - mean over p's
evaluation trials ("the difference between average baseline and evaluation performance, so
larger values indicate stronger learning gains", Sec. 6.2), signed so that larger is always
stronger learning:
    lap_time_s, dtw, jerk, parking_time_s, collisions: lower is better -> gain = baseline - eval
    success (rate): higher is better                                   -> gain = eval - baseline
For parking the evaluation is split: in-distribution (`evaluation`) and out-of-distribution
(`evaluation_ood`) starting states, each its own gain.
Safety = total collisions over p's practice trials (lower is safer).

Only included trials count (completed, last attempt, trial and participant not excluded); the
rows of excluded participants are kept in the tables with `excluded=True` and left out of the
statistics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from analysis.dataset import StudyData
from analysis.stats import pairwise_welch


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
    "jerk": Metric("jerk", "Control jerk", "1/s\u00b3", True),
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


def metrics_for(task: str) -> tuple[str, ...]:
    if task not in TASK_METRICS:
        raise ValueError(f"unknown task {task!r}; known: {sorted(TASK_METRICS)}")
    return TASK_METRICS[task]


def _per_participant_means(trials: pd.DataFrame, phase: str, metrics: list[str]) -> pd.DataFrame:
    sel = trials[(trials["phase"] == phase) & trials["included"]]
    values = sel[["participant_id", *metrics]].astype({m: "float64" for m in metrics})
    means = values.groupby("participant_id")[metrics].mean()
    counts = values.groupby("participant_id")[metrics].count()
    return pd.concat({"mean": means, "n": counts}, axis=1)


def learning_gains(data: StudyData, *, keep_excluded: bool = True) -> pd.DataFrame:
    """Long table, one row per participant x metric x evaluation split: participant_id,
    condition, excluded, metric, evaluation, baseline_mean, evaluation_mean, n_baseline,
    n_evaluation, gain (NaN when either side has no included trial)."""
    task = data.task
    metrics = [m for m in metrics_for(task) if m in data.trials.columns]
    # Excluded participants are scored on all their trials (flagged), so their row shows what
    # was left out; their trials are otherwise not `included`.
    trials = data.trials.copy()
    if keep_excluded:
        own = trials["participant_excluded"] & ~trials["excluded"]
        trials["included"] = trials["included"] | (own & (trials["status"] == "completed"))
    base = _per_participant_means(trials, "baseline", metrics)
    people = data.participants.set_index("participant_id")[["condition", "excluded"]]
    if not keep_excluded:
        people = people[~people["excluded"]]
    frames = []
    for ev in EVALUATIONS.get(task, ("evaluation",)):
        evm = _per_participant_means(trials, ev, metrics)
        for m in metrics:
            sign = METRICS[m].sign
            df = pd.DataFrame(index=people.index)
            df["baseline_mean"] = base["mean"][m] if len(base) else np.nan
            df["evaluation_mean"] = evm["mean"][m] if len(evm) else np.nan
            df["n_baseline"] = (base["n"][m] if len(base) else 0)
            df["n_evaluation"] = (evm["n"][m] if len(evm) else 0)
            df["gain"] = sign * (df["baseline_mean"] - df["evaluation_mean"])
            df["metric"], df["evaluation"] = m, ev
            frames.append(df)
    out = pd.concat(frames).join(people).reset_index()
    out[["n_baseline", "n_evaluation"]] = out[["n_baseline", "n_evaluation"]].fillna(0).astype(int)
    cols = ["participant_id", "condition", "excluded", "metric", "evaluation", "baseline_mean",
            "evaluation_mean", "n_baseline", "n_evaluation", "gain"]
    return out[cols].sort_values(["evaluation", "metric", "participant_id"],
                                 kind="stable").reset_index(drop=True)


def safety(data: StudyData, *, keep_excluded: bool = True) -> pd.DataFrame:
    """One row per participant: practice_collisions (sum over included practice trials),
    n_practice, condition, excluded."""
    trials = data.trials
    ok = trials["included"] | (keep_excluded & trials["participant_excluded"]
                               & ~trials["excluded"] & (trials["status"] == "completed"))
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
    return out.reset_index()[["participant_id", "condition", "excluded", "practice_collisions",
                              "n_practice"]]


def summary(values: pd.DataFrame, value: str, by: list[str]) -> pd.DataFrame:
    """Mean, standard error (sd / sqrt(n)), sd and n of `value` per group (non-excluded)."""
    v = values[~values["excluded"].astype(bool)]
    g = v.groupby(by, observed=True)[value]
    out = pd.DataFrame({"n": g.count(), "mean": g.mean(), "sd": g.std(ddof=1)})
    out["se"] = out["sd"] / np.sqrt(out["n"])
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
    tests = pairwise_welch(incl.rename(columns={"gain": "value"}), groups=conds,
                           holm_correction=holm_correction, by=["evaluation"])
    s = saf[~saf["excluded"].astype(bool)].assign(metric="practice_collisions",
                                                   evaluation="practice")
    safety_tests = pairwise_welch(s.rename(columns={"practice_collisions": "value"}),
                                  groups=conds, holm_correction=holm_correction,
                                  by=["evaluation"])
    tests = pd.concat([tests, safety_tests], ignore_index=True)
    tests.insert(0, "quantity", np.where(tests["metric"] == "practice_collisions",
                                         "safety", "learning gain"))
    return Results(gains, saf, summary(gains, "gain", ["evaluation", "metric", "condition"]),
                   summary(saf, "practice_collisions", ["condition"]), tests)
