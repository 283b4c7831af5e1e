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


ESTIMATOR_COLUMNS = ["condition", "phase", "estimator_version", "estimator", "source", "trials"]


def estimators_used(data: StudyData) -> tuple[pd.DataFrame, list[str]]:
    """Which phi_zpd estimator each condition's trials ran with (one row per condition, phase
    and estimator: version, hash prefix, source, trials), and a warning per PSN arm whose
    practice trials ran with more than one (refits during the study, or a mix to explain)."""
    t = data.trials[~data.trials["excluded"] & ~data.trials["participant_excluded"]]
    if "estimator_sha256" not in t or t["estimator_sha256"].isna().all():
        return pd.DataFrame(columns=ESTIMATOR_COLUMNS), []
    arts = {a["sha256"]: a for a in data.study.get("estimator_artifacts") or []}

    def source(sha: object) -> str:
        a = arts.get(str(sha), {})
        src = (a.get("provenance") or {}).get("source", "unknown")
        return f"refit for participant {a.get('participant_id')}" if src == "refit" else src

    rows = (
        t.dropna(subset=["estimator_sha256"])
        .groupby(["condition", "phase", "estimator_version", "estimator_sha256"], observed=True)
        .size()
        .reset_index(name="trials")
    )
    rows["estimator"] = rows["estimator_sha256"].str[:12]
    rows["source"] = rows["estimator_sha256"].map(source)
    warnings = []
    psn_practice = t[(t["assistance"] == "psn") & (t["phase"] == "practice")]
    for cond, g in psn_practice.groupby("condition", observed=True):
        used = g["estimator_sha256"].dropna().unique()
        if len(used) > 1:
            refits = sum(
                1
                for s in used
                if (arts.get(s, {}).get("provenance") or {}).get("source") == "refit"
            )
            warnings.append(
                f"The {cond} arm's PSN practice trials ran with {len(used)} phi_zpd estimators"
                + (
                    f" ({refits} of them refitted per participant during the study)"
                    if refits
                    else ": they are not one estimator's trials"
                )
                + "."
            )
    return rows[ESTIMATOR_COLUMNS], warnings
