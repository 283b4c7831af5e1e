"""What PSN did, kept for the people who study it: every beam search (per candidate mean
phi_zpd, R and J, the choice, alpha') is stored with its trial, shown in the live monitor and
the replay, exported, loaded by analysis and summarised in the report."""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import delete, func, select

import analysis
from analysis.report import build_report
from analysis.synth import SynthSpec, make_database, write_study
from server.assist.policy import Decision
from server.assist.psn_core import BeamRecord
from server.config import Settings, get_settings
from server.storage import db, repo
from server.storage.export import export_study, stream_csv
from server.storage.models import Participant, PsnDecision, Study, Trial
from server.study.live import Live
from server.study.live_status import LiveStatus
from server.study.plan import steps
from server.study.protocol import parse_protocol
from tests.support.waiting import wait_until

ROOT = Path(__file__).resolve().parents[2]

PROTOCOL = """
name: PSN decisions test
task: racing
conditions: [psn]
texts: {consent: c, instructions: i}
phases:
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 3, countdown_s: 0.2, reconnect_grace_s: 20}
"""
EVERY = 30  # the fake policy searches every 30 ticks, like racing PSN's 0.5 s replan


class BeamEveryHalfSecond:
    """A stand-in for a PSN policy: drives straight, and on every EVERY-th tick reports a new
    beam search of three candidates (one with a non-finite J, as a broken score would give)."""

    def __init__(self) -> None:
        self.k = 0

    def reset(self, sim: Any) -> None:
        self.k = 0

    def act(self, sim: Any, user: np.ndarray) -> Decision:
        self.k += 1
        beam = None
        if self.k % EVERY == 1:
            n = self.k // EVERY
            beam = BeamRecord.of(
                np.array([[0.2, 0.4], [0.9, 0.9], [0.5, 0.5]]),
                np.array([1.0, 0.5, 0.0]),
                np.array([0.65, 0.7 + n, math.nan]),
                chosen=1,
                alpha=0.08,
                goals=np.array([[1, 2], [3, 4], [5, 6]]),
                ids=[7, 8, 9],
            )
        return Decision(
            applied=np.array([0.0, 0.4, 0.0]),
            alpha=0.08,
            phi_zpd=0.9,
            candidate=1,
            goal=(3.0, 4.0),
            beam=beam,
        )

    def close(self) -> None:
        pass


@pytest.fixture
def live_trial(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Any:
    """A racing PSN trial run by the real Live and TrialRunner (in this process) under the fake
    policy, in a migrated SQLite file; yields (url, live, participant id)."""
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    monkeypatch.setattr(
        "server.assist.policy.make_policy", lambda mode, task, params=None: BeamEveryHalfSecond()
    )
    proto = parse_protocol(PROTOCOL)
    with db.session_scope(sqlite_url) as s:
        study = repo.create_study(s, proto, PROTOCOL, seed=1)
        (p,) = repo.create_participants(s, study, 1)
        p.status, p.current_step = "active", steps(proto).index("trial:0")
        pid = p.id
    live = Live(Settings(database_url=sqlite_url, process_per_participant=False), with_view=False)
    with db.session_scope(sqlite_url) as s:
        live.session(s.get(Participant, pid), proto.task, proto.task_kwargs())
    yield sqlite_url, live, pid
    live.shutdown()
    get_settings.cache_clear()


def test_runner_stores_every_decision_with_its_trial(live_trial) -> None:
    from server.api.admin import live_status
    from server.api.admin_live import Replays, _state
    from server.api.auth import Staff

    url, live, pid = live_trial
    tid = live.start_trial(pid)
    host = live.sessions[pid].host  # released once this, the last trial, has ended
    # the live monitor's endpoint shows the latest decision while the trial runs
    request = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(live=live)))
    analyst = Staff(1, "ana", "analyst", "csrf", False)  # reads the monitor; no live view

    def monitor() -> dict[str, Any] | None:
        st = live_status(pid, request, analyst)
        return st if st.get("beam") else None

    seen = wait_until(monitor, 60)
    assert seen["running"] and seen["beam"]["chosen"] == 1
    assert seen["view_url"] is None  # an analyst sees the monitor, not the participant's view
    assert seen["beam"]["phi_mean"] == pytest.approx([0.3, 0.9, 0.5])
    assert seen["beam"]["j"][2] is None  # NaN becomes null: PostgreSQL's JSON has no NaN

    def ended() -> str | None:
        with db.session_scope(url) as s:
            status = s.get(Trial, tid).status
        return None if status == "running" else status

    assert wait_until(ended, 60) == "completed"

    with db.session_scope(url) as s:
        rows = repo.psn_decisions(s, tid)
        samples = repo.samples_frame(s, [tid])
    n_ticks = len(samples)
    assert abs(n_ticks - 180) <= 1  # 3 s at 60 Hz
    assert [r["tick"] for r in rows] == list(range(1, n_ticks + 1, EVERY))
    first = rows[0]
    assert first["chosen"] == 1 and first["alpha"] == pytest.approx(0.08)
    assert first["phi_mean"] == pytest.approx([0.3, 0.9, 0.5])
    assert first["reward"] == [1.0, 0.5, 0.0] and first["j"][:2] == pytest.approx([0.65, 0.7])
    assert first["j"][2] is None and first["goals"] == [[1, 2], [3, 4], [5, 6]]
    assert first["ids"] == [7, 8, 9]
    # each decision sits on its tick's sample row (same tick and t)
    by_tick = samples.set_index("tick")
    for r in rows:
        assert by_tick.loc[r["tick"], "t"] == pytest.approx(r["t"])
    assert rows[-1]["j"][1] == pytest.approx(0.7 + len(rows) - 1)  # the last, not a copy
    # the last decision stays on the status the monitor reads after the end
    assert host.status.beam["tick"] == rows[-1]["tick"]

    # the replay shows the decision in effect at its time: the latest at or before it
    replays = Replays()
    try:
        r = replays.open(tid)
        t0 = r.t0
        r.replay.seek(rows[2]["t"] + 0.2)
        st = _state(r)
        assert st["decisions"] == len(rows) and st["decision"]["tick"] == rows[2]["tick"]
        assert st["decision"]["t"] == pytest.approx(rows[2]["t"] - t0)
        r.replay.seek(rows[2]["t"] - 0.01)
        assert _state(r)["decision"]["tick"] == rows[1]["tick"]
        r.replay.seek(0.0)  # clamped to the first sample, tick 1: the first search's
        assert _state(r)["decision"]["tick"] == rows[0]["tick"]
    finally:
        replays.shutdown()


def test_decisions_cross_the_worker_pipe() -> None:
    """RemoteHost pickles the end summary and rebuilds LiveStatus from asdict(): both keep
    the decisions."""
    from server.study.trial_record import json_safe

    beam = {
        "tick": 31,
        "t": 0.5,
        **json_safe(
            BeamRecord.of(
                np.ones((2, 3)), np.array([0.0, np.inf]), np.array([0.5, 1.0]), 1, 0.4
            ).to_dict()
        ),
    }
    assert beam["reward"] == [0.0, None]
    st = LiveStatus(**pickle.loads(pickle.dumps(asdict(LiveStatus(tick=31, beam=beam)))))
    assert st.beam == beam
    summary = {"trial_id": 1, "decisions": [beam] * 3}
    assert pickle.loads(pickle.dumps(summary)) == summary


def test_export_loads_and_deletes_decisions(db_url: str, tmp_path: Path) -> None:
    engine = db.make_engine(db_url)
    made = write_study(engine, SynthSpec(task="racing", n_per_condition=2, samples_per_trial=90))
    other = write_study(
        engine, SynthSpec(task="racing", n_per_condition=1, samples_per_trial=30, seed=4)
    )
    sid = made.study_id
    with engine.connect() as conn:
        psn_trials = conn.execute(
            select(func.count())
            .select_from(Trial)
            .where(Trial.study_id == sid, Trial.assistance == "psn")
        ).scalar()
        stored = conn.execute(
            select(func.count()).select_from(PsnDecision).join(Trial).where(Trial.study_id == sid)
        ).scalar()
    assert psn_trials == 4 and stored == 4 * 3  # 90 ticks: searches at 0, 30, 60

    s = export_study(db_url, sid, tmp_path, chunk_rows=7)
    assert s.counts["decisions"] == stored * 5  # one row per candidate of a 5-wide beam
    dec = pd.read_parquet(tmp_path / "decisions.parquet")
    csv = pd.read_csv(tmp_path / "decisions.csv")
    assert len(dec) == len(csv) == stored * 5
    assert (dec.groupby(["trial_id", "tick"])["chosen"].sum() == 1).all()
    best = dec.loc[dec.groupby(["trial_id", "tick"])["j"].idxmax()]
    assert best["chosen"].all()  # the chosen candidate is the argmax of J
    assert dec["j"].to_numpy() == pytest.approx(0.5 * dec["phi_mean"] + 0.5 * dec["reward"])
    assert (
        b"".join(stream_csv(db_url, sid, "decisions", chunk_rows=4))
        == (tmp_path / "decisions.csv").read_bytes()
    )
    assert (
        "candidate_id"
        in json.loads((tmp_path / "manifest.json").read_text())["codebook"]["decisions"]
    )

    from_db = analysis.load(engine, study_id=sid).decisions
    from_folder = analysis.load(tmp_path).decisions
    pd.testing.assert_frame_equal(from_db, from_folder)
    assert from_db["candidate_id"].dtype == "Int64" and len(from_db) == stored * 5

    # deleting a participant deletes its decisions; deleting the study deletes the rest
    with db.session_scope(db_url) as ss:
        pid = ss.scalar(
            select(Trial.participant_id)
            .where(Trial.study_id == sid, Trial.assistance == "psn")
            .limit(1)
        )
        ss.execute(delete(Participant).where(Participant.id == pid))
    with engine.connect() as conn:
        left = conn.execute(
            select(func.count()).select_from(PsnDecision).join(Trial).where(Trial.study_id == sid)
        ).scalar()
        assert left == stored - 2 * 3  # the participant's 2 practice trials
    with db.session_scope(db_url) as ss:
        ss.execute(delete(Study).where(Study.id == sid))
    with engine.connect() as conn:
        remaining = set(conn.execute(select(PsnDecision.trial_id)).scalars())
        kept = set(conn.execute(select(Trial.id).where(Trial.study_id == other.study_id)).scalars())
    assert remaining and remaining <= kept  # only the other study's decisions are left
    engine.dispose()


@pytest.fixture(scope="module")
def report_dbs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[str, int]]:
    """Three racing studies: with PSN decisions, with PSN trials but none recorded, and with
    no PSN condition at all."""
    folder = tmp_path_factory.mktemp("psn_report")
    no_psn = folder / "no_psn.yaml"
    no_psn.write_text(
        (ROOT / "study_protocols" / "racing.yaml")
        .read_text()
        .replace("conditions: [psn, blended, none]", "conditions: [blended, none]")
    )
    url = f"sqlite:///{folder / 'r.sqlite'}"
    made = make_database(
        url,
        SynthSpec(task="racing", n_per_condition=3, samples_per_trial=120, seed=5),
        SynthSpec(
            task="racing", n_per_condition=3, samples_per_trial=120, seed=6, psn_decisions=False
        ),
        SynthSpec(
            task="racing", n_per_condition=3, samples_per_trial=120, seed=7, protocol_path=no_psn
        ),
    )
    return {k: (url, m.study_id) for k, m in zip(("with", "without", "no_psn"), made, strict=True)}


def test_report_summarises_psn_decisions(report_dbs, tmp_path) -> None:
    url, sid = report_dbs["with"]
    data = analysis.load(url, study_id=sid)
    out = build_report(data, tmp_path)
    doc = out.html.read_text()
    assert "What PSN did" in doc and (tmp_path / "psn.png").exists()
    searches = data.decisions.drop_duplicates(["trial_id", "tick"])
    psn_practice = data.trials[(data.trials.assistance == "psn") & data.trials.included]
    assert f"PSN made {len(searches)} beam searches over {len(psn_practice)} of the" in doc
    chosen = pd.read_csv(tmp_path / "psn_chosen.csv")
    assert chosen["decisions"].sum() == len(searches)
    expected = data.decisions[data.decisions.chosen].groupby("candidate_id").size()
    assert chosen.set_index("candidate")["decisions"].to_dict() == expected.to_dict()
    assert "No PSN decisions recorded" not in doc


def test_report_says_when_it_cannot_show_decisions(report_dbs, tmp_path) -> None:
    url, sid = report_dbs["without"]
    doc = build_report(analysis.load(url, study_id=sid), tmp_path / "a").html.read_text()
    assert "No PSN decisions recorded for the" in doc and "cannot be computed" in doc
    assert (tmp_path / "a" / "psn.png").exists()  # alpha' and phi still come from samples
    url, sid = report_dbs["no_psn"]
    data = analysis.load(url, study_id=sid)
    assert data.decisions.empty and "psn" not in data.conditions
    out = build_report(data, tmp_path / "b")
    doc = out.html.read_text()
    assert "No PSN decisions recorded: this study has no PSN practice trial." in doc
    assert not (tmp_path / "b" / "psn.png").exists()
    assert pd.read_csv(tmp_path / "b" / "psn_chosen.csv").empty
