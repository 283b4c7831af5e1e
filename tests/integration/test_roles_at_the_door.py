"""Roles at the participant's door: a read-only analyst's session obtains no participant code
(nor a panel identifier, which opens the participant's page through the open link) from any
API, page, event stream or export; a participant's 3D view opens to their own page and to
staff with live rights, to nobody else."""

from __future__ import annotations

import io
import json
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.config import get_settings
from server.storage import db, repo
from server.storage.models import Participant, Trial
from server.study import engine
from server.study.protocol import parse_protocol
from tests.integration.admin_support import PASSWORD, AdminEnv, make_env, password_hash
from tests.support.waiting import wait_until

PANEL = Path("tests/data/panel_racing.yaml").read_text()
PID = "5f1a2b3c4d5e6f7a8b9c0d1e"


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


def _secrets(env: AdminEnv) -> tuple[int, list[str]]:
    """A panel study with one open-link participant who has a finished trial; the panel
    study's id and every secret an analyst must not see (all link codes, the panel ids)."""
    with db.session_scope(env.url) as s:
        st = repo.create_study(s, parse_protocol(PANEL, "panel.yaml"), PANEL)
        sid, token = st.id, st.link_token
    r = env.anon.get(
        f"/s/{token}?PROLIFIC_PID={PID}&STUDY_ID=study77&SESSION_ID=sess77",
        follow_redirects=False,
    )
    assert r.status_code == 303
    with db.session_scope(env.url) as s:
        p = s.scalar(select(Participant).where(Participant.study_id == sid))
        ctx = engine.context(s, p)
        for step, payload in (("consent", {"agree": True}), ("instructions", {}), ("controls", {})):
            engine.complete_step(s, ctx, step, payload)
        t = engine.start_trial(s, ctx)
        engine.finish_trial(s, t.id, "completed", "time_limit", {"collisions": 0})
        codes = [c for (c,) in s.execute(select(Participant.code))]
    return sid, [*codes, PID, "sess77", "study77"]


def _leaks(body: bytes | str, secrets_: list[str]) -> list[str]:
    text = body.decode("utf-8", "replace") if isinstance(body, bytes) else body
    return [x for x in secrets_ if x in text]


def _unzipped(data: bytes) -> str:
    out = []
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        for name in z.namelist():
            raw = z.read(name)
            if name.endswith(".parquet"):
                out.append(pd.read_parquet(io.BytesIO(raw)).to_csv())
            else:
                out.append(raw.decode())
    return "\n".join(out)


def test_an_analysts_session_obtains_no_participant_code(
    env: AdminEnv, monkeypatch: pytest.MonkeyPatch
) -> None:
    from server.api import admin_live

    monkeypatch.setattr(admin_live, "SSE_LIFETIME_S", 3.0)  # the stream ends by itself
    monkeypatch.setattr(admin_live, "HEARTBEAT_S", 0.5)
    panel_sid, secrets_ = _secrets(env)
    ana, eve = env.client("ana"), env.client("eve")
    with db.session_scope(env.url) as s:
        pids = [p for (p,) in s.execute(select(Participant.id))]
        tids = [t for (t,) in s.execute(select(Trial.id))]
    sids = [env.study_id, panel_sid]
    fill = {"study_id": sids, "pid": pids, "trial_id": tids, "account_id": [1]}
    from server.storage.export import TABLES

    fill["table"] = list(TABLES)
    checked = 0
    for path, ops in env.app.openapi()["paths"].items():  # type: ignore[attr-defined]
        if "get" not in ops or not path.startswith("/api/admin") or path.endswith("/stream"):
            continue
        names = re.findall(r"\{(\w+)\}", path)
        combos = [path]
        for name in names:
            combos = [
                c.replace("{" + name + "}", str(v)) for c in combos for v in fill.get(name, ["x"])
            ]
        for concrete in combos:
            r = ana.get(concrete)
            body = _unzipped(r.content) if concrete.endswith(".zip") and r.is_success else r.content
            assert not _leaks(body, secrets_), (concrete, _leaks(body, secrets_))
            checked += 1
    for fmt in ("csv", "parquet"):
        r = ana.get(f"/api/admin/studies/{panel_sid}/export.zip", params={"format": fmt})
        assert r.status_code == 200
        exported = _unzipped(r.content)
        assert "participant_id" in exported and not _leaks(exported, secrets_), fmt
        assert '"pseudonymous": true' in exported  # manifest.json says so
    assert checked > 40
    print(f"analyst: {checked} admin GET answers checked, none with a code")
    # the dashboard's pages and the participant table's event stream
    pages = ["/admin", "/admin/audit", *[f"/admin/studies/{s}" for s in sids]]
    pages += [f"/admin/participants/{p}" for p in pids] + [
        f"/admin/trials/{t}/replay" for t in tids
    ]
    for page in pages:
        r = ana.get(page)
        assert r.status_code == 200 and not _leaks(r.text, secrets_), page
    live = env.app.state.live  # type: ignore[attr-defined]
    with ana.stream("GET", f"/api/admin/studies/{panel_sid}/stream") as stream:
        lines = stream.iter_lines()
        assert next(lines).startswith("retry")  # hello
        live.broadcast({"type": "participant", "participant_id": pids[-1]})
        for line in lines:
            if line.startswith("data:") and '"id"' in line and "condition" in line:
                row = json.loads(line[5:])
                assert row["code"] is None and not _leaks(line, secrets_)
                break
    # the roles that hand out links see the codes, and the panel ids
    rows = eve.get(f"/api/admin/studies/{panel_sid}/participants").json()
    assert rows[0]["code"] in secrets_
    detail = eve.get(f"/api/admin/participants/{rows[0]['id']}").json()
    assert detail["panel"]["pid"] == PID
    zipped = eve.get(f"/api/admin/studies/{panel_sid}/export.zip", params={"format": "csv"})
    assert rows[0]["code"] in _unzipped(zipped.content)


@pytest.fixture
def view_env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[object, str]]:
    """The app with 3D views, its hosts in its own process (cheap), a study and accounts."""
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    monkeypatch.setenv("PSNLAB_PROCESS_PER_PARTICIPANT", "false")
    get_settings.cache_clear()
    text = Path("tests/data/short_racing.yaml").read_text()
    with db.session_scope(sqlite_url) as s:
        for user, role in (("eve", "experimenter"), ("ana", "analyst")):
            repo.create_experimenter(s, user, password_hash(), role)
            repo.log_event(s, f"experimenter:{user}", "account.password_changed")
        st = repo.create_study(s, parse_protocol(text, "p.yaml"), text)
        (p,) = repo.create_participants(s, st, 1)
        code = p.code
    from server.app import create_app

    app = create_app(with_view=True)
    with TestClient(app):
        yield app, code
    get_settings.cache_clear()


def _staff(app: object, user: str) -> TestClient:
    c = TestClient(app)  # type: ignore[arg-type]
    r = c.post("/api/admin/login", json={"username": user, "password": PASSWORD})
    assert r.status_code == 200
    return c


def test_a_view_opens_to_its_page_and_to_staff_with_live_rights(view_env) -> None:
    app, code = view_env
    page = TestClient(app)  # type: ignore[arg-type]
    page.post(f"/api/p/{code}/steps/consent", json={"payload": {"agree": True}})
    state = page.get(f"/api/p/{code}").json()  # the instructions: the view warms up
    url = state["view_url"]
    token = url.strip("/").split("/")[-1]
    live = app.state.live  # type: ignore[attr-defined]
    wait_until(lambda: live.port_of(token), 120, "the view server is up")
    cookie = next(c for c in page.cookies.jar if c.name == "psn_view")
    assert cookie.path == f"/view/{token}" and cookie.has_nonstandard_attr("HttpOnly")
    assert page.get(url).status_code == 200  # the participant's own page
    assert _staff(app, "eve").get(url).status_code == 200  # live rights
    stranger = TestClient(app)  # type: ignore[arg-type]
    assert stranger.get(url).status_code == 404  # the URL alone opens nothing
    assert stranger.get(url + "index.html").status_code == 404
    guesser = TestClient(app, cookies={"psn_view": "guess"})  # type: ignore[arg-type]
    assert guesser.get(url).status_code == 404
    assert _staff(app, "ana").get(url).status_code == 404  # read-only: no view
    from starlette.testclient import WebSocketDenialResponse
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises((WebSocketDenialResponse, WebSocketDisconnect)):  # closed unaccepted
        with stranger.websocket_connect(url.rstrip("/")):
            pass
    # nor do the analyst's answers carry the URL
    with db.session_scope(live.url) as s:
        pid = repo.participant_by_code(s, code).id
    assert _staff(app, "ana").get(f"/api/admin/participants/{pid}").json()["view_url"] is None
    assert _staff(app, "eve").get(f"/api/admin/participants/{pid}").json()["view_url"] == url
