"""`psnlab bench day`: a simulated study day through one server, with faults on the way.

One `psnlab serve` on a real PostgreSQL; PARTICIPANTS bot participants (server/learners/bot.py,
the same HTTP and WebSocket path as a browser) arrive ARRIVAL_S apart and at most AT_ONCE drive
at a time, through a short racing protocol (two 10 s trials at time scale 4). On the way, each
fault started from an observed state, never from a timer:

- once a trial has been seen driving with samples stored, one participant worker process is
  killed with SIGKILL (the app must record the trial as `worker_lost`, and the participant's
  next start must run in a new worker);
- once a later trial has been seen driving with samples stored, PostgreSQL is stopped for
  OUTAGE_S and started again (held writes must land once it is back).

Reported: `participants`, `completed` (reached the debrief), `failed` (a bot that gave up),
`worker_kills_recovered` (participants with a `worker_lost` trial who then completed),
`workers_alive_at_end` (worker processes still alive once every participant is done),
`peak_rss_mb` (resident memory of the server and all its processes, sampled every 0.25 s) beside
`worker_rss_mb` (the largest single worker) and `late_tick_share` (late ticks over all ticks of
all trials, from the trials' own counts)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from server.bench import procs
from server.bench.report import emit
from server.testing.harness import LiveServer, bot_study

PARTICIPANTS = 24
AT_ONCE = 4
ARRIVAL_S = 2.0
OUTAGE_S = 5.0
TIME_SCALE = 4.0
PROTOCOL = """\
name: Study day (bench)
task: racing
conditions: [psn, blended, none]
texts: {consent: Bench consent., instructions: Bench instructions.}
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 10, countdown_s: 1, reconnect_grace_s: 20}
questionnaire: []
"""


class Day:
    def __init__(self, server: LiveServer, url: str, pg: Any) -> None:
        self.server, self.pg = server, pg
        self.eng = sa.create_engine(url, pool_pre_ping=True)
        self.peak_rss = 0.0
        self.worker_rss = 0.0
        self.done = threading.Event()
        self.killed: int | None = None
        self.outage_done = False
        self.log: list[str] = []

    def _driving_trials(self) -> list[int]:
        """Running trials with at least 2 s of samples stored."""
        try:
            with self.eng.connect() as c:
                rows = c.execute(
                    sa.text(
                        "select t.id from trials t where t.status = 'running' and "
                        "(select count(*) from samples s where s.trial_id = t.id) >= 120"
                    )
                ).all()
            return [int(r[0]) for r in rows]
        except sa.exc.SQLAlchemyError:
            return []

    def watch(self) -> None:
        """Memory sampling and the two faults, each from an observed state."""
        seen: list[int] = []
        assert self.server.proc is not None
        root = self.server.proc.pid
        while not self.done.is_set():
            tree = [root, *procs.descendants(root)]
            self.peak_rss = max(self.peak_rss, sum(procs.memory_mb(p)["rss"] for p in tree))
            workers = [p for p in tree[1:] if procs.is_worker(p)]
            self.worker_rss = max([self.worker_rss, *(procs.memory_mb(p)["rss"] for p in workers)])
            if self.killed is None or not self.outage_done:
                driving = [t for t in self._driving_trials() if t not in seen]
                if driving and self.killed is None and workers:
                    # the driving worker: busy now, and the oldest such (a worker that is
                    # starting up is busy too, importing, but younger)
                    before = {p: procs.cpu_ticks(p) for p in workers}
                    time.sleep(0.3)
                    busy = [p for p in workers if procs.cpu_ticks(p) > before[p]] or workers
                    busiest = min(busy, key=procs.start_time)
                    os.kill(busiest, signal.SIGKILL)
                    self.killed = busiest
                    seen += driving
                    self.log.append(f"killed worker {busiest} (trials running {driving})")
                elif driving and self.killed is not None and not self.outage_done:
                    self.pg.stop_server()
                    time.sleep(OUTAGE_S)
                    self.pg.start_again()
                    self.outage_done = True
                    self.log.append(f"PostgreSQL stopped for {OUTAGE_S:g} s (trials {driving})")
            time.sleep(0.25)


async def _bots(base: str, codes: list[str]) -> list[Any]:
    from server.learners.bot import run_bot

    gate = asyncio.Semaphore(AT_ONCE)

    async def one(i: int, code: str) -> Any:
        await asyncio.sleep(i * ARRIVAL_S)
        async with gate:
            try:
                return await run_bot(base, code, seed=i, time_scale=TIME_SCALE)
            except Exception as exc:  # a bot that gave up counts as failed
                return exc

    return await asyncio.gather(*(one(i, c) for i, c in enumerate(codes)))


def main(json_out: bool = False, participants: int = PARTICIPANTS) -> dict[str, Any]:
    from server.testing.tempserver import TempPostgres

    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, TempPostgres() as pg:
        url = pg.create_database("day")
        proto = Path(tmp) / "day.yaml"
        proto.write_text(PROTOCOL)
        codes = bot_study(url, proto, participants, "Study day (bench)")
        # no 3D views: bots do not watch (as `psnlab simulate`)
        server = LiveServer(url, Path(tmp) / "server.log", {"PSNLAB_VIEWS": "false"})
        server.start()
        day = Day(server, url, pg)
        watcher = threading.Thread(target=day.watch, daemon=True)
        watcher.start()
        try:
            results = asyncio.run(_bots(server.base, codes))
            # workers end after a participant's last trial: wait for them (bounded)
            assert server.proc is not None
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                alive = procs.workers(server.proc.pid)
                if not alive:
                    break
                time.sleep(0.5)
        finally:
            day.done.set()
            watcher.join(10)
            with day.eng.connect() as c:
                trials = c.execute(
                    sa.text(
                        "select t.participant_id, t.end_reason, t.metrics, p.current_step, "
                        "(select count(*) from samples s where s.trial_id = t.id) "
                        "from trials t join participants p on p.id = t.participant_id"
                    )
                ).all()
                ids: dict[str, int] = dict(
                    c.execute(sa.text("select code, id from participants")).all()
                )
            day.eng.dispose()
            log_tail = (Path(tmp) / "server.log").read_text()[-2000:]
            server.stop()
    failed = [r for r in results if isinstance(r, Exception)]
    # a bot returns only once it has reached the debrief
    finished = {
        int(ids[c]) for c, r in zip(codes, results, strict=True) if not isinstance(r, Exception)
    }
    completed = len(finished)
    lost = {int(pid) for pid, reason, *_ in trials if reason == "worker_lost"}
    metrics = [json.loads(m) if isinstance(m, str) else (m or {}) for m in (t[2] for t in trials)]
    late = sum(int(m.get("late_ticks") or 0) for m in metrics)
    ticks = sum(int(t[4]) for t in trials)
    summary = {
        "participants": participants,
        "completed": completed,
        "failed": len(failed),
        "worker_kills": int(day.killed is not None),
        "worker_lost_trials": sum(1 for t in trials if t[1] == "worker_lost"),
        "worker_kills_recovered": len(lost & finished),
        "postgres_restarts": int(day.outage_done),
        "workers_alive_at_end": len(alive),
        "peak_rss_mb": round(day.peak_rss, 1),
        "worker_rss_mb": round(day.worker_rss, 1),
        "late_tick_share": late / ticks if ticks else float("nan"),
        "wall_s": round(time.monotonic() - t0, 1),
    }
    rows = [{"event": e} for e in day.log] + [
        {"event": f"bot failed: {str(f)[:160]}"} for f in failed[:5]
    ]
    if failed:
        rows.append({"event": "server log tail: " + log_tail[-300:].replace("\n", " | ")})
    return emit("day", rows, summary, json_out)
