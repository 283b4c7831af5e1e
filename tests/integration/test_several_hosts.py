"""Several app hosts sharing one PostgreSQL: a host's restart cuts only its own trials; a host
that dies is found by its expired lease and its participant resumes on another host; nginx
with the shipped configuration routes each participant to one host and falls through when it
is down."""

from __future__ import annotations

import asyncio
import datetime as dt
import socket
import threading
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa
import websockets

from server.bench.nginx import Nginx
from server.security import hash_password
from server.storage import db, repo
from server.storage.models import AppHost, Participant, Study, Trial, utcnow
from server.study import engine, hosts
from server.study.hosts import route_key
from server.study.protocol import load_protocol
from server.testing.harness import LiveServer
from tests.support.scripted import Scripted
from tests.support.waiting import wait_until

PROTOCOL = "tests/data/two_hosts.yaml"  # one 30 s trial
PASSWORD = "a long test password"


def _hosts(url: str, tmp_path: Path, n: int, **env: str) -> list[LiveServer]:
    return [
        LiveServer(url, tmp_path / f"host{i}.log", {"PSNLAB_VIEWS": "false", **env})
        for i in range(n)
    ]


def _trials(eng: sa.Engine, code: str) -> list[sa.Row]:
    with eng.connect() as c:
        return c.execute(
            sa.text(
                "select t.id, t.status, t.end_reason, t.host, t.metrics from trials t "
                "join participants p on p.id = t.participant_id where p.code = :c order by t.id"
            ),
            {"c": code},
        ).all()


def _samples(eng: sa.Engine, trial_id: int) -> int:
    with eng.connect() as c:
        return c.execute(
            sa.text("select count(*) from samples where trial_id = :i"), {"i": trial_id}
        ).scalar()


def _drive_in_thread(p: Scripted, seconds: float) -> threading.Thread:
    """Drive until the trial ends, or until the host's socket closes (a killed host)."""

    def drive() -> None:
        try:
            asyncio.run(p.drive(seconds, until_end=True))
        except websockets.ConnectionClosed:
            pass

    th = threading.Thread(target=drive, daemon=True)
    th.start()
    return th


def test_restarting_one_host_leaves_the_other_hosts_trial_running(
    pg_url: str, tmp_path: Path
) -> None:
    a, b = _hosts(pg_url, tmp_path, 2)
    code_a, code_b = a.create_study(PROTOCOL, 2)
    a.start(), b.start()
    eng = sa.create_engine(pg_url)
    try:
        pa, pb = Scripted(a.base, code_a), Scripted(b.base, code_b)
        pa.to_first_trial(), pb.to_first_trial()
        drive_a = _drive_in_thread(pa, 60)
        drive_b = _drive_in_thread(pb, 60)
        # Both trials run and have stored ticks; then host B is killed and started again.
        wait_until(
            lambda: (
                len(_trials(eng, code_a)) == 1
                and len(_trials(eng, code_b)) == 1
                and _samples(eng, _trials(eng, code_a)[0].id) > 60
                and _samples(eng, _trials(eng, code_b)[0].id) > 60
            ),
            60,
        )
        b.kill()
        b.start()  # its start-up sweep runs before it answers /health
        drive_b.join(30)
        (ta,), (tb,) = _trials(eng, code_a), _trials(eng, code_b)
        assert (tb.status, tb.end_reason, tb.host) == (
            "interrupted",
            "server_restart",
            f"{_hostname()}:{b.port}",
        )
        assert ta.status == "running" and ta.host == f"{_hostname()}:{a.port}"
        drive_a.join(60)
        (ta,) = _trials(eng, code_a)
        assert (ta.status, ta.end_reason) == ("completed", "time_limit")
        assert _samples(eng, ta.id) == ta.metrics["ticks"]  # not one tick cut
    finally:
        a.stop(), b.stop()


def test_a_dead_hosts_participant_resumes_on_another_host(pg_url: str, tmp_path: Path) -> None:
    a, b = _hosts(pg_url, tmp_path, 2, PSNLAB_HOST_LEASE_S="2")
    (code,) = a.create_study(PROTOCOL, 1)
    a.start(), b.start()
    eng = sa.create_engine(pg_url)
    try:
        pa = Scripted(a.base, code)
        pa.to_first_trial()
        _drive_in_thread(pa, 60)
        wait_until(
            lambda: len(_trials(eng, code)) == 1 and _samples(eng, _trials(eng, code)[0].id) > 60,
            60,
        )
        a.kill()
        # Host B refuses to start the trial while A's lease holds (it might only be slow),
        # then takes A's trial for lost and starts the next attempt.
        pb = Scripted(b.base, code)
        first = pb.http.post(f"/api/p/{code}/trial", json={})
        answers = [first.status_code]
        if first.status_code == 503:
            assert first.json()["busy"] and "another server" in first.json()["detail"]
        wait_until(lambda: _trials(eng, code)[0].status == "interrupted", 30)
        lost = _trials(eng, code)[0]
        assert (lost.end_reason, lost.host) == ("host_lost", f"{_hostname()}:{a.port}")
        flushed = _samples(eng, lost.id)
        assert flushed > 60
        asyncio.run(pb.drive(60, until_end=True, start=answers[0] != 200))
        rows = _trials(eng, code)
        assert [(r.status, r.host) for r in rows] == [
            ("interrupted", f"{_hostname()}:{a.port}"),
            ("completed", f"{_hostname()}:{b.port}"),
        ]
        assert _samples(eng, lost.id) == flushed  # the flushed samples of the lost trial stay
        assert pb.state()["step"] == "debrief"
    finally:
        a.stop(), b.stop()


def test_nginx_routes_each_participant_to_one_host_and_falls_through(
    pg_url: str, tmp_path: Path
) -> None:
    hosts = _hosts(pg_url, tmp_path, 2)
    codes = hosts[0].create_study(PROTOCOL, 12)
    for h in hosts:
        h.start()
    names = {f"{_hostname()}:{h.port}": h for h in hosts}
    try:
        with (
            Nginx([f"127.0.0.1:{h.port}" for h in hosts]) as proxy,
            httpx.Client(base_url=proxy.base, timeout=10) as http,
        ):

            def host_of(path: str, **kw: object) -> str:
                r = http.get(path, **kw)
                assert r.status_code in (200, 404), (path, r.status_code, r.text[:200])
                return r.headers["x-psnlab-host"]

            home: dict[str, str] = {}
            for code in codes:
                seen = {
                    host_of(f"/p/{code}"),
                    host_of(f"/api/p/{code}"),
                    host_of(f"/api/p/{code}"),
                    host_of(f"/p/{code}"),
                }
                assert len(seen) == 1, (code, seen)  # sticky
                home[code] = seen.pop()
                # a view token and the dashboard's `route` reach the same host
                assert host_of(f"/view/{route_key(code)}.not-a-token/") == home[code]
                assert host_of("/health", params={"route": route_key(code)}) == home[code]
            assert set(home.values()) == set(names)  # 12 participants spread over both
            # The admin pages go anywhere (they are the database's).
            assert {host_of("/health") for _ in range(20)} == set(names)
            # One host stops: its participants are served by the other; the rest stay.
            down = next(iter(names))
            names[down].kill()
            for code in codes:
                assert host_of(f"/api/p/{code}") == (
                    home[code] if home[code] != down else next(n for n in names if n != down)
                )
    finally:
        for h in hosts:
            h.stop()


def test_the_dashboard_reaches_a_participant_on_any_host_through_nginx(
    pg_url: str, tmp_path: Path
) -> None:
    hosts_ = _hosts(pg_url, tmp_path, 2)
    codes = hosts_[0].create_study(PROTOCOL, 8)
    with db.session_scope(pg_url) as s:
        repo.create_experimenter(s, "lead", hash_password(PASSWORD), "admin")
        repo.log_event(s, "experimenter:lead", "account.password_changed")
        pids = {c: repo.participant_by_code(s, c).id for c in codes}
        sid = repo.participant_by_code(s, codes[0]).study_id
    for h in hosts_:
        h.start()
    try:
        with (
            Nginx([f"127.0.0.1:{h.port}" for h in hosts_]) as proxy,
            httpx.Client(base_url=proxy.base, timeout=10) as http,
        ):
            homes = {c: http.get(f"/api/p/{c}").headers["x-psnlab-host"] for c in codes}
            code = codes[0]
            p = Scripted(proxy.base, code)  # its socket goes through nginx too
            p.to_first_trial()
            driving = _drive_in_thread(p, 60)
            wait_until(lambda: p.last_status.get("phase") == "driving", 30, "driving")
            r = http.post("/api/admin/login", json={"username": "lead", "password": PASSWORD})
            csrf = r.raise_for_status().json()["csrf_token"]
            route = {"route": route_key(code)}
            for _ in range(10):  # the table, from whichever host answers, knows where it runs
                rows = http.get(f"/api/admin/studies/{sid}/participants").json()
                (row,) = [x for x in rows if x["id"] == pids[code]]
                assert row["live"]["running"] and row["live"]["host"] == homes[code]
                assert row["host"] == homes[code]
                live = http.get(f"/api/admin/participants/{pids[code]}/live", params=route)
                assert live.json()["running"], live.json()  # the monitor, on its host
            r = http.post(
                f"/api/admin/participants/{pids[code]}/pause",
                params=route,
                json={"reason": "check"},
                headers={"X-CSRF-Token": csrf},
            )
            assert r.status_code == 200, r.text
            wait_until(lambda: p.last_status.get("phase") == "paused", 10, "paused")
            r = http.post(
                f"/api/admin/participants/{pids[code]}/abort",
                params=route,
                json={"reason": "done"},
                headers={"X-CSRF-Token": csrf},
            )
            assert r.status_code == 200 and r.json()["aborted"], r.text
            driving.join(30)
            (t,) = _trials(sa.create_engine(pg_url), code)
            assert (t.status, t.end_reason, t.host) == ("interrupted", "aborted", homes[code])
            r = http.post(
                f"/api/admin/trials/{t.id}/replay", params=route, headers={"X-CSRF-Token": csrf}
            )
            assert r.status_code == 200, r.text
            token = r.json()["token"]
            for _ in range(10):  # the replay lives on the host that opened it: its token
                assert http.get(f"/api/admin/replays/{token}").status_code == 200  # routes
                assert http.get(f"/admin/replay-view/{token}/").status_code == 200  # there
    finally:
        for h in hosts_:
            h.stop()


def _hostname() -> str:
    return socket.gethostname()


def _running_trial(url: str, host: str) -> int:
    with db.session_scope(url) as s:
        proto, text = load_protocol(PROTOCOL)
        study = repo.create_study(s, proto, text)
        (p,) = repo.create_participants(s, study, 1)
        for step in ("consent", "instructions", "controls"):
            engine.complete_step(
                s, engine.context(s, p), step, {"agree": True} if step == "consent" else {}
            )
        return engine.start_trial(s, engine.context(s, p), host).id


def test_start_up_sweep_and_reaping_by_lease(pg_url: str) -> None:
    """Without servers: host "b" sweeping at its start leaves host "a"'s trial running; b
    interrupts it as lost only once a's lease has expired."""
    tid = _running_trial(pg_url, "a")
    with db.session_scope(pg_url) as s:
        s.add(AppHost(name="a", lease_until=utcnow() + dt.timedelta(seconds=30)))
    with db.session_scope(pg_url) as s:
        assert hosts.sweep_own(s, "b") == 0
        assert hosts.reap_orphans(s, "b") == 0
        assert s.get(Trial, tid).status == "running"
        with pytest.raises(hosts.RunningElsewhere):
            hosts.claim(s, s.get(Trial, tid).participant_id, "b", 15)
    with db.session_scope(pg_url) as s:
        s.get(AppHost, "a").lease_until = utcnow() - dt.timedelta(seconds=1)
    with db.session_scope(pg_url) as s:
        assert hosts.reap_orphans(s, "b") == 1
        t = s.get(Trial, tid)
        assert (t.status, t.end_reason) == ("interrupted", hosts.HOST_LOST)
        assert s.get(AppHost, "a") is None  # a dead host is forgotten
    with db.session_scope(pg_url) as s:
        assert hosts.sweep_own(s, "a") == 0  # nothing left to sweep


def test_hosts_adding_participants_at_once_take_distinct_positions(pg_url: str) -> None:
    """Two hosts (here two threads) add participants to one study at once: the second waits
    on the first's uncommitted positions, finds them taken once they commit, and takes the
    next ones — each position of the assignment belongs to one participant."""
    with db.session_scope(pg_url) as s:
        proto, text = load_protocol(PROTOCOL)
        sid = repo.create_study(s, proto, text).id
    first_flushed, results = threading.Event(), {}

    def host(name: str, hold: threading.Event | None) -> None:
        with db.session_scope(pg_url) as s:
            made = repo.create_participants(s, s.get(Study, sid), 3)
            results[name] = [p.assignment_index for p in made]
            if hold is not None:
                first_flushed.set()
                hold.wait(30)

    release = threading.Event()
    a = threading.Thread(target=host, args=("a", release))
    a.start()
    assert first_flushed.wait(30)
    b = threading.Thread(target=host, args=("b", None))
    b.start()
    eng = sa.create_engine(pg_url)

    def b_waits() -> bool:  # a new transaction each time: activity is a snapshot per one
        with eng.connect() as c:
            return (
                c.execute(
                    sa.text(
                        "select count(*) from pg_stat_activity where wait_event_type = 'Lock' "
                        "and datname = current_database()"
                    )
                ).scalar()
                >= 1
            )

    wait_until(b_waits, 30, "b waits on a's uncommitted positions")  # an observed state
    release.set()
    a.join(30), b.join(30)
    assert results["a"] == [0, 1, 2] and results["b"] == [3, 4, 5]
    with db.session_scope(pg_url) as s:
        assert sorted(
            s.scalars(sa.select(Participant.assignment_index).where(Participant.study_id == sid))
        ) == list(range(6))
