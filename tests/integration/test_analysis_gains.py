"""Learning gains, safety and the Welch table on generated studies whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

import analysis
from analysis.gains import METRICS, analyse, learning_gains, safety
from analysis.synth import GAINS, GAINS_OOD, PRACTICE_COLLISIONS, SynthSpec, make_database


@pytest.fixture(scope="module")
def exact(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, list]:
    """A racing and a parking study without noise: every gain is exactly the condition's."""
    url = f"sqlite:///{tmp_path_factory.mktemp('gains') / 'exact.sqlite'}"
    made = make_database(
        url,
        SynthSpec(task="racing", n_per_condition=4, noise=0.0, samples_per_trial=20),
        SynthSpec(task="parking", n_per_condition=4, noise=0.0, samples_per_trial=20, seed=3),
    )
    return url, made


@pytest.mark.parametrize("task_index", [0, 1])
def test_gains_are_exactly_the_constructed_ones(exact, task_index: int) -> None:
    url, made = exact
    data = analysis.load(url, study_id=made[task_index].study_id)
    task = data.task
    gains = learning_gains(data)
    kept = gains[~gains["excluded"]]
    assert len(kept) > 0
    with_excluded_trial = set(data.trials.loc[data.trials["excluded"], "participant_id"])
    for row in kept.itertuples():
        if row.metric == "success" and row.participant_id in with_excluded_trial:
            continue  # a success rate over one trial of two cannot be the constructed 0.5
        truth = (GAINS[task] if row.evaluation == "evaluation" else GAINS_OOD)[row.condition]
        assert row.gain == pytest.approx(truth[row.metric], abs=1e-9), row
    # parking has its two evaluation splits, racing one
    assert set(gains["evaluation"]) == (
        {"evaluation"} if task == "racing" else {"evaluation", "evaluation_ood"}
    )
    # the excluded participant is kept and flagged, and its (absurd) gain is not the answer
    flagged = gains[gains["excluded"]]
    assert set(flagged["participant_id"]) == set(made[task_index].excluded_participants)
    first = flagged[flagged["metric"] == ("lap_time_s" if task == "racing" else "parking_time_s")]
    for row in first.itertuples():
        truth = (GAINS[task] if row.evaluation == "evaluation" else GAINS_OOD)[row.condition]
        assert abs(row.gain - truth[row.metric]) > 5


def test_gain_signs_say_larger_is_stronger_learning(exact) -> None:
    url, made = exact
    data = analysis.load(url, study_id=made[1].study_id)  # parking: success is higher-better
    g = learning_gains(data)
    psn = g[
        (g["condition"] == "psn")
        & ~g["excluded"]
        & (g["evaluation"] == "evaluation")
        & ~g["participant_id"].isin(data.trials.loc[data.trials["excluded"], "participant_id"])
    ]
    t = psn.set_index("metric")
    # parking time fell (lower is better): gain = baseline - evaluation > 0
    pt = t.loc["parking_time_s"]
    assert (pt["baseline_mean"] > pt["evaluation_mean"]).all()
    assert (t.loc["parking_time_s", "gain"] > 0).all()
    # success rose (higher is better): gain = evaluation - baseline > 0
    assert (t.loc["success", "evaluation_mean"] > t.loc["success", "baseline_mean"]).all()
    assert (t.loc["success", "gain"] == 0.5).all()
    assert METRICS["success"].sign == -1 and METRICS["dtw"].sign == 1


def test_excluded_trial_is_left_out(exact) -> None:
    url, made = exact
    data = analysis.load(url, study_id=made[0].study_id)
    (tid,) = made[0].excluded_trials
    row = data.trials.set_index("trial_id").loc[tid]
    assert bool(row["excluded"]) and not bool(row["included"])
    assert row["lap_time_s"] > 1000  # the absurd value stays visible in the data
    g = learning_gains(data)
    mine = g[(g["participant_id"] == row["participant_id"]) & (g["metric"] == "lap_time_s")]
    assert int(mine["n_baseline"].iloc[0]) == 1  # one of two baseline trials counted
    assert mine["gain"].iloc[0] == pytest.approx(GAINS["racing"][row["condition"]]["lap_time_s"])


def test_safety_is_total_practice_collisions(exact) -> None:
    url, made = exact
    for m in made:
        data = analysis.load(url, study_id=m.study_id)
        s = safety(data)
        n_practice = 2 if data.task == "racing" else 4
        for row in s[~s["excluded"]].itertuples():
            expected = round(PRACTICE_COLLISIONS[data.task][row.condition]) * n_practice
            assert row.practice_collisions == expected
            assert row.n_practice == n_practice


def test_noisy_study_tests_every_metric_and_pair(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'noisy.sqlite'}"
    (made,) = make_database(
        url, SynthSpec(task="racing", n_per_condition=15, noise=1.0, samples_per_trial=10, seed=7)
    )
    data = analysis.load(url)
    res = analyse(data)
    t = res.tests
    assert len(t) == 4 * 3 + 3  # 4 racing metrics x 3 pairs + safety x 3 pairs
    # excluded participants are not in the tests: n per group is 15 or 14
    assert set(t["n_a"]) | set(t["n_b"]) <= {14, 15}
    dtw = t[(t["metric"] == "dtw") & (t["a"] == "blended") & (t["b"] == "psn")].iloc[0]
    assert dtw["mean_diff"] < 0 and dtw["p_holm"] < 0.05  # PSN learns more similarity to expert
    lap = t[(t["metric"] == "lap_time_s") & (t["a"] == "none") & (t["b"] == "blended")].iloc[0]
    assert lap["mean_diff"] > 0 and lap["p_holm"] < 0.05  # self-practice: fastest lap gains
    coll = t[(t["metric"] == "practice_collisions") & (t["a"] == "none") & (t["b"] == "psn")]
    assert coll["mean_diff"].iloc[0] > 0  # self-practice collides more during practice
    summ = res.gain_summary.set_index(["metric", "condition"])
    assert np.isfinite(summ["se"]).all()


def _fail_trials(url: str, study_id: int, picks: list[tuple[int, str, int]], key: str) -> None:
    """Make trials (participant index, phase, k) unfinished as the server records them: the
    trial ran to its time limit (status completed), its time metric is missing."""
    from sqlalchemy import select, update

    from server.storage.db import make_engine
    from server.storage.models import Base

    trials = Base.metadata.tables["trials"]
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            pids = sorted(
                {
                    r[0]
                    for r in conn.execute(
                        select(trials.c.participant_id).where(trials.c.study_id == study_id)
                    )
                }
            )
            for i, phase, k in picks:
                row = conn.execute(
                    select(trials.c.id, trials.c.metrics).where(
                        (trials.c.participant_id == pids[i])
                        & (trials.c.phase == phase)
                        & (trials.c.phase_index == k)
                    )
                ).one()
                metrics = {**row.metrics, key: None, "task_completed": False}
                if "success" in metrics:
                    metrics["success"] = False
                conn.execute(
                    update(trials)
                    .where(trials.c.id == row.id)
                    .values(metrics=metrics, end_reason="time_limit", status="completed")
                )
    finally:
        engine.dispose()


def test_unfinished_laps_count_at_the_time_limit_and_are_reported(tmp_path) -> None:
    from analysis.gains import penalised_trials, time_limit_s
    from analysis.power import power_table
    from analysis.report import _summary_table, methods_paragraph

    url = f"sqlite:///{tmp_path / 'unfinished.sqlite'}"
    (made,) = make_database(
        url,
        SynthSpec(
            task="racing",
            n_per_condition=3,
            noise=0.0,
            samples_per_trial=0,
            exclude_one_trial=False,
        ),
    )
    # participant 1: one of two baseline laps unfinished; participant 2: both
    _fail_trials(
        url,
        made.study_id,
        [(1, "baseline", 0), (2, "baseline", 0), (2, "baseline", 1)],
        "lap_time_s",
    )
    data = analysis.load(url, study_id=made.study_id)
    limit = time_limit_s(data)
    assert limit == 180.0  # study_protocols/racing.yaml: trial.time_limit_s
    g = learning_gains(data)
    lap = g[g["metric"] == "lap_time_s"].set_index("participant_id")
    pids = sorted(data.participants["participant_id"])
    one, both = lap.loc[pids[1]], lap.loc[pids[2]]
    level = 150.0  # analysis.synth.LEVEL: every baseline lap without noise
    g1 = GAINS["racing"][one["condition"]]["lap_time_s"]
    g2 = GAINS["racing"][both["condition"]]["lap_time_s"]
    # hand-computed: baseline mean = (180 + 150) / 2 = 165; eval = 150 - gain
    assert one["gain"] == pytest.approx((limit + level) / 2 - (level - g1))
    assert (one["n_baseline"], one["n_penalised_baseline"], one["n_penalised"]) == (2, 1, 1)
    # without the rule this participant had no lap-time gain at all (NaN, dropped)
    assert both["gain"] == pytest.approx(limit - (level - g2))
    assert (both["n_baseline"], both["n_penalised"]) == (2, 2)
    assert (lap.drop([pids[1], pids[2]])["n_penalised"] == 0).all()
    assert g.loc[g["metric"] != "lap_time_s", "n_penalised"].eq(0).all()
    # every non-excluded participant keeps a lap-time gain; the count is in the summary
    res = analyse(data)
    s = res.gain_summary[res.gain_summary["metric"] == "lap_time_s"].set_index("condition")
    assert s["n"].sum() == (~data.participants["excluded"]).sum()
    assert s.loc[one["condition"], "n_penalised"] >= 1
    assert s["n_penalised"].sum() == 3
    pen = penalised_trials(data)
    assert len(pen) == 3 and set(pen["participant_id"]) == {pids[1], pids[2]}
    # the report says the rule and the counts; psnlab power resamples the same gains
    text = methods_paragraph(data)
    assert "counts at the trial's time limit, 180 s" in text
    assert "3 trial(s) were so penalised" in text
    table = _summary_table(res).set_index("quantity")
    assert table.loc["Lap time gain"].str.contains("penalised").all()
    power = power_table(data, n_grid=(5,), sims=10)
    lp = power[power["metric"] == "lap_time_s"]
    assert (lp["n_a"] + lp["n_b"]).sum() == 2 * s["n"].sum()  # each condition in two pairs
    assert (lp["n_penalised_a"] + lp["n_penalised_b"]).sum() == 2 * 3


def test_failed_parking_attempt_counts_at_the_time_limit(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'failed.sqlite'}"
    (made,) = make_database(
        url,
        SynthSpec(
            task="parking",
            n_per_condition=2,
            noise=0.0,
            samples_per_trial=0,
            exclude_one_trial=False,
        ),
    )
    _fail_trials(url, made.study_id, [(0, "evaluation", 0)], "parking_time_s")
    data = analysis.load(url, study_id=made.study_id)
    g = learning_gains(data)
    pid = sorted(data.participants["participant_id"])[0]
    row = g[
        (g["participant_id"] == pid)
        & (g["metric"] == "parking_time_s")
        & (g["evaluation"] == "evaluation")
    ].iloc[0]
    level, gain = 40.0, GAINS["parking"][row["condition"]]["parking_time_s"]
    # evaluation mean = (180 + (40 - gain)) / 2; gain = baseline - evaluation
    assert row["gain"] == pytest.approx(level - (180.0 + level - gain) / 2)
    assert (row["n_evaluation"], row["n_penalised_evaluation"]) == (2, 1)
    ood = g[
        (g["participant_id"] == pid)
        & (g["metric"] == "parking_time_s")
        & (g["evaluation"] == "evaluation_ood")
    ].iloc[0]
    assert ood["n_penalised"] == 0  # the split without the failure
