"""`psnlab bench load --participants 1,2,4,8`: N participants drive at once against one server
on this machine, each with its control WebSocket at 60 Hz and a live viser client, under PSN
(the costliest condition). For each N: the achieved tick rate, the share of late ticks (a tick
starting more than 5 ms behind schedule), server CPU per participant (the server's process
tree), and `max_participants_60hz`, the largest N with under 1 % late ticks."""

from __future__ import annotations

import asyncio
import json
import math
import os
import tempfile
import time
from pathlib import Path

import httpx
import sqlalchemy as sa
import websockets

from server.bench.harness import LiveServer
from server.bench.report import emit

PROTOCOL = """name: load benchmark
task: racing
conditions: [psn]
texts: {{consent: c, instructions: i}}
phases: [{{name: practice, trials: 1, assistance: condition}}]
trial: {{time_limit_s: {limit}, countdown_s: 1}}
"""


def _cpu_seconds(pid: int) -> float:
    """utime + stime of a process and all its descendants (worker processes included)."""
    tick = os.sysconf("SC_CLK_TCK")
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
            for child in Path(f"/proc/{p}/task").iterdir():
                kids = Path(f"/proc/{p}/task/{child.name}/children")
                if kids.exists():
                    todo += [int(k) for k in kids.read_text().split()]
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
    return total


async def _participant(base: str, code: str, seconds: float) -> None:
    http = httpx.AsyncClient(base_url=base, timeout=60)
    for step, payload in (("consent", {"agree": True}), ("instructions", {}), ("controls", {})):
        await http.post(f"/api/p/{code}/steps/{step}", json={"payload": payload})
    ws_url = base.replace("http", "ws")
    async with websockets.connect(f"{ws_url}/ws/p/{code}") as ws:
        state = (await http.post(f"/api/p/{code}/trial", json={})).json()
        view = await websockets.connect(f"{ws_url}{state['view_url'].rstrip('/')}",
                                        subprotocols=["viser-v1.1.1"], max_size=None)

        async def drain(sock) -> None:  # noqa: ANN001 - a websockets connection
            try:
                async for _ in sock:
                    pass
            except websockets.ConnectionClosed:
                pass

        ended = asyncio.Event()

        async def watch() -> None:  # our socket: wait for the trial's end
            try:
                async for raw in ws:
                    if json.loads(raw).get("type") == "trial_end":
                        ended.set()
            except websockets.ConnectionClosed:
                ended.set()

        readers = [asyncio.create_task(drain(view)), asyncio.create_task(watch())]
        loop = asyncio.get_running_loop()
        t0, seq = loop.time(), 0
        while not ended.is_set() and loop.time() - t0 < seconds + 60:
            steer = 0.3 * math.sin(0.5 * (loop.time() - t0))
            await ws.send(json.dumps({"type": "control", "seq": seq, "t": 0, "steer": steer,
                                      "throttle": 0.7, "brake": 0.0}))
            seq += 1
            await asyncio.sleep(1 / 60)
        await view.close()
        for r in readers:
            r.cancel()
    await http.aclose()


def _run_n(n: int, seconds: float, tmp: Path) -> dict:
    proto = tmp / f"load{n}.yaml"
    proto.write_text(PROTOCOL.format(limit=seconds))
    url = f"sqlite:///{tmp / f'load{n}.sqlite'}"
    server = LiveServer(url, tmp / f"server{n}.log")
    codes = server.create_study(str(proto), n)
    server.start()
    try:
        assert server.proc is not None
        cpu0, wall0 = _cpu_seconds(server.proc.pid), time.monotonic()

        async def everyone() -> None:
            await asyncio.gather(*(_participant(server.base, c, seconds) for c in codes))

        asyncio.run(everyone())
        cpu, wall = _cpu_seconds(server.proc.pid) - cpu0, time.monotonic() - wall0
        time.sleep(1.0)
        eng = sa.create_engine(url)
        with eng.connect() as c:
            rows = c.execute(sa.text("select metrics from trials")).scalars().all()
        eng.dispose()
    finally:
        server.stop()
    ms = [json.loads(r) if isinstance(r, str) else r for r in rows if r]
    ticks = sum(m.get("ticks", 0) for m in ms)
    late = sum(m.get("late_ticks", 0) for m in ms)
    return {"participants": n, "trials_recorded": len(ms),
            "tick_rate_hz": round(ticks / max(len(ms), 1) / seconds, 1),
            "late_tick_share": round(late / max(ticks, 1), 4),
            "cpu_per_participant": round(cpu / wall / n, 3),
            "max_late_ms": round(max((m.get("max_lateness_ms", 0) for m in ms), default=0), 1)}


def main(participants: str = "1,2,4,8", seconds: float = 20.0, json_out: bool = False) -> dict:
    ns = [int(x) for x in participants.split(",") if x.strip()]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in ns:
            rows.append(_run_n(n, seconds, Path(tmp)))
    ok = [r["participants"] for r in rows
          if r["late_tick_share"] < 0.01 and r["trials_recorded"] == r["participants"]]
    summary = {"max_participants_60hz": max(ok, default=0), "seconds_per_run": seconds,
               "runs": {r["participants"]: {k: v for k, v in r.items() if k != "participants"}
                        for r in rows}}
    return emit("load", rows, summary, json_out)
