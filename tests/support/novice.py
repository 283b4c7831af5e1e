"""A noisy scripted novice for in-process closed-loop tests: a perturbed expert that does not
learn (the learning drivers are server/learners/). It drives the expert's own controller,
perturbed the way beginners err: it over-drives (racing: `overspeed` times the expert's speed),
steers with a gain error and an Ornstein-Uhlenbeck wobble, and reacts late (a first-order lag
on its inputs)."""

from __future__ import annotations

from typing import Any

import numpy as np

from server.sim.vehicle import clamp_control


class NoisyNovice:
    def __init__(
        self,
        expert: Any,
        seed: int = 0,
        steer_noise: float = 0.25,
        steer_gain: float = 0.8,
        lag: float = 0.25,
        dt: float = 1 / 60,
    ) -> None:
        self.expert, self.rng = expert, np.random.default_rng(seed)
        self.steer_noise, self.steer_gain, self.lag, self.dt = steer_noise, steer_gain, lag, dt
        self._ou = 0.0
        self._u = np.zeros(3)

    def reset(self, sim: Any) -> None:
        self.expert.reset(sim)
        self._ou, self._u = 0.0, np.zeros(3)

    def control(self, sim: Any) -> np.ndarray:
        u = np.asarray(self.expert.control(sim), float).copy()
        theta = 1.5  # 1/s: the wobble's reversion rate
        self._ou += (
            -theta * self._ou * self.dt
            + self.steer_noise * np.sqrt(2 * theta * self.dt) * self.rng.normal()
        )
        u[0] = self.steer_gain * u[0] + self._ou
        k = min(self.dt / max(self.lag, 1e-6), 1.0)
        self._u = self._u + k * (u - self._u)
        return clamp_control(self._u)

    def close(self) -> None:
        self.expert.close()
