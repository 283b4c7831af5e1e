"""What a tick needs of the parts it is handed: the simulation, the assistance policy, the
participant's view and the sample writer. Each is a `typing.Protocol` listing only what the
trial runner (`server/study/runner.py`) and its warm-up (`server/study/tick_tuning.py`) use, so
that the real parts (`server.sim.Simulation`, the policies of `server.assist.policy`,
`server.stream.scene.ParticipantScene`, `server.storage.samples.SampleWriter`) and a test's
stand-ins fit alike."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from server.assist.base import Decision
from server.sim.simulation import StepInfo
from server.storage.sample_row import SampleRow


class TickSim(Protocol):
    """The participant's simulation: reset once at the trial's start, stepped once a tick."""

    dt: float  # simulated seconds a tick: the trial's clock is `StepInfo.tick` ticks of it

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> StepInfo: ...

    def step(self, control: np.ndarray) -> StepInfo: ...


class TickPolicy(Protocol):
    """The assistance policy (`server.assist.base.AssistancePolicy` fits): reset with the
    simulation, asked for the applied control every tick, closed at the trial's end. `sim` is
    the runner's simulation, typed as the policies type it: they read more of a
    `server.sim.Simulation` than a tick does (its task, rollouts, snapshots)."""

    def reset(self, sim: Any) -> None: ...

    def act(self, sim: Any, user_control: np.ndarray) -> Decision: ...

    def close(self) -> None: ...


class Scene(Protocol):
    """The participant's view: one pose a tick (and the frozen car's, while held)."""

    def update(
        self,
        state: np.ndarray,
        goal: tuple[float, float] | None = None,
        *,
        seq: int | None = None,
        tick: int | None = None,
        dt: float = 1 / 60,
    ) -> None: ...


class SampleSink(Protocol):
    """Where a tick's sample row goes (the sample writer's buffer); `overflowed` once it can
    hold no more (the trial then ends `storage`)."""

    def add(self, row: SampleRow) -> None: ...

    @property
    def overflowed(self) -> bool: ...
