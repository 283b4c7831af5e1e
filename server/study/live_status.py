"""What a running trial shows, tick by tick: the participant's HUD, the dashboard's live
monitor. One type, `LiveStatus`, made by the trial's runner (`server/study/runner.py`), carried
from a worker on its status board (`status_board.py`) and sent by the participant's socket and
the dashboard through one `to_message`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class LiveStatus:
    """What the HUD and the live monitor show; replaced (never mutated) each tick."""

    tick: int = 0
    t: float = 0.0
    phase: str = "countdown"  # countdown | driving | paused | ended
    countdown: float = 0.0
    speed: float = 0.0
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    collisions: int = 0
    raw: tuple[float, float, float] = (0.0, 0.0, 0.0)
    applied: tuple[float, float, float] = (0.0, 0.0, 0.0)
    alpha: float = 0.0
    phi_zpd: float | None = None
    goal: tuple[float, float] | None = None
    seq: int = -1
    outcome: dict[str, Any] = field(default_factory=dict)
    watchdog: bool = False
    beam: dict[str, Any] | None = None  # the latest PSN decision (as in TrialResult.decisions)
    holds: tuple[str, ...] = ()  # why the trial is paused (phase "paused")

    def to_message(self, trial_id: int | None, detail: bool = False) -> dict[str, Any]:
        """The status as the participant's socket sends it (`"type": "status"`); with
        `detail`, as the live monitor shows it: also the raw and applied controls, phi_zpd,
        the goal and the latest PSN decision."""
        msg: dict[str, Any] = {
            "type": "status",
            "trial_id": trial_id,
            "phase": self.phase,
            "holds": list(self.holds),
            "countdown": round(self.countdown, 2),
            "t": round(self.t, 3),
            "speed": round(self.speed, 2),
            "collisions": self.collisions,
            "x": round(self.x, 3),
            "y": round(self.y, 3),
            "yaw": round(self.yaw, 4),
            "seq": self.seq,
            "tick": self.tick,
            "watchdog": self.watchdog,
            "alpha": round(self.alpha, 3),
            "outcome": {
                k: v
                for k, v in self.outcome.items()
                if isinstance(v, int | float | bool | str | None)
            },
        }
        if detail:
            msg.update(
                raw=list(self.raw),
                applied=list(self.applied),
                phi_zpd=self.phi_zpd,
                goal=list(self.goal) if self.goal else None,
                beam=self.beam,
            )
        return msg
