"""`psnlab bench lunar`: environment steps per second of the LunarLander students.

Rows: the plain Double-DQN loop (one env, a torch forward per step, an update per step: the
~160 steps/s reference of DESIGN.md) against the study's student loop (4 envs per student, numpy
acting, an update per 4 env steps) without assistance and with PSN (B = 3, T = 3 beam on the
planning copy at every step). Summary: `env_steps_per_s` (the student loop) and an estimate of
the full 10-seed x 300-episode run's wall time on 2 workers — from the per-student wall times in
`results/lunar/results.csv` when a 300-episode run has written them, else from the rates measured
here and 80 k env steps per student (what no-assistance students took here)."""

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
from server.learners.lunar.methods import METHODS
from server.learners.lunar.student import Student, StudentConfig

RESULTS = Path("results/lunar/results.csv")
ASSUMED_STEPS_PER_STUDENT = 80_000
SEEDS, EPISODES, WORKERS = 10, 300, 2


def plain_loop(steps: int) -> float:
    """The textbook loop: one env, act with torch, one update per env step. Returns steps/s."""
    agent = DDQN(DDQNConfig(learning_starts=0, train_every=1), seed=0)
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        with torch.no_grad():
            q = agent.q(torch.as_tensor(obs[None], dtype=torch.float32))
        a = int(q.argmax()) if agent.rng.random() > 0.1 else int(agent.rng.integers(4))
        nxt, r, te, tr, _ = env.step(a)
        agent.observe(obs[None], np.array([a]), np.array([r]), nxt[None], np.array([float(te)]))
        obs = env.reset()[0] if te or tr else nxt
    return steps / (time.perf_counter() - t0)


def student_loop(method: str, episodes: int) -> tuple[float, int]:
    """The study's training loop for `episodes` episodes (updates from the first step)."""
    cfg = StudentConfig(ddqn=replace(DDQNConfig(), learning_starts=0))
    student = Student(method, 0, q_network(), cfg)  # an untrained "expert": same cost
    seeds = iter(range(10**6))
    t0 = time.perf_counter()
    eps = student.run(student.slots, seeds, episodes, assisted=True, learn=True)
    dt = time.perf_counter() - t0
    student.close()
    steps = sum(e.steps for e in eps)
    return steps / dt, steps


def main(json_out: bool = False) -> dict:
    torch.set_num_threads(1)
    rows = []
    plain = plain_loop(2000)
    rows.append({"loop": "plain DDQN (1 env, update every step)", "env_steps": 2000,
                 "env_steps_per_s": plain})
    rates = {}
    for method, episodes in (("none", 40), ("psn", 12)):
        rate, steps = student_loop(method, episodes)
        rates[method] = rate
        rows.append({"loop": f"student, {method} (4 envs, update every 4 steps)",
                     "env_steps": steps, "env_steps_per_s": rate})

    source = "measured rates x 80k steps/student"
    per_seed = sum(ASSUMED_STEPS_PER_STUDENT / rates["psn" if m == "psn" else "none"]
                   for m in METHODS)
    if RESULTS.exists():
        done = pd.read_csv(RESULTS)
        done = done[done.episodes == EPISODES]
        if set(done.method) == set(METHODS):
            per_seed = float(done.groupby("method").wall_s.mean().sum())
            source = f"{RESULTS} ({done.seed.nunique()} seeds done)"
    summary = {
        "env_steps_per_s": rates["none"],
        "env_steps_per_s_psn": rates["psn"],
        "env_steps_per_s_plain": plain,
        "speedup_vs_plain": rates["none"] / plain,
        "full_run_wall_min_estimate": SEEDS * per_seed / WORKERS / 60.0,
        "full_run_estimate_from": source,
    }
    return emit("lunar", rows, summary, json_out)
