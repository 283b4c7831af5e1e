"""What PSN did in a study's practice trials, for the report: which beam candidate its searches
chose (the `decisions` frame, server/storage/export.py DECISION_CODEBOOK), the alpha' it
applied over the trial and the phi_zpd of the states the participants visited (samples)."""

from __future__ import annotations

import math

import pandas as pd

from analysis.dataset import StudyData

SAMPLE_ROWS = 200_000  # samples read for the PSN figure (a uniform subsample)
NO_DECISIONS = "No PSN decisions recorded"


def psn_trials(data: StudyData) -> pd.DataFrame:
    """The PSN practice trials whose data count (neither they nor their participant excluded;
    interrupted attempts included: PSN acted in them too)."""
    t = data.trials
    return t[
        (t["assistance"] == "psn")
        & (t["phase"] == "practice")
        & ~t["excluded"]
        & ~t["participant_excluded"]
    ]


def psn_decisions(data: StudyData) -> pd.DataFrame:
    """The decisions of `psn_trials`, one row per candidate."""
    return data.decisions[data.decisions["trial_id"].isin(psn_trials(data)["trial_id"])]


def psn_samples(data: StudyData, max_rows: int = SAMPLE_ROWS) -> pd.DataFrame:
    """t, x, y, alpha, phi_zpd of the PSN practice trials, every k-th tick so that about
    `max_rows` rows are read (estimated from the study's samples per trial)."""
    ids = psn_trials(data)["trial_id"].tolist()
    cols = ["t", "x", "y", "alpha", "phi_zpd"]
    if not ids:
        return data.load_samples(columns=cols, trial_ids=[])
    estimate = data.n_samples() * len(ids) / max(1, len(data.trials))
    every = max(1, math.ceil(estimate / max_rows))
    return data.load_samples(columns=cols, trial_ids=ids, every=every)


def chosen_counts(decisions: pd.DataFrame) -> pd.DataFrame:
    """How often each candidate was chosen: `candidate` (its id where the policy gives one,
    else its position in the beam), `decisions`, `share`."""
    chosen = decisions[decisions["chosen"].fillna(False).astype(bool)]
    key = chosen["candidate_id"].astype("Int64").fillna(chosen["candidate"].astype("Int64"))
    counts = key.value_counts().sort_index()
    out = pd.DataFrame({"candidate": counts.index.astype(int), "decisions": counts.to_numpy()})
    out["share"] = out["decisions"] / max(1, int(out["decisions"].sum()))
    return out


def summary_html(data: StudyData, decisions: pd.DataFrame, counts: pd.DataFrame) -> str:
    """The section's paragraph: how many searches over how many trials, the choices, alpha'."""
    trials = psn_trials(data)
    if trials.empty:
        return f"<p>{NO_DECISIONS}: this study has no PSN practice trial.</p>"
    n_trials = len(trials)
    if decisions.empty:
        return (
            f"<p>{NO_DECISIONS} for the {n_trials} PSN practice trial(s) (recorded by a "
            "server without the decisions table, or PSN never searched): the chosen-"
            "candidate histogram cannot be computed. \u03b1\u2032 and \u03c6<sub>zpd</sub> "
            "below come from the logged samples.</p>"
        )
    searches = decisions.drop_duplicates(["trial_id", "tick"])
    per_trial = searches.groupby("trial_id").size()
    top = counts.sort_values("decisions", ascending=False).iloc[0]
    return (
        f"<p>PSN made {len(searches)} beam searches over {per_trial.size} of the "
        f"{n_trials} PSN practice trial(s) (median {per_trial.median():.0f} per trial, "
        f"{decisions.groupby(['trial_id', 'tick']).size().median():.0f} candidates each). "
        f"The most chosen candidate was {int(top['candidate'])} "
        f"({top['share']:.0%} of the searches); the mean \u03b1\u2032 at a search was "
        f"{searches['alpha'].mean():.2f}. Candidates are named by their id where the "
        f"policy gives one (racing: the expert lap; parking: the approach cell).</p>"
    )
