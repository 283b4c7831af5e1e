"""Drive a synthetic driver in a local Simulation, perceiving exactly what a bot perceives through
the control WebSocket (a status every STATUS_EVERY ticks: t, x, y, yaw, speed, collisions, alpha,
outcome). For the learning rule's tests and for checking a driver without a server; studies run
through the real server (bot.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.sim.vehicle import VX, VY, YAW, X, Y

STATUS_EVERY = 3  # 60 Hz ticks per status: 20 statuses per simulated second, as bots receive


@dataclass
class OfflineTrial:
    t: float
    collisions: int
    outcome: dict[str, Any]
    ticks: int


def status_of(info: Any, alpha: float) -> dict[str, Any]:
    s = info.state
    return {
        "type": "status",
        "phase": "driving",
        "t": float(info.t),
        "x": float(s[X]),
        "y": float(s[Y]),
        "yaw": float(s[YAW]),
        "speed": float(math.hypot(s[VX], s[VY])),
        "collisions": int(info.collisions),
        "alpha": float(alpha),
        "outcome": dict(info.outcome),
    }


def drive(
    sim: Any,
    driver: Any,
    policy: Any = None,
    *,
    time_limit: float = 180.0,
    reported_alpha: float | None = None,
    options: dict | None = None,
    seed: int = 0,
) -> OfflineTrial:
    """One trial. `policy` (server.assist) blends the driver's control as on the server; with
    `reported_alpha` the driver is told that share instead (to test the credit rule alone)."""
    info = sim.reset(seed=seed, options=options)
    if policy is not None:
        policy.reset(sim)
    driver.reset()
    dt = sim.dt
    u = np.zeros(3)
    alpha = 0.0
    while True:
        if info.tick % STATUS_EVERY == 0:
            a = alpha if reported_alpha is None else reported_alpha
            driver.observe(status_of(info, a))
        u[:] = driver.act(dt)
        if policy is not None:
            d = policy.act(sim, u.copy())
            applied, alpha = d.applied, float(d.alpha)
        else:
            applied = u
        info = sim.step(applied)
        if info.done or info.t >= time_limit:
            break
    driver.end_trial()
    return OfflineTrial(float(info.t), int(info.collisions), dict(info.outcome), int(info.tick))
