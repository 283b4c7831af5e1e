"""`psnlab bench cluster`: several app hosts behind nginx with one PostgreSQL, on this machine,
and one host killed with SIGKILL midway.

A real PostgreSQL (server/testing/tempserver.py), HOSTS app hosts (`psnlab serve`, each on its
own loopback port with its own PSNLAB_HOST_NAME, leases of LEASE_S), Debian's nginx with the
shipped configuration (deploy/nginx/, server/bench/nginx.py) in front, and PARTICIPANTS bot
participants (server/learners/bot.py, the page's HTTP and WebSocket path) driving through the
proxy, their links picked so that the proxy spreads them evenly over the hosts (asked of the
proxy; a random handful can leave a host idle). Once every bot has finished a trial and a
host has a trial driving with samples stored (an observed state, never a timer), that host's
app process is killed with SIGKILL; its participants' requests then fall through to the other
hosts, which refuse to start their trial until the dead host's lease has expired, then
interrupt it as `host_lost` and run it again.

Reported: `hosts`, `participants`, `completed` (reached the debrief), `interrupted_on_survivors`
(trials of the hosts that stayed up that were interrupted: must be 0), `resumed_after_host_loss`
(participants with a trial lost with the host who then completed), `samples_lost` (stored
samples of any trial that are gone at the end, beyond those the dead host never flushed; plus
ticks of completed trials without their sample), `proxy` (nginx's name and version),
`db_rows_per_s` (samples written per second by all hosts together, from the moment every host
had written until the kill), `lost_trials_freed_after_s` (from the kill until the other hosts
interrupted the dead host's trials: its lease, `lease_s`, plus a renewal period at most) and
`wall_s`.

With `--dask ADDRESS` the bots are tasks of that Dask cluster (server/learners/simulate.py:
`run_bots_on`, one bot a task): its workers, on whatever machines, drive through this nginx.
`bots_on` says where they drove from."""

from __future__ import annotations

import asyncio
import json
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import httpx
import sqlalchemy as sa

from server.bench import nginx
from server.bench.report import emit
from server.testing.harness import LiveServer, bot_study

HOSTS = 3
PARTICIPANTS = 6
LEASE_S = 6.0
TIME_SCALE = 2.0
PROTOCOL = """\
name: Cluster (bench)
task: racing
conditions: [none, blended]
texts: {consent: Bench consent., instructions: Bench instructions.}
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 2, assistance: condition}
trial: {time_limit_s: 12, countdown_s: 1, reconnect_grace_s: 20}
questionnaire: []
"""


class Chaos:
    """Watches the database; kills the busiest host once the observed state is reached."""

    def __init__(self, hosts: dict[str, LiveServer], url: str, n: int) -> None:
        self.hosts, self.n = hosts, n
        self.eng = sa.create_engine(url)
        self.done = threading.Event()
        self.killed: str | None = None
        self.flushed: dict[int, int] = {}  # the dead host's trials: samples once settled
        self.rate: float | None = None  # samples/s of all hosts, before the kill
        self.killed_at = 0.0
        self.resumed_s: float | None = None  # from the kill to its trials interrupted
        self.log: list[str] = []

    def _rows(self) -> Sequence[sa.Row]:
        with self.eng.connect() as c:
            return c.execute(
                sa.text(
                    "select t.id, t.host, t.status, t.participant_id, "
                    "(select count(*) from samples s where s.trial_id = t.id) as n "
                    "from trials t"
                )
            ).all()

    def watch(self) -> None:
        first: tuple[float, int] | None = None
        while not self.done.wait(0.25):
            rows = self._rows()
            total = sum(r.n for r in rows)
            wrote = {r.host for r in rows if r.n > 0}
            if first is None and len(wrote) == len(self.hosts):
                first = (time.monotonic(), total)  # every host writes from here
            finished = {r.participant_id for r in rows if r.status == "completed"}
            driving = [r for r in rows if r.status == "running" and r.n > 30]
            if self.killed is None and len(finished) == self.n and driving:
                if first is not None:
                    dt = time.monotonic() - first[0]
                    self.rate = (total - first[1]) / dt if dt > 0 else None
                busiest = max(
                    {r.host for r in driving}, key=lambda h: sum(1 for r in driving if r.host == h)
                )
                self.hosts[busiest].kill()
                self.killed = busiest
                self.log.append(
                    f"killed host {busiest} (SIGKILL) with "
                    f"{sum(1 for r in driving if r.host == busiest)} trial(s) "
                    f"driving, {total} samples stored"
                )
                self.killed_at = time.monotonic()
                self._settle(busiest)
            if (
                self.killed is not None
                and self.resumed_s is None
                and any(r.host == self.killed and r.status == "interrupted" for r in rows)
            ):
                self.resumed_s = time.monotonic() - self.killed_at  # its lease expired

    def _settle(self, host: str) -> None:
        """The dead host's workers flush what they hold as their pipe closes: wait until its
        trials' sample counts are still, and remember them."""
        stable_since, last = time.monotonic(), None
        while time.monotonic() - stable_since < 2.0:
            counts = {r.id: r.n for r in self._rows() if r.host == host}
            if counts != last:
                last, stable_since = counts, time.monotonic()
            time.sleep(0.25)
        self.flushed = last or {}


def _balanced(base: str, codes: list[str], n: int) -> list[str]:
    """`n` of the links, as evenly over the hosts as the proxy sends them (asked, not
    computed): a random handful can leave a host without participants."""
    by_host: dict[str, list[str]] = {}
    with httpx.Client(base_url=base, timeout=30) as http:
        for code in codes:
            host = http.get(f"/p/{code}").headers["x-psnlab-host"]
            by_host.setdefault(host, []).append(code)
    out: list[str] = []
    while len(out) < n and any(by_host.values()):
        for queue in by_host.values():
            if queue and len(out) < n:
                out.append(queue.pop(0))
    return out


async def _bots(base: str, codes: list[str]) -> list[Any]:
    from server.learners.bot import run_bot

    async def one(i: int, code: str) -> Any:
        await asyncio.sleep(i * 0.5)
        try:
            return await run_bot(base, code, seed=i, time_scale=TIME_SCALE)
        except Exception as exc:  # a bot that gave up counts as not completed
            return exc

    return await asyncio.gather(*(one(i, c) for i, c in enumerate(codes)))


def main(
    json_out: bool = False,
    hosts: int = HOSTS,
    participants: int = PARTICIPANTS,
    dask: str | None = None,
) -> dict[str, Any]:
    from server.testing.tempserver import TempPostgres

    if hosts < 2:
        raise ValueError("a cluster needs at least 2 hosts (one is killed)")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, TempPostgres() as pg:
        url = pg.create_database("cluster")
        proto = Path(tmp) / "cluster.yaml"
        proto.write_text(PROTOCOL)
        created = bot_study(url, proto, participants * 4, "Cluster (bench)")
        servers = [
            LiveServer(
                url,
                Path(tmp) / f"host{i}.log",
                {
                    "PSNLAB_VIEWS": "false",
                    "PSNLAB_HOST_LEASE_S": str(LEASE_S),
                    "PSNLAB_TRUSTED_PROXIES": "127.0.0.1",
                },
            )
            for i in range(hosts)
        ]
        for i, s in enumerate(servers):
            s.env["PSNLAB_HOST_NAME"] = f"app{i}"
            s.start()
        named = {f"app{i}": s for i, s in enumerate(servers)}
        chaos = Chaos(named, url, participants)
        watcher = threading.Thread(target=chaos.watch, daemon=True)
        try:
            with nginx.Nginx([f"127.0.0.1:{s.port}" for s in servers]) as proxy:
                codes = _balanced(proxy.base, created, participants)
                watcher.start()
                if dask is None:
                    results = asyncio.run(_bots(proxy.base, codes))
                else:  # the same seeds as _bots: the i-th bot's is i
                    from server.learners.simulate import run_bots_on

                    people = [(c, "") for c in codes]
                    results = run_bots_on(dask, proxy.base, people, 0, TIME_SCALE)
        finally:
            chaos.done.set()
            watcher.join(30)
            with chaos.eng.connect() as c:
                trials = c.execute(
                    sa.text(
                        "select t.id, t.host, t.status, t.end_reason, t.metrics, p.code, "
                        "(select count(*) from samples s where s.trial_id = t.id) as n "
                        "from trials t join participants p on p.id = t.participant_id"
                    )
                ).all()
            chaos.eng.dispose()
            for s in servers:
                s.stop()
    done = {r.code for r in results if not isinstance(r, Exception)}
    trials = [t for t in trials if t.code in set(codes)]
    survivors = set(named) - {chaos.killed}
    cut = [t for t in trials if t.host in survivors and t.status == "interrupted"]
    lost_with_host = {t.code for t in trials if t.end_reason == "host_lost"}
    lost_samples = sum(max(0, chaos.flushed.get(t.id, 0) - t.n) for t in trials)
    for t in trials:
        m = json.loads(t.metrics) if isinstance(t.metrics, str) else (t.metrics or {})
        if t.status == "completed" and m.get("ticks") is not None:
            lost_samples += max(0, int(m["ticks"]) - t.n)
    summary = {
        "hosts": hosts,
        "participants": participants,
        "completed": len(done),
        "interrupted_on_survivors": len(cut),
        "resumed_after_host_loss": len(lost_with_host & done),
        "host_lost_trials": sum(1 for t in trials if t.end_reason == "host_lost"),
        "samples_lost": lost_samples,
        "proxy": nginx.version(),
        "db_rows_per_s": round(chaos.rate, 1) if chaos.rate is not None else None,
        "killed_host": chaos.killed,
        "lost_trials_freed_after_s": round(chaos.resumed_s, 1) if chaos.resumed_s else None,
        "lease_s": LEASE_S,
        "bots_on": f"dask {dask}" if dask else "this process",
        "wall_s": round(time.monotonic() - t0, 1),
    }
    by_host = [
        {
            "host": h,
            "trials": sum(1 for t in trials if t.host == h),
            "completed": sum(1 for t in trials if t.host == h and t.status == "completed"),
            "interrupted": sum(1 for t in trials if t.host == h and t.status == "interrupted"),
            "killed": h == chaos.killed,
        }
        for h in sorted(named)
    ]
    rows = (
        by_host
        + [{"host": "event", "trials": e} for e in chaos.log]
        + [
            {"host": "bot failed", "trials": str(r)[:160]}
            for r in results
            if isinstance(r, Exception)
        ][:5]
    )
    return emit("cluster", rows, summary, json_out)
