"""Replay a logged trial into a `ParticipantScene`: play, pause, seek and speed.

Samples are the `samples` table's columns (a pandas DataFrame or a mapping of arrays): `t`,
`x`, `y`, `yaw`, and optionally `goal_x`, `goal_y` (the nudge target; NaN or None = none).
Between two logged ticks the pose is interpolated (heading along the shorter arc), so a replay
at any speed is smooth. Drive it with `advance(wall_dt)` from your own loop, or `start()` a
60 Hz thread. `decision_at(decisions, t)` finds the PSN decision shown beside the replay.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from server.stream.scene import ParticipantScene

MAX_SPEED = 16.0


def decision_at(decisions: Sequence[Mapping[str, Any]], t: float) -> Mapping[str, Any] | None:
    """The PSN decision in effect at trial time `t`: the latest made at or before it
    (`decisions` in time order, each with a `t`); None before the first."""
    k = bisect.bisect_right([float(d["t"]) for d in decisions], t) - 1
    return decisions[k] if k >= 0 else None


def _column(samples: Any, name: str, required: bool = True) -> np.ndarray | None:
    if name not in samples:
        if required:
            raise ValueError(f"replay samples need a {name!r} column")
        return None
    return np.asarray(samples[name], dtype=np.float64)


def _required(samples: Any, name: str) -> np.ndarray:
    col = _column(samples, name)
    assert col is not None  # _column raises for a missing required column
    return col


class Replay:
    def __init__(self, scene: ParticipantScene, samples: Mapping[str, Any] | Any) -> None:
        t = _required(samples, "t")
        if len(t) < 1 or np.any(np.diff(t) < 0):
            raise ValueError("replay samples need at least one row, in time order")
        self.scene = scene
        self._t = t
        self._x, self._y = _required(samples, "x"), _required(samples, "y")
        self._yaw = np.unwrap(_required(samples, "yaw"))  # continuous, so that it interpolates
        gx, gy = _column(samples, "goal_x", False), _column(samples, "goal_y", False)
        self._goal = None if gx is None or gy is None else np.stack([gx, gy], axis=1)
        self.t = float(t[0])
        self.speed = 1.0
        self.playing = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._render(jump=True)

    @property
    def duration(self) -> float:
        return float(self._t[-1] - self._t[0])

    def play(self) -> None:
        self.playing = True

    def pause(self) -> None:
        self.playing = False

    def set_speed(self, speed: float) -> None:
        if not 0.0 < speed <= MAX_SPEED:
            raise ValueError(f"replay speed must be in (0, {MAX_SPEED}], got {speed}")
        self.speed = float(speed)

    def seek(self, t: float) -> None:
        """Jump to trial time `t` (clamped to the trial); the camera jumps with it."""
        with self._lock:
            self.t = float(np.clip(t, self._t[0], self._t[-1]))
            self._render(jump=True)

    def pose_at(self, t: float) -> tuple[np.ndarray, tuple[float, float] | None]:
        """The interpolated vehicle state (7,) and nudge target at trial time `t`."""
        state = np.zeros(7)
        state[0] = np.interp(t, self._t, self._x)
        state[1] = np.interp(t, self._t, self._y)
        state[2] = np.interp(t, self._t, self._yaw)
        goal = None
        if self._goal is not None:
            k = int(np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, len(self._t) - 1))
            g = self._goal[k]
            if np.all(np.isfinite(g)):
                goal = (float(g[0]), float(g[1]))
        return state, goal

    def advance(self, wall_dt: float) -> float:
        """Move `wall_dt` seconds of wall time forward (times the speed) if playing; stop at
        the end. Returns the trial time shown."""
        with self._lock:
            if self.playing:
                self.t = min(self.t + wall_dt * self.speed, float(self._t[-1]))
                if self.t >= self._t[-1]:
                    self.playing = False
                self._render(dt=wall_dt * self.speed)
            return self.t

    def _render(self, jump: bool = False, dt: float = 1.0 / 60.0) -> None:
        state, goal = self.pose_at(self.t)
        if jump:
            self.scene.camera.reset()
        self.scene.update(state, goal, dt=dt)

    def start(self, rate_hz: float = 60.0) -> None:
        """Advance in a background thread at `rate_hz` until `stop()`."""
        if self._thread is not None:
            return
        self._stop.clear()

        def run() -> None:
            last = time.perf_counter()
            while not self._stop.wait(1.0 / rate_hz):
                now = time.perf_counter()
                self.advance(now - last)
                last = now

        self._thread = threading.Thread(target=run, name="psn-replay", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
