"""What a trial keeps of its ticks (`TrialRecord`), on the tick's thread: each tick's sample row
goes to the sample writer (`server/storage/sample_row.py` names its columns), the same tick's
pose and controls to the arrays the trial's metrics are computed from at its end
(`server/study/metrics.py`), and each new PSN beam search to the trial's decisions."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from server.assist.base import Decision
from server.sim import vehicle
from server.sim.simulation import StepInfo
from server.sim.vehicle import STEER, VX, VY, YAW, YAW_RATE, X, Y
from server.storage.sample_row import SampleRow
from server.study.tick_protocols import SampleSink

log = logging.getLogger(__name__)

# PSN decisions kept per trial: racing replans every 0.5 s, so 30 minutes (the protocol's
# longest trial) make 3600; beyond this they are counted, not kept (bounded memory and pipe).
MAX_DECISIONS = 4000

# The arrays of `TrialRecord.arrays()`, one column each: the vehicle state in the body frame
# (steer_state: the road wheels' angle), the applied controls, and 1.0 on a collision's onset.
ARRAY_NAMES = (
    "t",
    "x",
    "y",
    "yaw",
    "vx",
    "vy",
    "yaw_rate",
    "steer_state",
    "steer",
    "throttle",
    "brake",
    "collision",
)


class TrialRecord:
    """The samples, arrays and PSN decisions of one trial. `ticks`: how many ticks the arrays
    hold (the trial's time limit); the sample rows are never limited."""

    def __init__(self, trial_id: int, sink: SampleSink, ticks: int) -> None:
        self.trial_id, self.sink = trial_id, sink
        self._rows = np.zeros((ticks, len(ARRAY_NAMES)), dtype=np.float64)
        self._n = 0
        self.decisions: list[dict[str, Any]] = []  # in tick order, at most MAX_DECISIONS
        self.decisions_dropped = 0
        # the latest PSN decision as `{tick, t, **BeamRecord.to_dict()}`; None until the first
        self.beam: dict[str, Any] | None = None

    def add(self, info: StepInfo, raw: np.ndarray, d: Decision) -> None:
        """One tick: `raw` the participant's control, `d` what the policy made of it."""
        s = info.state
        # the paper's 10-vector as Python floats (tolist: one list, no numpy scalars)
        x, y, z, yaw, pitch, roll, vx, vy, vz, yaw_rate = vehicle.paper_state(s).tolist()
        a = d.applied
        goal = d.goal
        phi = d.phi_zpd
        self.sink.add(
            SampleRow(
                trial_id=self.trial_id,
                tick=int(info.tick),
                t=float(info.t),
                x=x,
                y=y,
                z=z,
                yaw=yaw,
                pitch=pitch,
                roll=roll,
                vx=vx,
                vy=vy,
                vz=vz,
                yaw_rate=yaw_rate,
                steer_raw=float(raw[0]),
                throttle_raw=float(raw[1]),
                brake_raw=float(raw[2]),
                steer=float(a[0]),
                throttle=float(a[1]),
                brake=float(a[2]),
                alpha=float(d.alpha),
                phi_zpd=None if phi is None else float(phi),
                collision=bool(info.collision),
                candidate=None if d.candidate is None else int(d.candidate),
                goal_x=None if goal is None else float(goal[0]),
                goal_y=None if goal is None else float(goal[1]),
            )
        )
        if self._n < len(self._rows):
            self._rows[self._n] = (
                info.t,
                s[X],
                s[Y],
                s[YAW],
                s[VX],
                s[VY],
                s[YAW_RATE],
                s[STEER],
                a[0],
                a[1],
                a[2],
                float(info.collision),
            )
            self._n += 1
        beam = d.beam  # only on the tick of a new PSN beam search
        if beam is not None:
            self.beam = {"tick": int(info.tick), "t": float(info.t), **json_safe(beam.to_dict())}
            if len(self.decisions) < MAX_DECISIONS:
                self.decisions.append(self.beam)
            else:
                self.decisions_dropped += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded ticks, one array (copied) per name of `ARRAY_NAMES`."""
        r = self._rows[: self._n]
        return {k: r[:, i].copy() for i, k in enumerate(ARRAY_NAMES)}

    def kept_decisions(self) -> list[dict[str, Any]]:
        """The decisions kept, in tick order (a warning says how many more were not)."""
        if self.decisions_dropped:
            log.warning(
                "trial %s: %d PSN decisions beyond the first %d were not kept",
                self.trial_id,
                self.decisions_dropped,
                MAX_DECISIONS,
            )
        return list(self.decisions)


def json_safe(v: Any) -> Any:
    """Plain floats and lists, non-finite numbers as None: PostgreSQL's JSON has no NaN."""
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if isinstance(v, bool | int | str) or v is None:
        return v
    f = float(v)
    return f if math.isfinite(f) else None
