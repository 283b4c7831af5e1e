"""`psnlab bench lunar`: environment steps per second of the LunarLander students.

Rows: the plain Double-DQN loop (one env, a torch forward per step, an update per step: the
~160 steps/s reference of DESIGN.md) against the study's student loop (4 envs per student, numpy
acting, an update per 4 env steps) without assistance and with PSN (B = 3, T = 3 beam at every
step, batched over the 4 episodes on their planning copies, `LanderBeam`). PSN's ablations
psn_w1_0 and psn_phi_shuffled cost what PSN costs; blended_matched what the unassisted loop
costs. Rates are per wall-clock second and per CPU second of the process
(the machine is shared: the CPU rate is what the code costs). Summary: `env_steps_per_s` (the
student loop, wall clock) and an estimate of the full 10-seed x 300-episode run: its training
env steps per method (mean per student in `results/lunar/results.csv` when a 300-episode run has
written them, else 80 k) at the CPU rates measured here, on 2 free cores. Evaluation rollouts
(greedy, no updates) come on top and are not in the estimate."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import torch

from server.bench.report import emit
from server.learners.lunar.ddqn import DDQN, ENV_ID, DDQNConfig, q_network
from server.learners.lunar.methods import METHODS, PSN_METHODS
from server.learners.lunar.student import Student, StudentConfig, limit_blas_threads

RESULTS = Path("results/lunar/results.csv")
ASSUMED_STEPS_PER_STUDENT = 80_000
SEEDS, EPISODES, WORKERS = 10, 300, 2


def plain_loop(steps: int) -> tuple[float, float]:
    """The textbook loop: one env, act with torch, one update per env step.
    Returns steps per wall second and per CPU second."""
    agent = DDQN(DDQNConfig(learning_starts=0, train_every=1), seed=0)
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=0)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        with torch.no_grad():
            q = agent.q(torch.as_tensor(obs[None], dtype=torch.float32))
        a = int(q.argmax()) if agent.rng.random() > 0.1 else int(agent.rng.integers(4))
        nxt, r, te, tr, _ = env.step(a)
        agent.observe(obs[None], np.array([a]), np.array([r]), nxt[None], np.array([float(te)]))
        obs = env.reset()[0] if te or tr else nxt
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)


def student_loop(method: str, episodes: int) -> tuple[float, float, int]:
    """The study's training loop for `episodes` episodes (updates from the first step)."""
    cfg = StudentConfig(ddqn=replace(DDQNConfig(), learning_starts=0))
    student = Student(method, 0, q_network(), cfg)  # an untrained "expert": same cost
    seeds = iter(range(10**6))
    t0, c0 = time.perf_counter(), time.process_time()
    eps = student.run(student.slots, seeds, episodes, assisted=True, learn=True)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    student.close()
    steps = sum(e.steps for e in eps)
    return steps / dt, steps / dc, steps


def main(json_out: bool = False) -> dict:
    torch.set_num_threads(1)
    limit_blas_threads(1)  # as the study's workers do
    rows = []
    plain, plain_cpu = plain_loop(2000)
    rows.append(
        {
            "loop": "plain DDQN (1 env, update every step)",
            "env_steps": 2000,
            "env_steps_per_s": plain,
            "env_steps_per_cpu_s": plain_cpu,
        }
    )
    rates, cpu_rates = {}, {}
    for method, episodes in (("none", 40), ("psn", 12)):
        rates[method], cpu_rates[method], steps = student_loop(method, episodes)
        rows.append(
            {
                "loop": f"student, {method} (4 envs, update every 4 steps)",
                "env_steps": steps,
                "env_steps_per_s": rates[method],
                "env_steps_per_cpu_s": cpu_rates[method],
            }
        )

    steps_per_student = {m: float(ASSUMED_STEPS_PER_STUDENT) for m in METHODS}
    source = "80k training steps per student (assumed)"
    if RESULTS.exists():
        done = pd.read_csv(RESULTS)
        done = done[done.episodes == EPISODES]
        if set(done.method) == set(METHODS):
            steps_per_student = done.groupby("method").env_steps.mean().to_dict()
            source = f"training steps per student in {RESULTS} ({done.seed.nunique()} seeds)"
    cpu_s = SEEDS * sum(
        n / cpu_rates["psn" if m in PSN_METHODS else "none"] for m, n in steps_per_student.items()
    )
    summary = {
        "env_steps_per_s": rates["none"],
        "env_steps_per_cpu_s": cpu_rates["none"],
        "env_steps_per_cpu_s_psn": cpu_rates["psn"],
        "env_steps_per_cpu_s_plain": plain_cpu,
        "speedup_vs_plain_cpu": cpu_rates["none"] / plain_cpu,
        "full_run_training_cpu_h": cpu_s / 3600.0,
        "full_run_wall_min_on_2_free_cores": cpu_s / WORKERS / 60.0,
        "full_run_estimate_from": source,
    }
    return emit("lunar", rows, summary, json_out)
