"""Closed loop in process: a noisy scripted novice collides less under `blended` and `psn` than
alone (`none`), over several seeded runs on the real simulation."""

from __future__ import annotations

import numpy as np

from server.assist.novice import NoisyNovice
from server.assist.params import AssistParams
from server.assist.policy import make_policy
from server.control.racing_expert import RacingExpert
from server.sim.racing import RacingTask
from server.sim.simulation import Simulation

SECONDS = 35.0  # the start, the fast T1-T2 sweeper and T3 at an over-driving novice's pace
SEEDS = (0, 1, 2)


def _collisions(mode: str, seed: int, sim: Simulation) -> int:
    novice = NoisyNovice(RacingExpert(AssistParams(speed_scale=1.15), line=seed % 5), seed=seed)
    policy = make_policy(mode, "racing", {"seed": seed})
    info = sim.reset()
    novice.reset(sim)
    policy.reset(sim)
    for _ in range(int(SECONDS / sim.dt)):
        d = policy.act(sim, novice.control(sim))
        assert 0.0 <= d.alpha <= 0.8
        info = sim.step(d.applied)
        if info.done:
            break
    policy.close()
    return info.collisions


def test_assistance_reduces_the_novices_collisions() -> None:
    sim = Simulation(RacingTask(), seed=0)
    counts = {m: [_collisions(m, s, sim) for s in SEEDS] for m in ("none", "blended", "psn")}
    none, blended, psn = (np.sum(counts[m]) for m in ("none", "blended", "psn"))
    assert none >= 2 * len(SEEDS), counts  # the novice alone does crash
    assert blended < none and psn < none, counts
    # in every seeded run, not one lucky run carrying the sum
    assert all(b < n for b, n in zip(counts["blended"], counts["none"], strict=True)), counts
    assert all(p < n for p, n in zip(counts["psn"], counts["none"], strict=True)), counts
    print("collisions per seed:", counts)
