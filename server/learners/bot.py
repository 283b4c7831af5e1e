"""A bot participant: a synthetic driver (driver.py) taking part in a study through the real
server, exactly as the participant page does — the participant HTTP API for the steps
(`GET /api/p/{code}`, `POST /api/p/{code}/steps/{step}`, `POST /api/p/{code}/trial`) and the
control WebSocket `/ws/p/{code}` for driving (controls in, `status` / `trial_end` out).

Time scale: a bot session (created with `is_bot=True`) may ask for `time_scale` k > 1 when it
starts a trial; the server then ticks k times faster and sends status k times as often, so the
driver still perceives 20 statuses per simulated second. The bot sends a control every
1 / min(60 k, MAX_SEND_HZ) wall seconds (each one covering k / rate simulated seconds), under the
server's limit of 240 messages per second per connection.

Sessions over days: on a return step (`session:K`) the bot decides, with probability
`return_p` (PSNLAB_BOT_RETURN_P, default 0.9), to come back at a random time within the first
half of the window, or else to stay away; either way its own clock moves forward
(`POST /api/p/{code}/clock`, bot sessions only: no waiting in real time). Back inside the
window, its driver forgets over the delay since its last session (driver.py's forgetting rule)
and the session starts; past the window the server records the session as missed."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import WebSocketException

from server.learners.driver import ExpertReference, ParkingDriver, RacingDriver, make_driver

MAX_SEND_HZ = 200.0  # wall messages per second (the server drops beyond 240)
TICK_HZ = 60.0
MAX_SERVER_ERRORS = 3  # 5xx answers to "start trial" retried per trial before giving up
SILENCE_S = 30.0  # wall seconds without any message from the server: the trial has failed
MAX_LOST = 5  # trials cut by a lost server (its socket closed) that are run again
RETRY = (502, 503, 504)  # the server is saving or busy, or a proxy found no host: ask again
RETURN_P = 0.9  # the chance that a bot comes back for a later session within its window
OVER = ("missed", "withdrawn", "excluded")  # participant statuses that end a bot's run


class BotError(RuntimeError):
    pass


@dataclass
class BotResult:
    code: str
    trials: list[dict[str, Any]] = field(default_factory=list)  # trial_end messages
    skill_before: dict[str, float] = field(default_factory=dict)
    skill_after: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0
    # control-to-status loop latency in simulated seconds (wall latency x time scale): the
    # delay the machine adds on top of the driver's own reaction delay
    loop_latency_s: dict[str, float] = field(default_factory=dict)
    server_errors: list[str] = field(default_factory=list)  # retried 5xx answers
    lost_trials: int = 0  # trials whose server went away mid-trial (run again, as a reload)
    # later sessions: {session, delay_h, retained} on a return, {session, missed: True} if not
    sessions: list[dict[str, Any]] = field(default_factory=list)


_TASKS: dict[str, tuple[Any, ExpertReference | None]] = {}


def _task(name: str) -> tuple[Any, ExpertReference | None]:
    """One task object (track, experts) per process, shared by the bots."""
    if name not in _TASKS:
        from server.sim import make_task

        task = make_task(name)
        _TASKS[name] = (task, ExpertReference(task) if name == "racing" else None)
    return _TASKS[name]


def answers(
    items: list[dict[str, Any]],
    driver: RacingDriver | ParkingDriver,
    mean_alpha: float,
    improved: bool,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Plausible questionnaire answers from what the bot went through."""
    out: dict[str, Any] = {}
    racing = isinstance(driver, RacingDriver)
    for it in items:
        if it["type"] == "nasa_tlx":  # workload: lower with help and after improving
            base: float = 55 - (10 if improved else 0) - (10 if mean_alpha > 0.3 else 0)
            for sub in it["subscales"]:
                v = 5 * round((base + rng.normal(0.0, 15.0)) / 5)
                out[sub["id"]] = int(min(max(v, it["min"]), it["max"]))
        elif it["type"] == "likert":
            scale = int(it.get("scale", 7))
            base = 0.45 + (0.2 if improved else -0.05) + (0.1 if mean_alpha > 0.3 else 0.0)
            v = round(1 + (scale - 1) * base + rng.normal(0.0, 0.8))
            out[it["id"]] = int(min(max(v, 1), scale))
        else:
            if mean_alpha > 0.3:
                text = (
                    "The assistance took the corners for me; I tried to follow its line."
                    if racing
                    else "The car steered itself into the gap; I watched when it turned the wheel."
                )
            elif racing:
                text = (
                    "I learned to brake earlier before the tight turns and to use the whole "
                    "track width."
                    if improved
                    else "The car is hard to keep on the track at speed."
                )
            else:
                text = (
                    "I came to understand where to turn the wheel when reversing."
                    if improved
                    else "Reversing into the gap is hard to judge."
                )
            out[it["id"]] = text
    return out


class Bot:
    def __init__(
        self,
        base_url: str,
        code: str,
        seed: int,
        time_scale: float = 1.0,
        on_trial: Any = None,
        return_p: float = RETURN_P,
    ) -> None:
        self.return_p = return_p
        self.base = base_url.rstrip("/")
        self.code = code
        self.rng = np.random.default_rng(seed)
        self.time_scale = float(time_scale)
        self.on_trial = on_trial  # callback(code, trial_end message)
        self.driver: RacingDriver | ParkingDriver | None = None
        self.alphas: list[float] = []
        self.latencies: list[float] = []
        self.server_errors: list[str] = []

    async def run(self) -> BotResult:
        t0 = time.monotonic()
        res = BotResult(self.code)
        async with httpx.AsyncClient(base_url=self.base, timeout=60.0) as http:
            state = await self._get(http)
            task, ref = _task(state["task"])
            self.driver = make_driver(state["task"], task, self.rng, ref)
            res.skill_before = self.driver.describe()
            for _ in range(1000):  # bounded: a protocol has far fewer steps
                step = state["step"]
                if step == "debrief" or state.get("status") in OVER:
                    break
                if step == "consent":
                    state = await self._step(http, step, {"agree": True})
                elif step == "instructions":
                    state = await self._step(http, step, {})
                elif step == "controls":
                    state = await self._step(http, step, {"device": "bot"})
                elif step == "questionnaire":
                    lap = [m.get("metrics", {}) for m in res.trials]
                    improved = _improved(lap)
                    mean_alpha = float(np.mean(self.alphas)) if self.alphas else 0.0
                    a = answers(state.get("items", []), self.driver, mean_alpha, improved, self.rng)
                    state = await self._step(http, step, {"answers": a})
                elif step.startswith("session:"):
                    state = await self._return(http, state, res)
                elif step.startswith("trial:"):
                    end = await self._trial(http, state)
                    if end.get("status") == "lost":  # the page reloads and starts again
                        res.lost_trials += 1
                        if res.lost_trials > MAX_LOST:
                            raise BotError(f"{self.code}: lost the server {MAX_LOST} times")
                        state = await self._get(http)
                        continue
                    res.trials.append(end)
                    if self.on_trial:
                        self.on_trial(self.code, end)
                    state = await self._get(http)
                else:
                    raise BotError(f"{self.code}: unknown step {step!r}")
            else:
                raise BotError(f"{self.code}: did not reach the debrief")
        res.skill_after = self.driver.describe()
        res.wall_s = time.monotonic() - t0
        res.server_errors = self.server_errors
        if self.latencies:
            lat = np.asarray(self.latencies) * self.time_scale
            res.loop_latency_s = {
                "median": float(np.median(lat)),
                "p95": float(np.percentile(lat, 95)),
            }
        return res

    async def _return(
        self, http: httpx.AsyncClient, state: dict[str, Any], res: BotResult
    ) -> dict[str, Any]:
        """A return step: come back within the window (or stay away past it), on the bot's
        own clock; back inside it, forget over the delay and start the session."""
        info = state.get("session") or {}
        number = int(info.get("number", 0))
        if info.get("state") == "waiting":
            opens, closes = float(info["opens_in_s"]), float(info["closes_in_s"])
            if self.rng.random() < self.return_p:
                advance = opens + float(self.rng.uniform(0.0, 0.5)) * (closes - opens) + 60.0
            else:
                advance = closes + 3600.0
                res.sessions.append({"session": number, "missed": True})
            return await self._post(http, "/clock", {"advance_s": max(advance, 0.0)})
        if info.get("state") == "open":
            assert self.driver is not None
            prev = (info.get("previous") or {}).get("ended_at")
            delay_h = 0.0
            if prev:
                now = dt.datetime.fromisoformat(info["now"])
                delay_h = (now - dt.datetime.fromisoformat(prev)).total_seconds() / 3600.0
            retained = self.driver.forget(delay_h)
            res.sessions.append({"session": number, "delay_h": delay_h, "retained": retained})
            return await self._step(http, state["step"], {})
        return await self._get(http)  # missed: the loop ends on the status

    async def _post(
        self, http: httpx.AsyncClient, path: str, body: dict[str, Any]
    ) -> dict[str, Any]:
        for _ in range(60):
            r = await http.post(f"/api/p/{self.code}{path}", json=body)
            if r.status_code not in (*RETRY, 429):
                break
            await asyncio.sleep(float(r.headers.get("Retry-After", "1")))
        if r.status_code != 200:
            raise BotError(f"{self.code}: POST {path} -> {r.status_code} {r.text[:200]}")
        return r.json()

    async def _get(self, http: httpx.AsyncClient) -> dict[str, Any]:
        for _ in range(60):  # 503: the store is away or the study busy; retry as the page does
            try:
                r = await http.get(f"/api/p/{self.code}")
            except httpx.TransportError:  # the server went away: as a reload, a moment later
                await asyncio.sleep(1.0)
                continue
            if r.status_code not in RETRY:
                break
            await asyncio.sleep(float(r.headers.get("Retry-After", "1")))
        if r.status_code != 200:
            raise BotError(f"{self.code}: GET state -> {r.status_code} {r.text[:200]}")
        return r.json()

    async def _step(
        self, http: httpx.AsyncClient, step: str, payload: dict[str, Any]
    ) -> dict[str, Any]:
        for _ in range(60):
            r = await http.post(f"/api/p/{self.code}/steps/{step}", json={"payload": payload})
            if r.status_code != 503:
                break
            await asyncio.sleep(float(r.headers.get("Retry-After", "1")))
        if r.status_code == 409:  # the server is elsewhere: follow it, as the page does
            return r.json()["state"]
        if r.status_code != 200:
            raise BotError(f"{self.code}: step {step} -> {r.status_code} {r.text[:200]}")
        return r.json()

    async def _start(self, http: httpx.AsyncClient) -> dict[str, Any]:
        errors = 0
        for attempt in range(40):
            r = await http.post(f"/api/p/{self.code}/trial", json={"time_scale": self.time_scale})
            if r.status_code == 200:
                return r.json()
            if r.status_code == 503 and attempt < 39:  # the last trial is still being saved,
                # or busy / still open on another host (its lease has not expired): then wait
                # as long as the server says
                busy = r.headers.get("content-type", "").startswith(
                    "application/json"
                ) and r.json().get("busy")
                await asyncio.sleep(
                    min(float(r.headers.get("Retry-After", 1)), 5.0) if busy else 0.25
                )
                continue
            if r.status_code >= 500 and errors < MAX_SERVER_ERRORS:
                # as a person clicks Start again after an error page; counted and reported
                errors += 1
                self.server_errors.append(f"start trial -> {r.status_code}")
                await asyncio.sleep(1.0)
                continue
            raise BotError(f"{self.code}: start trial -> {r.status_code} {r.text[:200]}")
        raise BotError(f"{self.code}: the trial did not start")

    async def _trial(self, http: httpx.AsyncClient, state: dict[str, Any]) -> dict[str, Any]:
        """Open the control socket, start the trial, drive until `trial_end`."""
        assert self.driver is not None
        driver = self.driver
        driver.reset()
        ws_url = self.base.replace("http", "ws", 1) + f"/ws/p/{self.code}"
        k = self.time_scale
        rate = min(TICK_HZ * k, MAX_SEND_HZ)
        dt_sim = k / rate
        try:
            return await self._drive(http, ws_url, rate, dt_sim)
        except (WebSocketException, OSError, httpx.TransportError):
            # the server (or its host) went away: the trial is cut; a new attempt follows
            return {"type": "trial_end", "status": "lost"}
        finally:
            driver.end_trial()

    async def _drive(
        self, http: httpx.AsyncClient, ws_url: str, rate: float, dt_sim: float
    ) -> dict[str, Any]:
        driver = self.driver
        assert driver is not None
        async with connect(ws_url, max_size=1 << 20, open_timeout=20) as ws:
            started = await self._start(http)
            trial_id = started["trial"]["id"]
            done: dict[str, Any] = {}
            driving = asyncio.Event()
            sent_at: dict[int, float] = {}

            async def receive() -> None:
                while True:  # a silent server for SILENCE_S seconds is an error, not a wait
                    try:
                        raw = await asyncio.wait_for(ws.recv(), timeout=SILENCE_S)
                    except TimeoutError:
                        raise BotError(
                            f"{self.code}: no message for {SILENCE_S:g} s in trial {trial_id}"
                        ) from None
                    m = json.loads(raw)
                    if m.get("type") == "status" and m.get("trial_id") == trial_id:
                        sent = sent_at.pop(m.get("seq"), None)
                        if sent is not None:
                            self.latencies.append(time.monotonic() - sent)
                        if m.get("phase") == "driving":
                            driving.set()
                            self.alphas.append(float(m.get("alpha", 0.0)))
                        driver.observe(m)
                    elif m.get("type") == "trial_end" and m.get("trial_id") == trial_id:
                        done.update(m)
                        return
                    elif m.get("type") == "taken_over":
                        raise BotError(f"{self.code}: session taken over")

            async def send() -> None:
                seq = 0
                period = 1.0 / rate
                nxt = time.monotonic()
                while True:
                    if driving.is_set():
                        steer, throttle, brake = driver.act(dt_sim)
                    else:  # countdown: hold the brake, as a person waiting for "go"
                        steer, throttle, brake = 0.0, 0.0, 0.0
                    await ws.send(
                        json.dumps(
                            {
                                "type": "control",
                                "seq": seq,
                                "t": round(time.monotonic() * 1000.0, 1),
                                "steer": steer,
                                "throttle": throttle,
                                "brake": brake,
                            }
                        )
                    )
                    sent_at[seq] = time.monotonic()
                    sent_at.pop(seq - 400, None)  # bounded: statuses name only recent ones
                    seq += 1
                    nxt += period
                    delay = nxt - time.monotonic()
                    if delay < -0.5:  # far behind (a busy machine): do not burst
                        nxt = time.monotonic()
                    await asyncio.sleep(max(delay, 0.0))

            sender = asyncio.create_task(send())
            try:
                await receive()
            finally:
                sender.cancel()
        return done


def _improved(metrics: list[dict[str, Any]]) -> bool:
    key = "lap_time_s" if any("lap_time_s" in m for m in metrics) else "parking_time_s"
    vals = [m[key] for m in metrics if m.get(key) is not None]
    return len(vals) >= 2 and vals[-1] < vals[0]


async def run_bot(
    base_url: str,
    code: str,
    seed: int,
    time_scale: float = 1.0,
    on_trial: Any = None,
    return_p: float = RETURN_P,
) -> BotResult:
    return await Bot(base_url, code, seed, time_scale, on_trial, return_p).run()
