"""phi_zpd estimators as study data, on a real SQLite file: a protocol names one, creation
resolves and freezes it or refuses it before writing anything, every trial records the one it
ran with, a corrupt one stops a trial's start with a clear error, and a PSN participant's
estimator is refitted during the study (a failed refit keeps the previous one)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from server.assist import train, zpd
from server.config import ROOT
from server.storage import db, repo
from server.storage.models import SAMPLE_COLUMNS, Event, Participant, Study, Trial
from server.storage.samples import write_rows
from server.study import engine, estimators
from server.study.protocol import parse_protocol
from server.study.refit import Refits

PSN_PROTOCOL = """
name: PSN with a named estimator
task: racing
conditions: [psn]
texts: {consent: c, instructions: i}
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 2, assistance: condition}
trial: {time_limit_s: 8, countdown_s: 0}
assist:
  psn: {estimator: "ESTIMATOR"}
"""


def protocol(estimator: str = "default", extra: str = "") -> tuple[object, str]:
    text = PSN_PROTOCOL.replace("ESTIMATOR", estimator) + extra
    return parse_protocol(text, "psn.yaml"), text


def _fitted(task: str = "racing", shift: float = 0.0) -> zpd.ZPDEstimator:
    """A racing estimator fitted on made-up states along the first straight."""
    rng = np.random.default_rng(1)
    x = np.zeros((400, 7))
    x[:, 0], x[:, 3] = rng.uniform(0, 400, 400), 20.0
    r_sa = 10 + np.where(np.abs(x[:, 0] - 150 - shift) < 40, 5.0, 0.0)
    return zpd.LinearZPD().fit(x, r_sa, x, np.full(400, 10.0))


def _store(url: str, est: zpd.ZPDEstimator, task: str = "racing") -> tuple[int, str]:
    with db.session_scope(url) as s:
        art = estimators.store(s, task, est, {"source": "test"})
        return art.version, art.sha256


def _count(url: str, table: str) -> int:
    with db.engine_for(url).connect() as c:
        return c.execute(sa.text(f"select count(*) from {table}")).scalar_one()


def test_default_is_the_shipped_version_0_frozen_into_the_study(sqlite_url: str) -> None:
    model, text = protocol()
    with db.session_scope(sqlite_url) as s:
        study = estimators.create_study(s, model, text)
        frozen = study.estimators
        v0 = repo.load_zpd_artifact(s, "racing", 0)
        assert v0 is not None and v0.provenance["source"] == "shipped"
        assert v0.sha256 == zpd.content_sha256(zpd.shipped("racing")["estimator"])
    assert frozen == {m: {"sha256": v0.sha256, "version": 0} for m in ("blended", "psn")}


def test_a_version_or_a_hash_prefix_names_a_stored_estimator(sqlite_url: str) -> None:
    version, sha = _store(sqlite_url, _fitted())
    for ref in (str(version), sha[:10], sha.upper()[:12]):
        model, text = protocol(ref)
        with db.session_scope(sqlite_url) as s:
            study = estimators.create_study(s, model, text)
            assert study.estimators["psn"] == {"sha256": sha, "version": version}
            assert study.estimators["blended"]["version"] == 0  # its own field: the default


@pytest.mark.parametrize(
    ("ref", "message"),
    [
        ("7", "assist.psn.estimator: no racing estimator '7'; stored racing estimators: version 0"),
        ("deadbeefdead", "no racing estimator 'deadbeefdead'"),
        ("latest", "is not 'default', a version number or a hash prefix"),
        ("PARKING", "was trained for parking, not racing"),
        ("MLP", "has the feature set mlp:7; this protocol's task needs linear:psn_park"),
    ],
)
def test_an_estimator_that_cannot_serve_the_study_is_refused_before_writing(
    sqlite_url: str, ref: str, message: str
) -> None:
    with db.session_scope(sqlite_url) as s:
        estimators.ensure_shipped(s)
        parking = repo.load_zpd_artifact(s, "parking", 0)
        assert parking is not None
        parking_sha = parking.sha256
    mlp = zpd.MLPZPD(epochs=5).fit(np.ones((4, 7)), np.ones(4), np.zeros((4, 7)), np.zeros(4))
    _, mlp_sha = _store(sqlite_url, mlp)
    ref = {"PARKING": parking_sha[:12], "MLP": mlp_sha[:12]}.get(ref, ref)
    studies, events = _count(sqlite_url, "studies"), _count(sqlite_url, "events")
    model, text = protocol(ref)
    with pytest.raises(estimators.EstimatorError) as err:
        with db.session_scope(sqlite_url) as s:
            estimators.create_study(s, model, text)
    assert message in str(err.value)
    assert _count(sqlite_url, "studies") == studies and _count(sqlite_url, "events") == events


def test_study_create_names_a_missing_estimator_and_exits_2(
    sqlite_url: str, tmp_path: Path
) -> None:
    path = tmp_path / "psn.yaml"
    path.write_text(protocol("7")[1])
    env = {"DATABASE_URL": sqlite_url, "PATH": "/usr/bin:/bin"}
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "study", "create", "--protocol", str(path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    assert out.returncode == 2, out
    assert "assist.psn.estimator: no racing estimator '7'" in out.stderr
    assert "version 0" in out.stderr and "Traceback" not in out.stderr + out.stdout
    assert _count(sqlite_url, "studies") == 0


def _participant(url: str, extra: str = "") -> tuple[int, int]:
    model, text = protocol("default", extra)
    with db.session_scope(url) as s:
        study = estimators.create_study(s, model, text, seed=3)
        (p,) = repo.create_participants(s, study, 1)
        p.status, p.current_step = "active", 3  # consent, instructions, controls done
        return study.id, p.id


def _start(url: str, pid: int) -> Trial:
    with db.session_scope(url) as s:
        ctx = engine.context(s, s.get_one(Participant, pid))
        est = estimators.for_trial(s, ctx.study, ctx.participant, ctx.trial_spec().assistance)
        trial = engine.start_trial(s, ctx, "test-host", est)
        s.flush()
        s.expunge(trial)
        return trial


def _complete(url: str, trial: Trial, n: int = 300, with_samples: bool = True) -> None:
    with db.session_scope(url) as s:
        assert engine.finish_trial(s, trial.id, "completed", "time_limit", {"ticks": n}, "test")
    if not with_samples:
        return
    rows = []
    for k in range(n):
        v = dict.fromkeys(SAMPLE_COLUMNS, 0.0)
        v.update(trial_id=trial.id, tick=k, t=k / 60, x=20 * k / 60, vx=20.0, collision=False)
        v.update(phi_zpd=None, candidate=None, goal_x=None, goal_y=None)
        rows.append(tuple(v[c] for c in SAMPLE_COLUMNS))
    write_rows(db.engine_for(url), rows)


def test_every_trial_records_the_estimator_it_ran_with(sqlite_url: str) -> None:
    sid, pid = _participant(sqlite_url)
    first = _start(sqlite_url, pid)
    with db.session_scope(sqlite_url) as s:
        frozen = s.get_one(Study, sid).estimators["psn"]
    # an unassisted trial records phi with the PSN mode's estimator
    assert first.assistance == "none"
    assert (first.estimator_sha256, first.estimator_version) == (frozen["sha256"], 0)


def test_a_corrupt_estimator_stops_the_start_with_a_clear_error(sqlite_url: str) -> None:
    version, sha = _store(sqlite_url, _fitted())
    model, text = protocol(str(version))
    with db.session_scope(sqlite_url) as s:
        study = estimators.create_study(s, model, text)
        art = repo.zpd_artifact(s, sha)
        w = list(art.params["w_sa"])
        art.params = {**art.params, "w_sa": [w[0] * 2, *w[1:]]}  # one number changed
        p = repo.create_participants(s, study, 1)[0]
        with pytest.raises(estimators.EstimatorUnavailable, match="corrupt"):
            estimators.for_trial(s, study, p, "psn")


def _refits(url: str) -> tuple[Refits, list[dict]]:
    told: list[dict] = []
    return Refits(url, told.append), told


def test_a_refit_after_n_trials_is_recorded_by_the_next_trial(sqlite_url: str) -> None:
    sid, pid = _participant(sqlite_url, "zpd_refit: {every_trials: 2, prior_weight: 50}\n")
    refits, told = _refits(sqlite_url)
    try:
        t1 = _start(sqlite_url, pid)
        _complete(sqlite_url, t1)
        refits.after_end(pid)
        assert refits.wait(pid, 30)
        with db.session_scope(sqlite_url) as s:
            assert s.get_one(Participant, pid).estimator_sha256 is None  # one trial: not due
        t2 = _start(sqlite_url, pid)
        _complete(sqlite_url, t2)
        refits.after_end(pid)
        assert refits.wait(pid, 30)
    finally:
        refits.close()
    with db.session_scope(sqlite_url) as s:
        p = s.get_one(Participant, pid)
        prior = s.get_one(Study, sid).estimators["psn"]
        art = repo.zpd_artifact(s, p.estimator_sha256)
        assert art is not None and art.participant_id == pid and art.study_id == sid
        assert art.provenance["source"] == "refit"
        assert art.provenance["prior_sha256"] == prior["sha256"]
        assert art.provenance["trials"] == [t1.id, t2.id] and art.version == 1
        actions = s.scalars(sa.select(Event.action).where(Event.participant_id == pid)).all()
        assert "zpd.refitted" in actions
    assert told and told[-1]["type"] == "zpd_refit" and told[-1]["sha256"] == art.sha256
    t3 = _start(sqlite_url, pid)
    assert (t3.estimator_sha256, t3.estimator_version) == (art.sha256, 1)
    # the refit moved phi where the participant drove, the prior's units kept
    refit_est = zpd.from_dict(art.params)
    with db.session_scope(sqlite_url) as s:
        prior_est = zpd.from_dict(repo.zpd_artifact(s, prior["sha256"]).params)
    assert refit_est.norm == prior_est.norm
    track = refit_est.track  # type: ignore[attr-defined]
    far = np.zeros((1, 7))  # half a lap away: a part of the track they never drove
    far[0, :2], far[0, 2], far[0, 3] = track.centerline[len(track.s) // 2], 0.0, 30.0
    far[0, 2] = track.heading[len(track.s) // 2]
    near = far.copy()  # where they drove: the first straight at their speed
    near[0, :3], near[0, 3] = (*track.centerline[40], track.heading[40]), 20.0
    moved = abs(refit_est(near) - prior_est(near))[0]
    kept = abs(refit_est(far) - prior_est(far))[0]
    assert kept < moved
    # little data against a heavy prior: phi stays near the prior's everywhere
    with db.session_scope(sqlite_url) as s:
        tf = train.trials_frame([s.get_one(Trial, t1.id), s.get_one(Trial, t2.id)])
        samples = repo.samples_frame(s, [t1.id, t2.id])
    heavy, _ = train.refit_from_frames(prior_est, "racing", tf, samples, 8.0, 1e5)
    for state in (near, far):
        assert abs(heavy(state) - prior_est(state))[0] < 0.01


def test_a_failed_refit_keeps_the_previous_estimator_and_says_so(sqlite_url: str) -> None:
    sid, pid = _participant(sqlite_url, "zpd_refit: {every_trials: 1}\n")
    refits, told = _refits(sqlite_url)
    try:
        t1 = _start(sqlite_url, pid)
        _complete(sqlite_url, t1, with_samples=False)  # nothing to refit on
        refits.after_end(pid)
        assert refits.wait(pid, 30)
    finally:
        refits.close()
    with db.session_scope(sqlite_url) as s:
        p = s.get_one(Participant, pid)
        assert p.estimator_sha256 is None
        ev = s.scalars(
            sa.select(Event).where(Event.participant_id == pid, Event.action == "zpd.refit_failed")
        ).one()
        assert "no states of the learner" in ev.payload["reason"]
        frozen = s.get_one(Study, sid).estimators["psn"]
    assert told == [
        {"type": "zpd_refit_failed", "participant_id": pid, "reason": ev.payload["reason"]}
    ]
    t2 = _start(sqlite_url, pid)
    assert t2.estimator_sha256 == frozen["sha256"]


def test_a_trial_on_a_corrupt_estimator_does_not_start_and_the_dashboard_is_told(
    sqlite_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The live layer's start: no trial row, the reason in the audit log and on the dashboards'
    feed, and the participant's error says only that the assistance's estimator is away."""
    from server.config import Settings, get_settings
    from server.study.live import Live, TrialStartError

    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    monkeypatch.setattr(estimators, "CACHE", estimators.ArtifactCache())  # nothing read yet
    version, sha = _store(sqlite_url, _fitted())
    sid, pid = _participant(sqlite_url)
    with db.session_scope(sqlite_url) as s:
        study = s.get_one(Study, sid)
        study.estimators = {m: {"sha256": sha, "version": version} for m in ("blended", "psn")}
        art = repo.zpd_artifact(s, sha)
        w = list(art.params["w_sa"])
        art.params = {**art.params, "w_sa": [w[0] * 2, *w[1:]]}
    live = Live(Settings(database_url=sqlite_url, process_per_participant=False), with_view=False)
    told: list[dict] = []
    live.listeners.append(told.append)
    try:
        with db.session_scope(sqlite_url) as s:
            p = s.get_one(Participant, pid)
            ctx = engine.context(s, p)
            live.session(p, ctx.protocol.task, ctx.protocol.task_kwargs())
        with pytest.raises(TrialStartError, match="learnability estimator is unavailable") as e:
            live.start_trial(pid)
        assert "corrupt" not in str(e.value)  # the details are the researcher's
    finally:
        live.shutdown()
        get_settings.cache_clear()
    assert _count(sqlite_url, "trials") == 0
    with db.session_scope(sqlite_url) as s:
        ev = s.scalars(
            sa.select(Event).where(
                Event.participant_id == pid, Event.action == "trial.start_failed"
            )
        ).one()
    assert "corrupt" in ev.payload["reason"] and sha[:12] in ev.payload["reason"]
    failed = [m for m in told if m.get("type") == "trial_start_failed"]
    assert failed == [
        {"type": "trial_start_failed", "participant_id": pid, "reason": ev.payload["reason"]}
    ]
