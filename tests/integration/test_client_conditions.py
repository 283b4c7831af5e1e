"""The system check and the per-trial client conditions through the participant API, on both
engines: stored, screened out or flagged by the protocol, refused when malformed (and then
nothing changes), exported, and used by the analysis as trial exclusions."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

import analysis
from analysis.report import build_report
from server.storage import db, repo
from server.storage.export import export_study
from server.storage.models import Event, Participant, Trial
from server.study import engine
from server.study.protocol import load_protocol

GOOD = {
    "webgl": True,
    "renderer": "test GPU",
    "render_s": 3.0,
    "frames": 180,
    "fps_median": 60.0,
    "fps_p5": 55.0,
    "canvas_w": 1280,
    "canvas_h": 720,
    "window_w": 1280,
    "window_h": 720,
    "dpr": 1.0,
    "rtt_ms": 12.5,
    "rtt_ms_max": 20.0,
    "rtt_n": 5,
    "gamepads": [],
    "user_agent": "Mozilla/5.0 test",
}
CLIENT = {
    "complete": True,
    "page_loads": 1,
    "duration_s": 6.0,
    "frames": 300,
    "fps_median": 50.0,
    "fps_p5": 12.5,
    "fps_source": "view",
    "latency_ms_median": 48.0,
    "latency_ms_p95": 90.0,
    "latency_n": 14,
    "latency_source": "pose",
    "controls_sent": 360,
    "controls_unsent": 2,
    "controls_dropped": 1,
    "focus_losses": 1,
    "visibility_losses": 0,
    "window_w": 960,
    "window_h": 600,
    "dpr": 1.0,
    "user_agent": "Mozilla/5.0 test",
}


def _study(url: str, path: str, n: int = 3) -> tuple[int, list[str]]:
    model, text = load_protocol(path)
    with db.session_scope(url) as s:
        study = repo.create_study(s, model, text, seed=1)
        return study.id, [p.code for p in repo.create_participants(s, study, n)]


@pytest.fixture
def app_client(configured_db: str) -> Iterator[TestClient]:
    from server.app import create_app

    with TestClient(create_app(with_view=False)) as c:
        yield c


def test_system_check_passes_flags_or_screens_out(
    app_client: TestClient, configured_db: str
) -> None:
    c, url = app_client, configured_db
    _, (flagged, passed, _) = _study(url, "tests/data/short_racing.yaml")
    sid, (screened, _, _) = _study(url, "tests/data/screening_racing.yaml")
    # the defaults (allow): a slow machine is flagged and goes on
    assert c.get(f"/api/p/{flagged}").json()["system_check"]["below"] == "allow"
    slow = {**GOOD, "fps_median": 11.0, "rtt_ms": 400.0}
    r = c.post(f"/api/p/{flagged}/system-check", json=slow)
    assert r.status_code == 200, r.text
    res = r.json()["system_check_result"]
    assert res["action"] == "allowed" and len(res["failures"]) == 2
    assert "about 11 frames a second" in res["failures"][0]
    assert (
        c.post(f"/api/p/{flagged}/steps/consent", json={"payload": {"agree": True}}).json()["step"]
        == "instructions"
    )
    # after consent the check is over
    assert c.post(f"/api/p/{flagged}/system-check", json=GOOD).status_code == 409
    assert (
        c.post(f"/api/p/{passed}/system-check", json=GOOD).json()["system_check_result"]["action"]
        == "passed"
    )

    # exclude: screened out, told why, with a code; nothing more can start
    r = c.post(f"/api/p/{screened}/system-check", json=GOOD)  # 60 fps < 90
    view = r.json()
    res = view["system_check_result"]
    assert res["action"] == "excluded" and res["screen_out_code"].startswith("S")
    assert view["excluded"] is True and view["status"] == "excluded"
    assert c.post(f"/api/p/{screened}/system-check", json=GOOD).status_code == 409
    assert c.get(f"/api/p/{screened}").json()["system_check_result"] == res  # after a reload
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, screened)
        assert p.excluded and p.status == "excluded"
        assert p.exclusion_reason.startswith("system check: fps 60.0 (threshold 90.0)")
        assert p.system_check["report"]["renderer"] == "test GPU"
        actions = s.scalars(select(Event.action).where(Event.participant_id == p.id)).all()
        assert actions[-2:] == ["system_check.done", "participant.screened_out"]


def test_malformed_reports_are_refused_and_change_nothing(
    app_client: TestClient, configured_db: str
) -> None:
    c, url = app_client, configured_db
    _, (code, other, _) = _study(url, "tests/data/short_racing.yaml")
    for bad, field in (
        ({**GOOD, "fps_median": -1}, "fps_median"),
        ({**GOOD, "rtt_ms": "fast"}, "rtt_ms"),
        ({**GOOD, "user_agent": "x" * 600}, "user_agent"),
        ({**GOOD, "admin": True}, "admin"),
        ({k: v for k, v in GOOD.items() if k != "window_w"}, "window_w"),
    ):
        r = c.post(f"/api/p/{code}/system-check", json=bad)
        assert r.status_code == 422 and field in r.json()["detail"], (field, r.json())
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        assert p.system_check is None and p.status == "invited"
        assert not s.scalars(
            select(Event).where(Event.participant_id == p.id, Event.action.like("system_check%"))
        ).all()
        p.current_step = 3  # the first trial
        ctx = engine.context(s, p)
        tid = engine.start_trial(s, ctx).id

    for bad, field in (
        ({**CLIENT, "fps_p5": float("1e9")}, "fps_p5"),
        ({**CLIENT, "latency_source": "guess"}, "latency_source"),
        ({**CLIENT, "controls_dropped": -3}, "controls_dropped"),
        ({k: v for k, v in CLIENT.items() if k != "complete"}, "complete"),
    ):
        r = c.post(f"/api/p/{code}/trials/{tid}/client", json=bad)
        assert r.status_code == 422 and field in r.json()["detail"], (field, r.json())
    # another participant's trial is not theirs to report on
    assert c.post(f"/api/p/{other}/trials/{tid}/client", json=CLIENT).status_code == 404
    with db.session_scope(url) as s:
        assert s.get(Trial, tid).client is None


def test_client_conditions_are_stored_exported_and_exclude_trials(
    app_client: TestClient, configured_db: str, tmp_path: Path
) -> None:
    c, url = app_client, configured_db
    sid, codes = _study(url, "tests/data/screening_racing.yaml", 2)  # fps_p5_below: 20
    tids = []
    with db.session_scope(url) as s:
        for code in codes:
            p = repo.participant_by_code(s, code)
            p.current_step, p.status = 3, "active"
            tids.append(engine.start_trial(s, engine.context(s, p)).id)
    slow, fine = tids
    # what the page sent as it left, then the complete report, then a stale partial one
    partial = {**CLIENT, "complete": False, "frames": 100}
    assert c.post(f"/api/p/{codes[0]}/trials/{slow}/client", json=partial).json()["stored"]
    assert c.post(f"/api/p/{codes[0]}/trials/{slow}/client", json=CLIENT).json()["stored"]
    assert not c.post(f"/api/p/{codes[0]}/trials/{slow}/client", json=partial).json()["stored"]
    assert c.post(
        f"/api/p/{codes[1]}/trials/{fine}/client", json={**CLIENT, "fps_p5": 40.0}
    ).json()["stored"]
    with db.session_scope(url) as s:
        for tid in tids:
            engine.finish_trial(
                s,
                tid,
                "completed",
                "time_limit",
                {"lap_time_s": None, "collisions": 0, "task_completed": False},
            )
        assert s.get(Trial, slow).client["frames"] == 300
        n = len(s.scalars(select(Event).where(Event.action == "trial.client_conditions")).all())
        assert n == 2  # one audit entry per complete report

    summary = export_study(url, sid, tmp_path / "export", formats=("csv", "parquet"))
    assert summary.counts["trials"] == 2
    trials = pd.read_parquet(tmp_path / "export" / "trials.parquet").set_index("trial_id")
    assert trials.loc[slow, "client_fps_p5"] == 12.5
    assert trials.loc[slow, "client_latency_ms_median"] == 48.0
    assert trials.loc[slow, "client_controls_dropped"] == 1
    assert trials.loc[slow, "client_user_agent"] == "Mozilla/5.0 test"
    assert bool(trials.loc[slow, "client_complete"]) is True
    csv = pd.read_csv(tmp_path / "export" / "trials.csv").set_index("trial_id")
    assert csv.loc[fine, "client_fps_p5"] == 40.0
    manifest = json.loads((tmp_path / "export" / "manifest.json").read_text())
    assert "client_fps_median, client_fps_p5" in manifest["codebook"]["client_conditions"]

    # the analysis: the protocol's fps_p5_below: 20 excludes the slow trial, from the database
    # and from the export alike; the report's option can replace the criteria
    for source in (url, tmp_path / "export"):
        data = analysis.load(source, sid) if source == url else analysis.load(source)
        t = data.trials.set_index("trial_id")
        assert bool(t.loc[slow, "client_excluded"]) and not t.loc[slow, "included"]
        assert t.loc[slow, "exclusion_reason"] == "client conditions: fps 5th percentile 12.5 < 20"
        assert t.loc[fine, "included"] and not t.loc[fine, "client_excluded"]
    rep = build_report(data, tmp_path / "report")
    assert (
        "client conditions: fps 5th percentile 12.5 &lt; 20" in rep.html.read_text()
        or "client conditions: fps 5th percentile 12.5 < 20" in rep.html.read_text()
    )
    looser = build_report(data, tmp_path / "report2", exclude_trials_if={"fps_p5_below": 10})
    assert "client conditions" not in looser.html.read_text()
    with db.session_scope(url) as s:  # a participant's system check is exported with them
        p = s.scalars(select(Participant).where(Participant.study_id == sid)).first()
        p.system_check = {
            "action": "allowed",
            "passed": False,
            "failures": [{"check": "fps"}],
            "report": GOOD,
        }
    parts = pd.read_parquet(
        export_study(url, sid, tmp_path / "e2", formats=("parquet",)).out_dir
        / "participants.parquet"
    )
    row = parts.sort_values("participant_id").iloc[0]
    assert row["syscheck_action"] == "allowed" and row["syscheck_failures"] == "fps"
    assert row["syscheck_fps_median"] == 60.0 and row["syscheck_rtt_ms"] == 12.5
