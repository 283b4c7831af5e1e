"""Closed loop in process: a noisy scripted novice collides less under `blended` and `psn` than
alone (`none`), over several seeded runs on the real simulation with the shipped phi_zpd."""

from __future__ import annotations

import numpy as np
import pytest

from server.assist.params import AssistParams
from server.assist.policy import make_policy
from server.control.racing_expert import RacingExpert
from server.sim.racing import RacingTask
from server.sim.simulation import Simulation
from tests.support.novice import NoisyNovice

SECONDS = 35.0  # the start, the fast T1-T2 sweeper and T3 at an over-driving novice's pace
SEEDS = (0, 1, 2)


def _run(mode: str, seed: int, sim: Simulation, **params: object) -> tuple[int, float]:
    """Collisions of one seeded run and the mean alpha the policy applied."""
    novice = NoisyNovice(RacingExpert(AssistParams(speed_scale=1.15), line=seed % 5), seed=seed)
    policy = make_policy(mode, "racing", {"seed": seed, **params})
    info = sim.reset()
    novice.reset(sim)
    policy.reset(sim)
    alphas = []
    for _ in range(int(SECONDS / sim.dt)):
        d = policy.act(sim, novice.control(sim))
        assert 0.0 <= d.alpha <= 0.8
        alphas.append(d.alpha)
        info = sim.step(d.applied)
        if info.done:
            break
    policy.close()
    return info.collisions, float(np.mean(alphas))


def test_assistance_reduces_the_novices_collisions() -> None:
    """blended, and PSN's nudging at the full alpha, keep the novice off the barriers in every
    seeded run; PSN as shipped (alpha' = alpha (1 - phi_zpd), Algorithm 1 line 13, with the
    default phi_zpd) helps less where phi says the state is learnable, and still collides less
    than the novice alone over the runs."""
    sim = Simulation(RacingTask(), seed=0)
    runs = {
        "none": [_run("none", s, sim) for s in SEEDS],
        "blended": [_run("blended", s, sim) for s in SEEDS],
        "psn_full_alpha": [_run("psn", s, sim, adaptive_alpha=False) for s in SEEDS],
        "psn": [_run("psn", s, sim) for s in SEEDS],
    }
    counts = {m: [c for c, _ in r] for m, r in runs.items()}
    none = counts["none"]
    assert sum(none) >= 2 * len(SEEDS), counts  # the novice alone does crash
    # in every seeded run, not one lucky run carrying the sum
    for mode in ("blended", "psn_full_alpha"):
        assert all(c < n for c, n in zip(counts[mode], none, strict=True)), (mode, counts)
    assert sum(counts["psn"]) < sum(none), counts
    assert all(a == pytest.approx(0.8) for _, a in runs["psn_full_alpha"])
    assert all(a < 0.8 for _, a in runs["psn"])  # the adaptive alpha did give way
    print("collisions per seed:", counts)
