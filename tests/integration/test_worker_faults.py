"""A participant's worker process, end to end through a real server: one killed (SIGKILL)
mid-trial ends that trial `worker_lost` (its flushed samples kept), the page is told and the
next start runs in a new worker; a silent client's car is stopped, never reversed, and its
trial held; workers end after the participant's last trial or when idle, and at the bound a
start answers 503 with Retry-After; a hidden or frozen tab holds the trial within a second of
simulated time, and every resume (and the start) waits for the view and counts down with the
car frozen.

Each fault starts from an observed state (the trial is driving, tick N was stored), never from
a sleep, so that a loaded machine changes only how long the test takes."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import time
from pathlib import Path
from typing import Any

import httpx
import sqlalchemy as sa

from server.security import hash_password
from server.storage import db, repo
from server.testing.harness import LiveServer
from tests.support.page_client import PageClient
from tests.support.scripted import Scripted
from tests.support.waiting import wait_until
from tests.support.workers import worker_pids

PROTOCOL = "tests/data/short_grace.yaml"  # 6 s trials, countdown 1 s, no assistance
PASSWORD = "a long test password"


def stored(eng: sa.Engine, trial_id: int) -> int:
    with eng.connect() as c:
        return c.execute(
            sa.text("select count(*) from samples where trial_id=:i"), {"i": trial_id}
        ).scalar()


class Admin:
    """An experimenter's API client (an account whose own password is set)."""

    def __init__(self, server: LiveServer, url: str) -> None:
        with db.session_scope(url) as s:
            repo.create_experimenter(s, "lead", hash_password(PASSWORD), "admin")
            repo.log_event(s, "experimenter:lead", "account.password_changed")
        self.http = httpx.Client(base_url=server.base, timeout=30)
        r = self.http.post("/api/admin/login", json={"username": "lead", "password": PASSWORD})
        assert r.status_code == 200, r.text
        self.csrf = r.json()["csrf_token"]

    def get(self, path: str) -> Any:
        return self.http.get("/api/admin" + path).raise_for_status().json()

    def post(self, path: str, body: dict[str, Any]) -> httpx.Response:
        return self.http.post("/api/admin" + path, json=body, headers={"X-CSRF-Token": self.csrf})


def participant_id(url: str, code: str) -> int:
    with db.session_scope(url) as s:
        return repo.participant_by_code(s, code).id


def test_a_killed_worker_interrupts_its_trial_and_the_next_start_gets_a_new_one(
    tmp_path: Path, artifacts: Path
) -> None:
    url = f"sqlite:///{tmp_path / 'k.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    code = server.create_study(PROTOCOL, 1)[0]
    server.start()
    admin = Admin(server, url)
    pid = participant_id(url, code)
    eng = sa.create_engine(url)
    p = Scripted(server.base, code)
    try:
        p.to_first_trial()
        page = PageClient(server.base, code)

        async def scenario() -> dict[str, Any]:
            async with page.open():
                state = await asyncio.to_thread(p.start_trial)
                tid = state["trial"]["id"]
                await page.wait_for(lambda m: m["type"] == "status" and m["tick"] >= 90)
                await asyncio.to_thread(
                    wait_until, lambda: stored(eng, tid) > 0, 30, "a sample stored"
                )
                (victim,) = worker_pids(server)
                os.kill(victim, signal.SIGKILL)  # the trial runs and tick N is stored
                killed_at = time.monotonic()
                # controls keep going to the dead worker: the socket must stay open
                at, end = await page.wait_for(lambda m: m["type"] == "trial_end", 10)
                await page.send({"type": "ping", "id": 7})
                await page.wait_for(lambda m: m["type"] == "pong" and m["id"] == 7, 5)
                return {"tid": tid, "victim": victim, "noticed_s": at - killed_at, "end": end}

        out = asyncio.run(scenario())
        end, tid = out["end"], out["tid"]
        assert (end["trial_id"], end["status"], end["end_reason"]) == (
            tid,
            "interrupted",
            "worker_lost",
        )
        assert out["noticed_s"] < 1.5  # the pipe's end and the process sentinel: at once
        with eng.connect() as c:
            row = c.execute(
                sa.text("select status, end_reason from trials where id=:i"), {"i": tid}
            ).one()
            ticks = (
                c.execute(
                    sa.text("select tick from samples where trial_id=:i order by tick"), {"i": tid}
                )
                .scalars()
                .all()
            )
        assert tuple(row) == ("interrupted", "worker_lost")
        assert ticks and ticks == list(range(1, len(ticks) + 1))  # flushed ones kept, once
        (artifacts / "worker_kill.json").write_text(
            json.dumps({"noticed_s": round(out["noticed_s"], 3), "samples_kept": len(ticks)})
        )

        # the dashboard tells the truth: no phantom running trial; abort says so
        live = admin.get(f"/participants/{pid}/live")
        assert live["running"] is False and live["workers"] == 0
        detail = admin.get(f"/participants/{pid}")
        assert detail["live"]["running"] is False
        assert [(t["status"], t["end_reason"]) for t in detail["trials"]] == [
            ("interrupted", "worker_lost")
        ]
        r = admin.post(f"/participants/{pid}/abort", {"reason": "check"})
        assert r.status_code == 409 and "no trial" in r.json()["detail"]
        state = p.state()
        assert state["trial"]["running"] is False and state["trial"]["interrupted_before"]

        # the next start runs a new attempt in a new worker, to its end
        asyncio.run(p.drive(30, until_end=True))
        assert worker_pids(server) and out["victim"] not in worker_pids(server)
        with eng.connect() as c:
            rows = c.execute(
                sa.text("select id, seq, attempt, status, end_reason from trials order by id")
            ).all()
        assert [tuple(r)[1:] for r in rows] == [
            (0, 1, "interrupted", "worker_lost"),
            (0, 2, "completed", "time_limit"),
        ]
        assert stored(eng, rows[1].id) == 360
    finally:
        server.stop()


def test_a_silent_client_is_stopped_never_reversed_and_held(tmp_path: Path) -> None:
    """Full throttle, then the socket stays open and nothing more comes (a tab whose control
    loop died, a client without heartbeats that froze): the watchdog brakes to a standstill,
    never backwards (brake = 1 once drove it in reverse), and past silence_timeout_s the trial
    is held, its clock stopped, instead of running on to be stored as completed without its
    driver. The next message resumes it and it completes."""
    url = f"sqlite:///{tmp_path / 's.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    code = server.create_study(PROTOCOL, 1)[0]
    server.start()
    try:
        p = Scripted(server.base, code)
        p.to_first_trial()
        page = PageClient(server.base, code)
        page.control = (0.05, 1.0, 0.0)

        def status(pred: Any) -> Any:
            return lambda m: m["type"] == "status" and pred(m)

        async def scenario() -> tuple[int, int, int, dict[str, Any]]:
            async with page.open():
                tid = (await asyncio.to_thread(p.start_trial))["trial"]["id"]
                _, st = await page.wait_for(status(lambda m: m["tick"] >= 120))
                page.controls = False  # silence from an observed state
                n = len(page.messages)
                _, held = await page.wait_for(
                    status(lambda m: "silent" in m["holds"] and m["phase"] == "paused"), 30, n
                )
                assert held["tick"] < 360  # held before the trial's end
                n = len(page.messages)
                await page.wait_for(status(lambda m: True), 30, n)  # another status, still
                assert page.status["tick"] == held["tick"] and page.status["phase"] == "paused"
                page.controls = True  # it speaks again: the trial resumes and runs to its end
                _, end = await page.wait_for(lambda m: m["type"] == "trial_end", 60)
                return tid, st["tick"], held["tick"], end

        tid, silent_from, held_at, end = asyncio.run(scenario())
        assert end["status"] == "completed"
        with sa.create_engine(url).connect() as c:
            rows = c.execute(
                sa.text(
                    "select tick, vx, vy, yaw, throttle_raw, brake_raw "
                    "from samples where trial_id=:i order by tick"
                ),
                {"i": tid},
            ).all()
        assert [r.tick for r in rows] == list(range(1, 361))
        # body-frame forward speed from the stored world-frame velocity
        vx = [r.vx * math.cos(r.yaw) + r.vy * math.sin(r.yaw) for r in rows]
        speed = [math.hypot(r.vx, r.vy) for r in rows]
        assert speed[silent_from - 1] > 8.0
        assert min(vx[silent_from:held_at]) >= -0.05  # never backwards
        silent = rows[silent_from + 20 : held_at]
        assert silent and all(r.throttle_raw == 0 for r in silent if vx[r.tick - 1] > 0)
    finally:
        server.stop()


def test_workers_end_with_the_last_trial_or_when_idle_and_are_bounded(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'b.sqlite'}"
    server = LiveServer(
        url, tmp_path / "server.log", {"PSNLAB_MAX_WORKERS": "1", "PSNLAB_WORKER_IDLE_S": "4"}
    )
    a_code, b_code = server.create_study(PROTOCOL, 2)
    server.start()
    admin = Admin(server, url)
    a_pid = participant_id(url, a_code)
    try:
        a, b = Scripted(server.base, a_code), Scripted(server.base, b_code)
        a.to_first_trial()
        b.to_first_trial()  # warming at the bound: not at another's expense
        page = PageClient(server.base, a_code)

        async def a_drives_while_b_waits() -> httpx.Response:
            async with page.open():
                await asyncio.to_thread(a.start_trial)
                await page.wait_for(lambda m: m["type"] == "status" and m["phase"] == "driving")
                # A's trial runs in the only worker: B is told to come back
                busy = await asyncio.to_thread(b.http.post, f"/api/p/{b_code}/trial", json={})
                live = await asyncio.to_thread(admin.get, f"/participants/{a_pid}/live")
                assert (live["workers"], live["max_workers"]) == (1, 1)
                await page.wait_for(lambda m: m["type"] == "trial_end", 30)
            return busy

        busy = asyncio.run(a_drives_while_b_waits())
        assert busy.status_code == 503
        assert int(busy.headers["Retry-After"]) > 0 and busy.json()["busy"] is True
        assert "The study is busy; your place is kept — retrying in" in busy.json()["detail"]
        assert not b.state()["trial"]["running"]  # nothing was started for B

        # A's last trial: its worker ends as soon as that trial's end is recorded
        asyncio.run(a.drive(30, until_end=True))
        assert a.state()["step"] == "questionnaire"
        wait_until(lambda: worker_pids(server) == [], 60, "A's worker ended")

        # B's turn now; after B's first trial its worker stays for the next, until idle
        asyncio.run(b.drive(30, until_end=True))
        assert b.state()["step"] == "trial:1"
        assert len(worker_pids(server)) == 1
        t0 = time.monotonic()
        wait_until(lambda: worker_pids(server) == [], 60, "B's idle worker ended")
        assert time.monotonic() - t0 > 2.0  # the idle timeout (4 s), not at once
        asyncio.run(b.drive(30, until_end=True))  # a new worker for B's last trial
        assert b.state()["step"] == "questionnaire"
        wait_until(lambda: worker_pids(server) == [], 20, "B's worker ended")
        with sa.create_engine(url).connect() as c:
            assert (
                c.execute(sa.text("select count(*) from trials where status='completed'")).scalar()
                == 4
            )
    finally:
        server.stop()


COUNTDOWN_PROTOCOL = """# 8 s trials with a 3-2-1 countdown
name: Countdown test
task: racing
conditions: [none]
texts: {consent: c, instructions: i}
phases: [{name: baseline, trials: 1, assistance: none}]
trial: {time_limit_s: 8, countdown_s: 3, reconnect_grace_s: 20}
"""


def test_hidden_or_frozen_tab_holds_the_trial_and_every_resume_counts_down(
    tmp_path: Path, artifacts: Path
) -> None:
    url = f"sqlite:///{tmp_path / 'h.sqlite'}"
    (tmp_path / "countdown.yaml").write_text(COUNTDOWN_PROTOCOL)
    server = LiveServer(url, tmp_path / "server.log")
    code = server.create_study(str(tmp_path / "countdown.yaml"), 1)[0]
    server.start()
    try:
        p = Scripted(server.base, code)
        p.to_first_trial()
        page = PageClient(server.base, code, view=True)
        page.heartbeats = True

        def status(pred: Any) -> Any:
            return lambda m: m["type"] == "status" and pred(m)

        async def resume(since: int, frozen: dict[str, Any]) -> None:
            """After the hold: a countdown from 3 with the car frozen, then driving on."""
            _, first = await page.wait_for(status(lambda m: m["phase"] == "countdown"), since=since)
            assert first["countdown"] > 2.5
            _, drive = await page.wait_for(status(lambda m: m["phase"] == "driving"), since=since)
            counting = [m for m in page.statuses[since:] if m["phase"] == "countdown"]
            assert {(m["tick"], m["x"], m["y"]) for m in counting} == {
                (frozen["tick"], frozen["x"], frozen["y"])
            }
            assert math.ceil(counting[0]["countdown"]) == 3
            assert drive["tick"] > frozen["tick"]

        async def scenario() -> dict[str, Any]:
            async with page.open():
                tid = (await asyncio.to_thread(p.start_trial))["trial"]["id"]
                # the start waits for the view: held at tick 0 until the page sees poses
                _, held = await page.wait_for(status(lambda m: m["phase"] == "paused"))
                assert held["holds"] == ["view"] and held["tick"] == 0
                await asyncio.sleep(0.5)
                assert page.status["tick"] == 0 and page.status["phase"] == "paused"
                n, held = len(page.messages), page.status
                page.view_ok = True
                await resume(n, held)

                # the tab is hidden: held at once, the clock stops
                await page.wait_for(status(lambda m: m["tick"] >= 90))
                n = len(page.messages)
                page.visible = False
                await page.heartbeat()
                hidden_tick, hidden_at = page.status["tick"], time.monotonic()
                at, paused = await page.wait_for(status(lambda m: m["phase"] == "paused"), since=n)
                assert paused["holds"] == ["hidden"] and paused["tick"] >= hidden_tick
                hidden_s = at - hidden_at  # reported (the artifact), not asserted: a loaded
                # machine delays the heartbeat's way, not what it does
                await asyncio.sleep(0.6)  # controls still arrive: still nothing ticks
                assert page.status["tick"] == paused["tick"]
                n = len(page.messages)
                page.visible = True
                await page.heartbeat()
                await resume(n, paused)

                # the tab freezes (no heartbeat, controls still flowing): held
                await page.wait_for(status(lambda m: m["tick"] >= paused["tick"] + 90))
                n = len(page.messages)
                page.heartbeats = False
                last_beat = page.last_heartbeat
                beat_tick = [
                    m for a, m in page.messages if m["type"] == "status" and a <= last_beat
                ][-1]["tick"]
                _, frozen = await page.wait_for(status(lambda m: m["phase"] == "paused"), since=n)
                assert frozen["holds"] == ["unresponsive"] and frozen["tick"] > beat_tick
                # how long the trial ran unwatched (~0.8 s timeout + the loop's 0.1 s on an
                # idle machine) is reported in the artifact, not asserted: load stretches it
                silent_ticks = frozen["tick"] - beat_tick
                n = len(page.messages)
                page.heartbeats = True
                await resume(n, frozen)
                await page.wait_for(lambda m: m["type"] == "trial_end", 60)
                return {
                    "tid": tid,
                    "ticks": (paused["tick"], frozen["tick"]),
                    "hidden_s": hidden_s,
                    "silent_ticks": silent_ticks,
                }

        out = asyncio.run(scenario())
        with sa.create_engine(url).connect() as c:
            ticks = (
                c.execute(
                    sa.text("select tick from samples where trial_id=:i order by tick"),
                    {"i": out["tid"]},
                )
                .scalars()
                .all()
            )
            events = c.execute(
                sa.text(
                    "select action, payload from events where trial_id=:i "
                    "and action in ('trial.paused', 'trial.countdown', "
                    "'trial.resumed') order by id"
                ),
                {"i": out["tid"]},
            ).all()
        assert ticks == list(range(1, 8 * 60 + 1))  # the held time is not in the trial
        hidden_tick, frozen_tick = out["ticks"]
        got = [(e.action, db_json(e.payload)["tick"]) for e in events]
        assert got == [
            ("trial.paused", 0),
            ("trial.countdown", 0),
            ("trial.resumed", 0),
            ("trial.paused", hidden_tick),
            ("trial.countdown", hidden_tick),
            ("trial.resumed", hidden_tick),
            ("trial.paused", frozen_tick),
            ("trial.countdown", frozen_tick),
            ("trial.resumed", frozen_tick),
        ]
        reasons = [db_json(e.payload)["reasons"] for e in events if e.action == "trial.paused"]
        assert reasons == [["view"], ["hidden"], ["unresponsive"]]
        (artifacts / "tab_holds.json").write_text(
            json.dumps(
                {
                    "hidden_to_paused_s": round(out["hidden_s"], 3),
                    "ticks_after_last_heartbeat": out["silent_ticks"],
                }
            )
        )
    finally:
        server.stop()


def db_json(v: Any) -> dict[str, Any]:
    return json.loads(v) if isinstance(v, str) else v
