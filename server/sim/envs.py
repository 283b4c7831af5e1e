"""gymnasium environments over `Simulation`, so that learners, bots and tests share the sims.

Actions: Box([-1, 0, 0], [1, 1, 1]) = steer, throttle, brake (the contract's control).
RacingEnv observation (10): the vehicle state (7) + lateral offset [m], heading error to the
track [rad], lap progress [0, 1]; reward: metres of track progress / 100 per tick, -1 per
collision onset; terminated when the lap is complete, truncated at the time limit.
ParkingEnv observation (11): the vehicle state (7) + x, y offset to the spot [m], heading error
[rad], phase (0 approach, 1 parking); reward: -0.01 per tick, -1 per collision onset, +10 on
parking; terminated when parked, truncated at the time limit or on leaving the street."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from server.sim.parking import ParkingTask
from server.sim.racing import RacingTask
from server.sim.simulation import Simulation, StepInfo
from server.sim.vehicle import YAW

OBS_BOUND = 1e5  # positions in metres stay far inside this
ACTION_SPACE = spaces.Box(
    np.array([-1, 0, 0], np.float32), np.array([1, 1, 1], np.float32), dtype=np.float32
)


class _SimEnv(gym.Env):
    metadata = {"render_modes": []}
    obs_dim = 7

    def __init__(self, task: Any) -> None:
        self.sim = Simulation(task)
        self.action_space = ACTION_SPACE
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.obs_dim,), np.float32)

    def _obs(self, info: StepInfo) -> np.ndarray:
        raise NotImplementedError

    def _reward(self, prev: StepInfo, info: StepInfo) -> float:
        raise NotImplementedError

    def _ends(self, info: StepInfo) -> tuple[bool, bool]:
        raise NotImplementedError

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        sim_seed = int(self.np_random.integers(2**31 - 1))
        info = self.sim.reset(seed=sim_seed, options=options)
        self._prev = info
        return self._obs(info), dict(info.outcome)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        info = self.sim.step(np.asarray(action, dtype=np.float64))
        reward = self._reward(self._prev, info) - float(info.collision)
        self._prev = info
        terminated, truncated = self._ends(info)
        out = dict(info.outcome, collision=info.collision, collisions=info.collisions)
        return self._obs(info), float(reward), terminated, truncated, out

    def close(self) -> None:
        self.sim.close()


class RacingEnv(_SimEnv):
    obs_dim = 10

    def __init__(self, task: RacingTask | None = None) -> None:
        super().__init__(task or RacingTask())
        self.task: RacingTask = self.sim.task  # type: ignore[assignment]

    def _obs(self, info: StepInfo) -> np.ndarray:
        o = info.outcome
        idx = int(round(o["progress"] / self.task.track.ds)) % self.task.track.n
        herr = (info.state[YAW] - self.task.track.heading[idx] + np.pi) % (2 * np.pi) - np.pi
        return np.r_[info.state, o["lateral"], herr, o["lap_progress"]].astype(np.float32)

    def _reward(self, prev: StepInfo, info: StepInfo) -> float:
        length = self.task.track.length
        ds = (info.outcome["progress"] - prev.outcome["progress"] + length / 2) % length
        return (ds - length / 2) / 100.0

    def _ends(self, info: StepInfo) -> tuple[bool, bool]:
        lap = info.outcome["laps"] >= self.task.laps
        return lap, bool(info.done and not lap)


class ParkingEnv(_SimEnv):
    obs_dim = 11

    def __init__(self, task: ParkingTask | None = None) -> None:
        super().__init__(task or ParkingTask())
        self.task: ParkingTask = self.sim.task  # type: ignore[assignment]

    def _obs(self, info: StepInfo) -> np.ndarray:
        s, o = self.task.spot, info.outcome
        return np.r_[
            info.state,
            info.state[0] - s.x,
            info.state[1] - s.y,
            o["heading_error"],
            float(o["phase"] == "parking"),
        ].astype(np.float32)

    def _reward(self, prev: StepInfo, info: StepInfo) -> float:
        return -0.01 + (10.0 if info.outcome["parked"] and not prev.outcome["parked"] else 0.0)

    def _ends(self, info: StepInfo) -> tuple[bool, bool]:
        parked = bool(info.outcome["parked"])
        return parked, bool(info.done and not parked)
