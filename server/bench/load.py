"""`psnlab bench load --participants 1,2,4,8,12`: N participants drive at once against one server
on this machine, each with its control WebSocket at 60 Hz and a live viser client, under PSN
(the costliest condition). For each N: the achieved tick rate, the share of late ticks (a tick
starting more than 5 ms behind schedule), server CPU per participant (the server's process
tree, over the window from the moment every participant's status says its trial has driven
for a second to the first trial's end: the workers' start-up, warm-up and end excluded), the
app process's own CPU (`app_cpu`, cores: it relays every participant's controls, status and
view), the workers' memory (largest of each while all N drive: `worker_rss_mb` resident,
`worker_pss_mb` with shared pages divided among their sharers, `worker_uss_mb` its own), and
`max_participants_60hz`, the largest N with under 1 % late ticks. `view_hz_min` is the
slowest view's frames a second in that window: each bot's view client must be receiving its
scene for the CPU to include it.

Not counted in the server's CPU, and reported beside it: `bots_cpu`, this process's own (the N
bots' sockets and the sampler), on the same cores where a study's participants are on their
own machines; `steal_s`, the CPU time the machine lost to its hypervisor in the window (all
CPUs): a run with seconds of it did not run on an idle machine; `racecar_ticks_per_s`, the
machine's speed right before the run (pybullet's bundled racecar stepped on one core, as `bench
sim` measures it: code none of ours touches): CPU figures of two runs compare only at a like
speed, and the same code's CPU per participant moves with it.

`--front nginx` (the default where nginx is installed): the participants reach the server as
in a deployment, through nginx with the shipped configuration on this machine and
PSNLAB_VIEW_DIRECT=1, so that each view's socket goes from nginx to the worker's view server;
nginx's CPU is counted in the server's (`nginx_cpu`). `--front nginx-relay`: through nginx
with the setting off, as compose runs (the app relays each view). `--front app`: straight to
the app, which relays every view."""

from __future__ import annotations

import asyncio
import json
import math
import os
import tempfile
import threading
import time
from pathlib import Path

import httpx
import sqlalchemy as sa
import websockets
from websockets.typing import Subprotocol

from server.bench import procs
from server.bench.nginx import Nginx, nginx_binary
from server.bench.report import emit
from server.bench.sim import racecar_ticks_per_s
from server.study.tick_causes import Steal
from server.testing.harness import LiveServer

PROTOCOL = """name: load benchmark
task: racing
conditions: [psn]
texts: {{consent: c, instructions: i}}
phases: [{{name: practice, trials: 1, assistance: condition}}]
trial: {{time_limit_s: {limit}, countdown_s: 1}}
"""


FRONTS = ("nginx", "nginx-relay", "app")
DRIVEN_TICKS = 60  # a trial counts as driving (its warm-up over) from its status's tick 60


async def _participant(
    base: str,
    code: str,
    seconds: float,
    driving: list[float],
    ends: list[float],
    frames: list[float],
) -> None:
    """One participant's bot; appends the moment its trial was seen driving to `driving`,
    the moment it ended to `ends` and the moment of each view frame it received to `frames`
    (monotonic clock)."""
    http = httpx.AsyncClient(base_url=base, timeout=60)
    for step, payload in (("consent", {"agree": True}), ("instructions", {}), ("controls", {})):
        await http.post(f"/api/p/{code}/steps/{step}", json={"payload": payload})
    ws_url = base.replace("http", "ws")
    async with websockets.connect(f"{ws_url}/ws/p/{code}") as ws:
        state = (await http.post(f"/api/p/{code}/trial", json={})).json()
        key = next((k.value for k in http.cookies.jar if k.name == "psn_view"), "")
        view = await websockets.connect(  # the view opens to its page's cookie
            f"{ws_url}{state['view_url'].rstrip('/')}",
            subprotocols=[Subprotocol("viser-v1.1.1")],
            max_size=None,
            additional_headers={"Cookie": f"psn_view={key}"},
        )

        async def drain(sock) -> None:  # a websockets connection
            try:
                async for _ in sock:
                    frames.append(time.monotonic())
            except websockets.ConnectionClosed:
                pass

        ended = asyncio.Event()

        async def watch() -> None:  # our socket: wait for the trial's end
            seen = False
            try:
                async for raw in ws:
                    msg = json.loads(raw)
                    kind = msg.get("type")
                    if kind == "trial_end":
                        break
                    if (
                        not seen
                        and kind == "status"
                        and msg.get("phase") == "driving"
                        and msg.get("tick", 0) >= DRIVEN_TICKS
                    ):
                        seen = True
                        driving.append(time.monotonic())
            except websockets.ConnectionClosed:
                pass
            ends.append(time.monotonic())
            ended.set()

        readers = [asyncio.create_task(drain(view)), asyncio.create_task(watch())]
        loop = asyncio.get_running_loop()
        t0, seq = loop.time(), 0
        while not ended.is_set() and loop.time() - t0 < seconds + 60:
            steer = 0.3 * math.sin(0.5 * (loop.time() - t0))
            await ws.send(
                json.dumps(
                    {
                        "type": "control",
                        "seq": seq,
                        "t": 0,
                        "steer": steer,
                        "throttle": 0.7,
                        "brake": 0.0,
                    }
                )
            )
            seq += 1
            await asyncio.sleep(1 / 60)
        await view.close()
        for r in readers:
            r.cancel()
    await http.aclose()


def _per(value: float | None, per: float | None, digits: int) -> float | None:
    """`value / per`, rounded; None when the run measured neither."""
    if value is None or per is None:
        return None
    return round(value / per, digits)


def _run_n(n: int, seconds: float, tmp: Path, front: str) -> dict:
    proto = tmp / f"load{n}.yaml"
    proto.write_text(PROTOCOL.format(limit=seconds))
    url = f"sqlite:///{tmp / f'load{n}.sqlite'}"
    env = {
        "PSNLAB_MAX_WORKERS": str(max(n, 8)),  # the host's bound on live workers (8) raised to n
        "PSNLAB_VIEW_DIRECT": "1" if front == "nginx" else "0",
    }
    speed = racecar_ticks_per_s(1.0 / 60.0, 3000)
    server = LiveServer(url, tmp / f"server{n}.log", env)
    codes = server.create_study(str(proto), n)
    server.start()
    proxy = Nginx([f"127.0.0.1:{server.port}"]).start() if front != "app" else None
    try:
        assert server.proc is not None
        root = server.proc.pid
        base = proxy.base if proxy is not None else server.base

        def front_cpu() -> float:  # nginx's master and worker, when it is the front
            return procs.cpu_seconds(proxy.proc.pid) if proxy and proxy.proc else 0.0

        # Sampled every 0.5 s while all n workers are alive: CPU (a worker's time is lost from
        # /proc once it exits) and the workers' memory. The CPU figure is taken between the
        # samples inside the steady window (every trial driving, none ended yet).
        # (wall, CPU: tree, app, nginx, this process (the bots and this sampler); the machine's
        # steal: CPU the hypervisor gave elsewhere)
        steady: list[tuple[float, float, float, float, float, float]] = []
        steal = Steal()
        driving: list[float] = []
        ends: list[float] = []
        frames: list[list[float]] = [[] for _ in codes]  # each view's frames, as received
        mem: list[dict[str, float]] = []
        done = threading.Event()

        def sample() -> None:
            while not done.wait(0.5):
                ws = procs.workers(root)
                if len(ws) == n:
                    steady.append(
                        (
                            time.monotonic(),
                            procs.cpu_seconds(root),
                            procs.cpu_seconds(root, tree=False),
                            front_cpu(),
                            procs.cpu_seconds(os.getpid(), tree=False),
                            steal(),
                        )
                    )
                    mem.extend(procs.memory_mb(p) for p in ws)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()

        async def everyone() -> None:
            bots = zip(codes, frames, strict=True)
            await asyncio.gather(
                *(_participant(base, c, seconds, driving, ends, f) for c, f in bots)
            )

        asyncio.run(everyone())
        done.set()
        sampler.join(5)
        if len(driving) == n and ends:
            lo, hi = max(driving), min(ends)
            steady = [s for s in steady if lo <= s[0] <= hi]
        else:  # some trial never drove: no steady window
            steady = []
        cpu: float | None
        app_cpu: float | None
        nginx_cpu: float | None
        bots_cpu: float | None
        stolen: float | None
        view_hz: float | None
        wall: float | None
        if len(steady) >= 2:
            (w0, c0, a0, f0, b0, s0), (w1, c1, a1, f1, b1, s1) = steady[0], steady[-1]
            cpu, app_cpu, nginx_cpu, wall = c1 - c0 + f1 - f0, a1 - a0, f1 - f0, w1 - w0
            bots_cpu, stolen = b1 - b0, s1 - s0
            # the slowest view's frame rate in the window: every view streamed (~60 a second)
            view_hz = min(sum(w0 <= t <= w1 for t in f) for f in frames) / wall
        else:  # never all driving at once: no steady figure
            cpu = app_cpu = nginx_cpu = bots_cpu = stolen = view_hz = wall = None
        time.sleep(1.0)
        eng = sa.create_engine(url)
        with eng.connect() as c:
            rows = c.execute(sa.text("select metrics from trials")).scalars().all()
        eng.dispose()
    finally:
        if proxy is not None:
            proxy.stop()
        server.stop()
    ms = [json.loads(r) if isinstance(r, str) else r for r in rows if r]
    ticks = sum(m.get("ticks", 0) for m in ms)
    late = sum(m.get("late_ticks", 0) for m in ms)
    return {
        "participants": n,
        "trials_recorded": len(ms),
        "tick_rate_hz": round(ticks / max(len(ms), 1) / seconds, 1),
        "late_tick_share": round(late / max(ticks, 1), 4),
        # The figures of the steady window (every trial driving); None, each of them, in a run
        # that had none (a trial never drove).
        "cpu_per_participant": _per(cpu, None if wall is None else wall * n, 3),
        "app_cpu": _per(app_cpu, wall, 3),  # the app's own process, in cores
        "nginx_cpu": _per(nginx_cpu, wall, 3),  # counted in cpu_per_participant
        # the bots' own process (not counted): on the same 2 cores, beside the server, where a
        # study's participants are on their own machines
        "bots_cpu": _per(bots_cpu, wall, 3),
        "cpu_window_s": _per(wall, 1.0, 1),
        "view_hz_min": _per(view_hz, 1.0, 1),
        # CPU time the machine lost to the hypervisor in that window (a run that is not on
        # an idle machine says so): seconds, all CPUs
        "steal_s": _per(stolen, 1.0, 2),
        "worker_rss_mb": round(max((m["rss"] for m in mem), default=0.0), 1),
        "worker_pss_mb": round(max((m["pss"] for m in mem), default=0.0), 1),
        "worker_uss_mb": round(max((m["uss"] for m in mem), default=0.0), 1),
        "max_late_ms": round(max((m.get("max_lateness_ms", 0) for m in ms), default=0), 1),
        "racecar_ticks_per_s": round(speed),
    }


def main(
    participants: str = "1,2,4,8,12",
    seconds: float = 30.0,
    json_out: bool = False,
    front: str = "nginx",
) -> dict:
    if front not in FRONTS:
        raise ValueError(f"front must be one of {', '.join(FRONTS)}, not {front!r}")
    if front != "app":
        try:
            nginx_binary()
        except RuntimeError as exc:
            print(f"{exc}; measuring with --front app instead")
            front = "app"
    ns = [int(x) for x in participants.split(",") if x.strip()]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in ns:
            rows.append(_run_n(n, seconds, Path(tmp), front))
    ok = [
        r["participants"]
        for r in rows
        if r["late_tick_share"] < 0.01 and r["trials_recorded"] == r["participants"]
    ]
    top = max(rows, key=lambda r: r["participants"])
    at8 = next((r for r in rows if r["participants"] == 8), None)
    summary = {
        "max_participants_60hz": max(ok, default=0),
        "seconds_per_run": seconds,
        "front": front,
        "cpu_per_participant_at_8": at8["cpu_per_participant"] if at8 else None,
        "app_cpu_at_8": at8["app_cpu"] if at8 else None,
        "racecar_ticks_per_s_at_8": at8["racecar_ticks_per_s"] if at8 else None,
        # at the largest N: resident (shared libraries counted in every worker),
        # proportional (shared pages divided among their sharers) and unique memory
        "worker_rss_mb": top["worker_rss_mb"],
        "worker_pss_mb": top["worker_pss_mb"],
        "worker_uss_mb": top["worker_uss_mb"],
        "runs": {
            r["participants"]: {k: v for k, v in r.items() if k != "participants"} for r in rows
        },
    }
    return emit("load", rows, summary, json_out)
