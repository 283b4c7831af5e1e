"""The alpha samples shipped in study_protocols/racing_matched.yaml, measured offline
(`.venv/bin/python scripts/matched_alpha_offline.py [--drivers 8] [--quantiles 21]`).

A lab measures its blended_matched arm's samples on its own pilot with `psnlab matched-alpha`.
The shipped example needs numbers before any pilot has run, so this computes the same quantity
without a server: fresh novices from the synthetic driver population
(`server/learners/driver.py:make_driver`, seeds 0 .. drivers-1) each drive one lap of
racing_matched.yaml's track under its `assist.psn` with the shipped racing estimator, in a local
Simulation (`server/learners/offline.py:drive`, the bots' perception), and every tick's applied
alpha' (`Decision.alpha`, alpha (1 - phi(s)), Algorithm 1, line 13) is pooled; the quantiles are
`server/study/matched_alpha.py`'s, as the command computes them. For comparison it prints
alpha (1 - phi) at the 5 expert laps' states (20 Hz, their speed), which a faster driver would
see. Seeded: the same numbers every run."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from server.assist.base import Decision
from server.assist.policy import make_policy
from server.assist.zpd import load_default
from server.learners.driver import make_driver
from server.learners.offline import drive
from server.sim import make_task
from server.sim.simulation import Simulation
from server.study.matched_alpha import describe_levels, quantile_samples, yaml_snippet
from server.study.protocol import load_protocol

PROTOCOL = Path(__file__).resolve().parents[1] / "study_protocols" / "racing_matched.yaml"


class Recording:
    """The policy, keeping each tick's applied alpha."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.alphas: list[float] = []

    def reset(self, sim: Any) -> None:
        self.policy.reset(sim)

    def act(self, sim: Any, user_control: np.ndarray) -> Decision:
        d = self.policy.act(sim, user_control)
        self.alphas.append(d.alpha)
        return d


def novices(drivers: int) -> tuple[np.ndarray, list[str]]:
    protocol, _ = load_protocol(PROTOCOL)
    task = make_task("racing", **protocol.task_kwargs())
    sim = Simulation(task, seed=0)
    alphas, lines = [], []
    for seed in range(drivers):
        driver = make_driver("racing", task, np.random.default_rng(seed))
        rec = Recording(make_policy("psn", task, protocol.assist.psn))
        res = drive(sim, driver, rec, time_limit=protocol.trial.time_limit_s, seed=seed)
        a = np.asarray(rec.alphas)
        alphas.append(a)
        lines.append(
            f"  novice {seed}: {res.t:6.1f} s, laps {res.outcome.get('laps')}, "
            f"{res.collisions} collisions, {a.size} ticks, mean alpha' {a.mean():.3f}"
        )
    return np.concatenate(alphas), lines


def expert_laps(alpha: float) -> np.ndarray:
    task = make_task("racing")
    est = load_default("racing")
    out = []
    for lap in task.expert_trajectories:  # t, x, y, speed, yaw, ...
        s = np.zeros((len(lap), 7))
        s[:, 0], s[:, 1], s[:, 2], s[:, 3] = lap[:, 1], lap[:, 2], lap[:, 4], lap[:, 3]
        out.append(alpha * (1.0 - est(s)))
    return np.concatenate(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drivers", type=int, default=8)
    ap.add_argument("--quantiles", type=int, default=21)
    args = ap.parse_args()
    protocol, _ = load_protocol(PROTOCOL)
    a, lines = novices(args.drivers)
    print("\n".join(lines))
    ex = expert_laps(protocol.assist.psn.alpha)
    print(
        f"expert laps: {ex.size} states, mean alpha (1 - phi) {ex.mean():.3f}; "
        f"quantiles {list(quantile_samples(ex, args.quantiles))}"
    )
    print(
        f"# PSN's applied alpha' over {a.size} ticks of {args.drivers} simulated novices' "
        f"laps: mean {a.mean():.3f}; alpha_samples = its {describe_levels(args.quantiles)}"
    )
    print(yaml_snippet(quantile_samples(a, args.quantiles)), end="")


if __name__ == "__main__":
    main()
