"""Deletion that deletes: a marker string planted in every field a participant (or their
machine, or their panel) supplies is found nowhere afterwards — in no row of any table and in
no export — after a withdrawal under `withdrawal: {data: delete}` and after an experimenter's
delete, on SQLite and PostgreSQL; on SQLite not in the database file either. What stays is the
documented tombstone, and another participant's data are untouched."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import pandas as pd
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, insert, make_url, select

from server.config import get_settings
from server.storage import db, export, repo
from server.storage.models import (
    SAMPLE_COLUMNS,
    Base,
    Event,
    Participant,
    PsnDecision,
    Sample,
    Study,
    ZpdArtifact,
)
from server.study import engine
from server.study.plan import steps
from server.study.protocol import parse_protocol
from tests.integration.admin_support import PASSWORD, password_hash

MARK = "zqxw7mark"  # letters and digits: a panel identifier may carry it too
KEEP = "keep5other"  # planted in another participant, who stays: the walk must find it
PROTOCOL = (
    Path("tests/data/panel_racing.yaml")
    .read_text()
    .replace("withdrawal: {data: keep}", "withdrawal: {data: delete}")
    .replace(
        "  - {id: fun,",
        '  - {id: notes, type: text, prompt: "Anything else?", required: false}\n  - {id: fun,',
    )
)
TLX = {f"tlx_{k}": 50 for k in ("mental", "physical", "temporal", "performance", "effort",
                                "frustration")}  # fmt: skip


def _syscheck(mark: str) -> dict[str, Any]:
    return {
        "webgl": True,
        "renderer": f"GPU {mark}",
        "fps_median": 60.0,
        "window_w": 1280,
        "window_h": 800,
        "rtt_ms": 10.0,
        "gamepads": [f"pad {mark}"],
        "user_agent": f"Mozilla/5.0 {mark}",
    }


def _plant(c: TestClient, url: str, code: str, mark: str) -> int:
    """Everything a participant supplies, each with `mark` in it, through the participant
    API (and a trial with samples, decisions and a refit, as the runner would store them)."""
    api = f"/api/p/{code}"
    assert c.post(f"{api}/system-check", json=_syscheck(mark)).status_code == 200
    r = c.post(f"{api}/steps/consent", json={"payload": {"agree": True, "note": mark}})
    assert r.status_code == 422  # refused, and so never stored
    assert c.post(f"{api}/steps/consent", json={"payload": {"agree": True}}).status_code == 200
    assert c.post(f"{api}/steps/instructions", json={"payload": {}}).status_code == 200
    r = c.post(f"{api}/steps/controls", json={"payload": {"device": f"wheel {mark}"}})
    assert r.status_code == 200
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        ctx = engine.context(s, p)
        tid = engine.start_trial(s, ctx, "host-a").id
        pid = p.id
        art = ZpdArtifact(
            task="racing",
            kind="linear",
            version=1000 + pid,
            sha256=f"{pid:064d}",
            features="linear:psn_park",
            params={},
            provenance={"from": f"refit of {mark}"},
            participant_id=pid,
        )
        s.add(art)
        p.estimator_sha256 = art.sha256
    row = dict.fromkeys(SAMPLE_COLUMNS, 0.0) | {"trial_id": tid, "collision": False}
    with db.engine_for(url).begin() as conn:
        conn.execute(insert(Sample), [{**row, "tick": k} for k in range(1, 31)])
        conn.execute(
            insert(PsnDecision),
            [{"trial_id": tid, "tick": 10, "t": 0.1, "chosen": 0, "alpha": 0.5,
              "phi_mean": [0.1], "reward": [1.0], "j": [0.5], "goals": None, "ids": [0]}],
        )  # fmt: skip
    report = {"complete": True, "frames": 100, "user_agent": f"Mozilla/5.0 {mark}"}
    assert c.post(f"{api}/trials/{tid}/client", json=report).json()["stored"]
    with db.session_scope(url) as s:
        engine.finish_trial(s, tid, "completed", "time_limit", {"collisions": 0})
        p = repo.participant_by_code(s, code)
        p.current_step = steps(repo.study_protocol(p.study)).index("questionnaire")
    answers = {**TLX, "notes": f"I am {mark}", "fun": 4}
    r = c.post(f"{api}/steps/questionnaire", json={"payload": {"answers": answers}})
    assert r.status_code == 200, r.text
    return tid


def _walk(url: str) -> str:
    """Every row of every table, as text."""
    out = []
    eng = create_engine(url)
    with eng.connect() as conn:
        for table in Base.metadata.sorted_tables:
            for row in conn.execute(select(table)):
                out.append(f"{table.name}: {json.dumps(list(row), default=str)}")
    eng.dispose()
    return "\n".join(out).lower()


def _exports(url: str, study_id: int, tmp: Path, staff: TestClient) -> str:
    """Every export of the study: files (CSV and Parquet), streamed CSVs, the dashboard's zip."""
    out = []
    summary = export.export_study(url, study_id, tmp, formats=("csv", "parquet"))
    for path in sorted(summary.out_dir.iterdir()):
        if path.suffix == ".parquet":
            out.append(pd.read_parquet(path).to_csv())
        else:
            out.append(path.read_text())
    for table in export.TABLES:
        out.append(b"".join(export.stream_csv(url, study_id, table)).decode())
        r = staff.get(f"/api/admin/studies/{study_id}/export/{table}.csv")
        assert r.status_code == 200
        out.append(r.text)
    for fmt in ("csv", "parquet"):
        r = staff.get(f"/api/admin/studies/{study_id}/export.zip", params={"format": fmt})
        with zipfile.ZipFile(io.BytesIO(r.content)) as z:
            for name in z.namelist():
                raw = z.read(name)
                out.append(
                    pd.read_parquet(io.BytesIO(raw)).to_csv()
                    if name.endswith(".parquet")
                    else raw.decode()
                )
    return "\n".join(out).lower()


def _file_bytes(url: str) -> bytes:
    path = Path(make_url(url).database or "")
    return b"".join(p.read_bytes() for p in (path, Path(f"{path}-wal")) if p.exists())


def test_a_deletion_leaves_no_trace_of_what_the_participant_supplied(
    db_url: str, monkeypatch, tmp_path: Path
) -> None:
    url = db_url
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    with db.session_scope(url) as s:
        repo.create_experimenter(s, "eve", password_hash(), "experimenter")
        repo.log_event(s, "experimenter:eve", "account.password_changed")
        st = repo.create_study(s, parse_protocol(PROTOCOL, "p.yaml"), PROTOCOL, seed=9)
        sid, token = st.id, st.link_token
        (by_link,) = repo.create_participants(s, st, 1)
        link_code = by_link.code
    from server.app import create_app

    with TestClient(create_app(with_view=False)) as c:
        eve = TestClient(c.app)
        csrf = eve.post("/api/admin/login", json={"username": "eve", "password": PASSWORD})
        csrf_token = csrf.json()["csrf_token"]
        # A: an open-link participant who withdraws with `data: delete`
        query = {"PROLIFIC_PID": MARK, "STUDY_ID": MARK, "SESSION_ID": MARK}
        r = c.get(f"/s/{token}", params=query, follow_redirects=False)
        code_a = r.headers["location"][3:]
        tid_a = _plant(c, url, code_a, MARK)
        # B: a per-participant link with the panel's parameters, deleted by the experimenter
        r = c.get(f"/p/{link_code}", params={**query, "PROLIFIC_PID": f"{MARK}b"},
                  follow_redirects=False)  # fmt: skip
        assert r.status_code == 303
        tid_b = _plant(c, url, link_code, MARK)
        # C: another participant, who stays
        r = c.get(f"/s/{token}", params={"PROLIFIC_PID": KEEP}, follow_redirects=False)
        code_c = r.headers["location"][3:]
        _plant(c, url, code_c, KEEP)
        assert MARK in _walk(url) and MARK in _exports(url, sid, tmp_path / "before", eve)
        sqlite = make_url(url).get_backend_name() == "sqlite"
        assert not sqlite or MARK.encode() in _file_bytes(url).lower()

        r = c.post(f"/api/p/{code_a}/withdraw", json={"confirm": True, "reason": f"I {MARK}"})
        assert r.status_code == 200 and r.json()["withdrawn"]
        with db.session_scope(url) as s:
            pid_b = repo.participant_by_code(s, link_code).id
        r = eve.post(
            f"/api/admin/participants/{pid_b}/delete",
            json={"reason": "asked by e-mail", "confirm": link_code},
            headers={"X-CSRF-Token": csrf_token},
        )
        assert r.status_code == 200, r.text
        assert r.json()["trials"] == 1 and r.json()["samples"] == 30

        rows = _walk(url)
        assert MARK not in rows, [line for line in rows.splitlines() if MARK in line][:5]
        assert KEEP in rows  # the walk reads those tables: C's data are all there
        exported = _exports(url, sid, tmp_path / "after", eve)
        assert MARK not in exported and KEEP in exported
        if sqlite:  # secure_delete, the WAL checkpointed: not in the file either
            assert MARK.encode() not in _file_bytes(url).lower()

        # the tombstone: that A withdrew, when, in which arm; their link and the panel's
        # link find the end again
        with db.session_scope(url) as s:
            a = repo.participant_by_code(s, code_a)
            assert (a.status, a.condition) == ("withdrawn", "none") and a.withdrawn_at
            assert a.panel == "prolific" and a.panel_pid.startswith("withdrawn:")
            assert a.system_check is None and a.panel_params is None
            kept = {
                e.action: e.payload
                for e in s.scalars(select(Event).where(Event.participant_id == a.id))
            }
            assert set(kept) == {"participant.withdrawn", "participant.withdrawal_data_deleted"}
            assert kept["participant.withdrawn"] == {"step": "debrief", "data": "delete"}
            assert kept["participant.withdrawal_data_deleted"]["trials"] == 1
            gone = s.scalar(select(Event).where(Event.action == "participant.deleted")).payload
            assert gone["participant_id"] == pid_b and gone["condition"] == "none"
            assert s.get(Participant, pid_b) is None
            assert s.scalar(select(Study.id).where(Study.id == sid)) == sid
            for tid in (tid_a, tid_b):
                assert not s.scalar(select(Sample.tick).where(Sample.trial_id == tid))
        state = c.get(f"/api/p/{code_a}").json()
        assert state["step"] == "withdrawn" and state["return_url"].endswith("cc=RETURNED")
        with db.session_scope(url) as s:  # reading the end adds nothing to the tombstone
            assert repo.participant_by_code(s, code_a).last_seen_at is None
        again = c.get(f"/s/{token}", params={"PROLIFIC_PID": MARK.upper()}, follow_redirects=False)
        assert again.headers["location"] == f"/p/{code_a}"
    get_settings.cache_clear()
