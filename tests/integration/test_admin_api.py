"""The dashboard's API on a real database: studies from protocol files, links, interventions
with their audit entries, data deletion, exports read back with pandas, and concurrency (two
experimenters at once; a trial ending by itself while an experimenter aborts it)."""

from __future__ import annotations

import io
import threading
import zipfile
from collections.abc import Iterator

import pandas as pd
import pytest
import sqlalchemy as sa

from server.storage import db
from server.storage.models import Participant, Trial
from server.study import engine
from tests.integration.admin_support import PROTOCOL_YAML, AdminEnv, make_env


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


@pytest.fixture
def env_any(db_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    """On SQLite and on PostgreSQL."""
    yield from make_env(db_url, monkeypatch)


def rows(env: AdminEnv, sql: str, **params: object) -> list[sa.Row]:
    with sa.create_engine(env.url).connect() as c:
        return list(c.execute(sa.text(sql), params))


def to_trial(env: AdminEnv, pid: int, running: bool = True) -> int | None:
    """Walk a participant to their first trial (as the participant API would); start it."""
    with db.session_scope(env.url) as s:
        ctx = engine.context(s, s.get(Participant, pid))
        engine.complete_step(s, ctx, "consent", {"agree": True})
        engine.complete_step(s, ctx, "instructions")
        engine.complete_step(s, ctx, "controls", {"device": "test"})
        return engine.start_trial(s, ctx).id if running else None


def test_studies_links_and_protocol_errors(env: AdminEnv) -> None:
    bad = b"name: Broken\ntask: racing\nconditions: [none, nonsense]\nphases: []\n"
    r = env.post("eve", "/api/admin/studies", files={"protocol": ("broken.yaml", bad)})
    assert r.status_code == 422
    errors = "\n".join(r.json()["errors"])
    assert "broken.yaml" in errors and "texts" in errors  # names file, field and problem
    r = env.post("eve", "/api/admin/studies", files={"protocol": ("b.yaml", b"\xff\xfe")})
    assert r.status_code == 422 and "UTF-8" in r.json()["errors"][0]
    # The form shows the same errors in the page.
    r = env.client("eve").post(
        "/admin/studies",
        data={"csrf_token": env.csrf["eve"]},
        files={"protocol": ("broken.yaml", bad)},
    )
    assert r.status_code == 422 and 'id="protocol-errors"' in r.text and "texts" in r.text
    assert len(rows(env, "select id from studies")) == 1

    text = PROTOCOL_YAML.encode()
    r = env.post(
        "eve",
        "/api/admin/studies",
        files={"protocol": ("short.yaml", text)},
        data={"name": "Second"},
    )
    assert r.status_code == 201
    sid = r.json()["id"]
    st = env.client("ana").get(f"/api/admin/studies/{sid}").json()
    assert st["protocol_yaml"] == text.decode() and st["name"] == "Second"
    r = env.post("eve", f"/api/admin/studies/{sid}/links", {"n": 4})
    assert r.status_code == 200 and len(r.json()) == 4
    assert len({link["code"] for link in r.json()}) == 4
    assert all(len(link["code"]) >= 32 for link in r.json())  # 192 random bits
    assert env.post("eve", f"/api/admin/studies/{sid}/links", {"n": 0}).status_code == 422
    assert env.post("eve", f"/api/admin/studies/{sid}/links", {"n": 501}).status_code == 422
    csv = pd.read_csv(
        io.BytesIO(env.client("eve").get(f"/api/admin/studies/{sid}/links.csv").content)
    )
    assert list(csv.columns) == ["participant_id", "code", "condition", "status", "link"]
    assert len(csv) == 4
    assert all(lk.endswith(c) for lk, c in zip(csv["link"], csv["code"], strict=True))
    # Closing recruitment: recorded, and no more links.
    r = env.post(
        "eve", f"/api/admin/studies/{sid}/status", {"status": "closed", "reason": "enough"}
    )
    assert r.json()["status"] == "closed"
    assert env.post("eve", f"/api/admin/studies/{sid}/links", {"n": 1}).status_code == 409
    ev = env.client("eve").get("/api/admin/events", params={"action": "study.closed"}).json()
    assert ev[0]["payload"]["reason"] == "enough" and ev[0]["actor"] == "experimenter:eve"


def test_an_unknown_task_option_is_refused_at_upload(env: AdminEnv) -> None:
    """Refused with the key and the allowed ones, not a TypeError when a participant starts."""
    text = PROTOCOL_YAML.replace(
        "task: racing\n", "task: racing\ntask_options: {track_csv: /etc/passwd}\n"
    ).encode()
    r = env.post("eve", "/api/admin/studies", files={"protocol": ("opts.yaml", text)})
    assert r.status_code == 422
    errors = "\n".join(r.json()["errors"])
    assert "opts.yaml: task_options: unknown key 'track_csv'" in errors
    assert "(allowed: track)" in errors and "/etc/passwd" not in errors
    assert len(rows(env, "select id from studies")) == 1  # the fixture's study only


def test_interventions_need_a_reason_and_are_audited(env: AdminEnv) -> None:
    (p1, _), (p2, _), _ = env.participants
    assert (
        env.post("eve", f"/api/admin/participants/{p1}/exclude", {"reason": " "}).status_code == 422
    )
    assert env.post("eve", f"/api/admin/participants/{p1}/exclude", {}).status_code == 422
    # Condition: allowed before practice, refused after.
    r = env.post(
        "eve", f"/api/admin/participants/{p1}/condition", {"reason": "r", "condition": "fast"}
    )
    assert r.status_code == 422 and "none, psn" in r.json()["detail"]
    assert (
        env.post(
            "eve",
            f"/api/admin/participants/{p1}/condition",
            {"reason": "typo at intake", "condition": "none"},
        ).status_code
        == 200
    )
    tid = to_trial(env, p1)
    assert (
        env.post("eve", f"/api/admin/participants/{p1}/pause", {"reason": "r"}).status_code == 409
    )  # the trial row exists but no runner is live
    r = env.post("eve", f"/api/admin/participants/{p1}/abort", {"reason": "bad start"})
    assert r.status_code == 200 and r.json()["aborted"] is True
    assert rows(env, "select status, end_reason from trials where id = :i", i=tid)[0] == (
        "interrupted",
        "aborted",
    )
    assert (
        env.post("eve", f"/api/admin/participants/{p1}/abort", {"reason": "again"}).status_code
        == 409
    )
    with db.session_scope(env.url) as s:  # the redo is attempt 2 of the same trial
        t2 = engine.start_trial(s, engine.context(s, s.get(Participant, p1)))
        assert (t2.seq, t2.attempt) == (0, 2)
        engine.finish_trial(s, t2.id, "completed", "time_limit", {"collisions": 0})
        t3 = engine.start_trial(s, engine.context(s, s.get(Participant, p1)))
        assert t3.phase == "practice"
        t2_id = t2.id
    r = env.post(
        "eve", f"/api/admin/participants/{p1}/condition", {"reason": "late", "condition": "none"}
    )
    assert r.status_code == 409 and "practice has started" in r.json()["detail"]
    assert (
        env.post("eve", f"/api/admin/trials/{t2_id}/exclude", {"reason": "noise"}).status_code
        == 200
    )
    assert (
        env.post("eli", f"/api/admin/trials/{t2_id}/exclude", {"reason": "again"}).status_code
        == 409
    )
    assert (
        env.post(
            "eve", f"/api/admin/participants/{p2}/exclude", {"reason": "no consent"}
        ).status_code
        == 200
    )
    assert rows(
        env, "select excluded, exclusion_reason, status from participants where id=:i", i=p2
    )[0] == (True, "no consent", "excluded")
    events = env.client("ana").get("/api/admin/events", params={"action": "intervention."}).json()
    got = [(e["action"], e["payload"]["reason"], e["actor"]) for e in reversed(events)]
    assert got == [
        ("intervention.change_condition", "typo at intake", "experimenter:eve"),
        ("intervention.abort", "bad start", "experimenter:eve"),
        ("intervention.exclude_trial", "noise", "experimenter:eve"),
        ("intervention.exclude_participant", "no consent", "experimenter:eve"),
    ]
    # The table shows the per-trial results.
    table = env.client("ana").get(f"/api/admin/studies/{env.study_id}/participants").json()
    mine = next(r for r in table if r["id"] == p1)
    assert [(t["attempt"], t["status"]) for t in mine["trials"]] == [
        (1, "interrupted"),
        (2, "completed"),
        (1, "running"),
    ]
    assert mine["trials"][1]["metrics"] == {"collisions": 0} and mine["trials"][1]["excluded"]


def test_delete_one_participants_data(env: AdminEnv) -> None:
    (p1, code1), (p2, _), _ = env.participants
    t1 = to_trial(env, p1)
    with db.session_scope(env.url) as s:
        engine.finish_trial(s, t1, "completed", "time_limit", {})
    with sa.create_engine(env.url).begin() as c:
        c.execute(
            sa.text(
                "insert into samples (trial_id, tick, t, x, y, z, yaw, pitch, roll, vx,"
                " vy, vz, yaw_rate, steer_raw, throttle_raw, brake_raw, steer, "
                "throttle, brake, alpha, collision) values "
                + ", ".join(
                    f"({t1}, {k}, {k / 60}, 0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,false)"
                    for k in range(1, 61)
                )
            )
        )
    r = env.post("eve", f"/api/admin/participants/{p1}/delete", {"reason": "r", "confirm": "x"})
    assert r.status_code == 422 and rows(env, "select count(*) from samples")[0][0] == 60
    r = env.post(
        "eve",
        f"/api/admin/participants/{p1}/delete",
        {"reason": "withdrew consent by email", "confirm": code1},
    )
    assert r.status_code == 200 and r.json()["samples"] == 60 and r.json()["trials"] == 1
    assert rows(env, "select count(*) from samples")[0][0] == 0
    assert rows(env, "select count(*) from trials")[0][0] == 0
    assert [r.id for r in rows(env, "select id from participants order by id")] == [
        p2,
        env.participants[2][0],
    ]
    assert not rows(env, "select id from events where participant_id = :i", i=p1)
    ev = env.client("ana").get("/api/admin/events", params={"action": "participant.deleted"}).json()
    assert {k: ev[0]["payload"][k] for k in ("participant_id", "reason", "trials", "samples")} == {
        "participant_id": p1,
        "reason": "withdrew consent by email",
        "trials": 1,
        "samples": 60,
    }
    assert ev[0]["payload"]["condition"] in ("none", "psn")  # the arm, for the flow counts
    assert env.client("ana").get(f"/api/admin/participants/{p1}").status_code == 404


def test_exports_read_back_with_pandas(env: AdminEnv) -> None:
    (p1, _), _, _ = env.participants
    t1 = to_trial(env, p1)
    with db.session_scope(env.url) as s:
        engine.finish_trial(s, t1, "completed", "time_limit", {"collisions": 2})
    ana = env.client("ana")
    sid = env.study_id
    trials = pd.read_csv(io.BytesIO(ana.get(f"/api/admin/studies/{sid}/export/trials.csv").content))
    assert list(trials["trial_id"]) == [t1] and list(trials["collisions"]) == [2]
    parts = pd.read_csv(
        io.BytesIO(ana.get(f"/api/admin/studies/{sid}/export/participants.csv").content)
    )
    assert len(parts) == 3
    assert ana.get(f"/api/admin/studies/{sid}/export/secrets.csv").status_code == 404
    for fmt, reader in (("parquet", pd.read_parquet), ("csv", pd.read_csv)):
        r = ana.get(f"/api/admin/studies/{sid}/export.zip", params={"format": fmt})
        assert r.status_code == 200
        with zipfile.ZipFile(io.BytesIO(r.content)) as z:
            assert f"participants_wide.{fmt}" in z.namelist() and "manifest.json" in z.namelist()
            wide = reader(io.BytesIO(z.read(f"participants_wide.{fmt}")))
            assert len(wide) == 3
    assert (
        ana.get(f"/api/admin/studies/{sid}/export.zip", params={"format": "xls"}).status_code == 422
    )
    assert ana.get("/api/admin/events", params={"action": "study.exported"}).json()


def test_two_experimenters_at_once_one_wins(env_any: AdminEnv) -> None:
    env = env_any
    (p1, _), (p2, _), _ = env.participants
    env.client("eve"), env.client("eli")
    barrier = threading.Barrier(2)
    results: dict[str, int] = {}

    def act(user: str, path: str, body: dict) -> None:
        barrier.wait()
        results[user] = env.post(user, path, body).status_code

    for path, body in (
        (f"/api/admin/participants/{p1}/exclude", {"reason": "dup"}),
        (f"/api/admin/participants/{p2}/condition", {"reason": "dup", "condition": "none"}),
    ):
        ts = [threading.Thread(target=act, args=(u, path, body)) for u in ("eve", "eli")]
        [t.start() for t in ts]
        [t.join(30) for t in ts]
        if path.endswith("exclude"):
            assert sorted(results.values()) == [200, 409], results
    n = rows(env, "select count(*) from events where action = 'intervention.exclude_participant'")
    assert n[0][0] == 1
    # Two aborts of one trial: one aborts it, the other finds nothing running.
    tid = to_trial(env, env.participants[2][0])
    pid3 = env.participants[2][0]
    ts = [
        threading.Thread(
            target=act, args=(u, f"/api/admin/participants/{pid3}/abort", {"reason": u})
        )
        for u in ("eve", "eli")
    ]
    [t.start() for t in ts]
    [t.join(30) for t in ts]
    assert sorted(results.values()) == [200, 409], results
    aborts = rows(env, "select payload from events where action = 'intervention.abort'")
    assert len(aborts) == 1
    ends = rows(
        env,
        "select action from events where trial_id = :i and action like 'trial.%'"
        " and action != 'trial.started'",
        i=tid,
    )
    assert [e.action for e in ends] == ["trial.interrupted"]


def test_a_trial_ending_while_an_experimenter_aborts_it(env_any: AdminEnv) -> None:
    """The participant's end and the experimenter's abort race: exactly one end is recorded,
    and the abort's audit entry says whether it won."""
    env = env_any
    pids = [p for p, _ in env.participants]
    env.client("eve")
    outcomes = []
    for pid in pids:
        tid = to_trial(env, pid)
        barrier = threading.Barrier(2)
        res: dict[str, object] = {}

        def finish(tid: int = tid, barrier: threading.Barrier = barrier, res: dict = res) -> None:
            barrier.wait()
            with db.session_scope(env.url) as s:
                res["finished"] = engine.finish_trial(s, tid, "completed", "finished", {})

        def abort(pid: int = pid, barrier: threading.Barrier = barrier, res: dict = res) -> None:
            barrier.wait()
            res["abort"] = env.post(
                "eve", f"/api/admin/participants/{pid}/abort", {"reason": "race"}
            )

        ts = [threading.Thread(target=finish), threading.Thread(target=abort)]
        [t.start() for t in ts]
        [t.join(30) for t in ts]
        with db.session_scope(env.url) as s:
            t = s.get(Trial, tid)
            status = t.status
        ends = rows(
            env,
            "select action, actor from events where trial_id = :i and action in "
            "('trial.completed', 'trial.interrupted')",
            i=tid,
        )
        assert len(ends) == 1  # one end, never two, never half
        r = res["abort"]
        audit = rows(
            env,
            "select payload from events where trial_id = :i and action = 'intervention.abort'",
            i=tid,
        )
        if status == "completed":
            assert res["finished"] is True and ends[0].action == "trial.completed"
            # Too late: refused (nothing running) or recorded as lost.
            assert r.status_code == 409 or r.json()["aborted"] is False
        else:
            assert res["finished"] is False and ends[0].action == "trial.interrupted"
            assert r.status_code == 200 and r.json()["aborted"] is True
            assert ends[0].actor == "experimenter:eve"
        for (payload,) in audit:
            import json

            p = payload if isinstance(payload, dict) else json.loads(payload)
            assert p["won"] == (status == "interrupted")
        outcomes.append(status)
    assert set(outcomes) <= {"completed", "interrupted"}


def test_hostile_input_is_refused_with_a_4xx_never_a_5xx(env_any: AdminEnv) -> None:
    env = env_any
    (pid, code), (pid2, _), _ = env.participants
    sid = env.study_id
    eve = env.client("eve")
    huge = 2**63 + 5
    tries = [
        ("POST", f"/api/admin/participants/{pid}/exclude", {"reason": "\x00\x01"}),
        ("POST", f"/api/admin/participants/{pid}/condition", {"reason": "x", "condition": "\x00"}),
        ("POST", f"/api/admin/participants/{pid}/delete", {"reason": "x", "confirm": "\x00" * 5}),
        ("POST", f"/api/admin/participants/{huge}/pause", {"reason": "x"}),
        ("POST", f"/api/admin/participants/{2**31}/abort", {"reason": "x"}),
        ("POST", f"/api/admin/studies/{sid}/links", {"n": 1e300}),
        ("POST", f"/api/admin/studies/{sid}/links", {"n": "NaN"}),
        ("POST", f"/api/admin/studies/{sid}/status", {"status": "open; drop table studies"}),
        ("POST", "/api/admin/replays/" + "x" * 5000, {"action": "seek", "value": 1e308}),
        ("POST", "/api/admin/trials/1/exclude", ["not", "an", "object"]),
        ("GET", f"/api/admin/events?study_id={huge}", None),
        ("GET", "/api/admin/events?action=%00intervention&actor=%00", None),
        ("GET", f"/api/admin/studies/{sid}/export/..%2F..%2Fetc%2Fpasswd.csv", None),
        ("GET", "/api/admin/studies/999999/export.zip", None),
        ("GET", "/api/admin/studies/999999/export/samples.csv", None),
        ("GET", f"/admin/audit?study_id={huge}&participant_id=-1&action=%00", None),
        ("GET", f"/admin/participants/{huge}", None),
    ]
    for method, path, body in tries:
        r = eve.request(method, path, json=body, headers={"X-CSRF-Token": env.csrf["eve"]})
        assert r.status_code < 500, (method, path, r.status_code, r.text[:200])
        assert r.status_code >= 400 or method == "GET", (method, path, r.status_code)
    # A reason with a NUL byte is stored without it (PostgreSQL text cannot hold NUL).
    r = env.post("eve", f"/api/admin/participants/{pid2}/exclude", {"reason": "ill\x00ness"})
    assert r.status_code == 200
    assert (
        rows(env, "select exclusion_reason from participants where id = :i", i=pid2)[0][0]
        == "illness"
    )
    r = env.anon.post("/api/admin/login", json={"username": "eve\x00", "password": "x"})
    assert r.status_code == 401
    r = env.post("eve", "/api/admin/studies", files={"protocol": ("p.yaml", b"name: \x00")})
    assert r.status_code == 422 and "YAML" in r.json()["errors"][0]
    assert env.anon.get(f"/api/p/{code}").status_code == 200  # the server is still fine


def test_a_study_with_a_running_trial_exports_it_as_running(env_any: AdminEnv) -> None:
    """During a study: one participant's trial has ended, another's still runs (its metrics
    not yet written); every export answers and lists the running one as running."""
    env = env_any
    (p1, _), (p2, _), _ = env.participants
    t1 = to_trial(env, p1)
    with db.session_scope(env.url) as s:
        engine.finish_trial(s, t1, "completed", "time_limit", {"collisions": 2})
    t2 = to_trial(env, p2)
    ana, sid = env.client("ana"), env.study_id
    r = ana.get(f"/api/admin/studies/{sid}/export/trials.csv")
    assert r.status_code == 200
    trials = pd.read_csv(io.BytesIO(r.content)).set_index("trial_id")
    assert trials.loc[t2, "status"] == "running" and pd.isna(trials.loc[t2, "collisions"])
    assert trials.loc[t1, "status"] == "completed" and trials.loc[t1, "collisions"] == 2
    for table in ("participants_wide", "participants"):
        assert ana.get(f"/api/admin/studies/{sid}/export/{table}.csv").status_code == 200
    for fmt in ("parquet", "csv"):
        r = ana.get(f"/api/admin/studies/{sid}/export.zip", params={"format": fmt})
        assert r.status_code == 200
