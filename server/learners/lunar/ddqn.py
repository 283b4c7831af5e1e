"""Double DQN (van Hasselt et al. 2016) for LunarLander-v3: the expert and the students of the
paper's Section 4 ("a 3-layer MLP with hidden-layer size 128 ... learning rate of 0.001").

Reads top to bottom: hyperparameters, network, replay buffer, the agent (act, observe, update),
then the expert's training loop and its command line. The student loop (with assistance) lives in
`student.py` and uses the same `DDQN` agent.

Train (and cache) the expert:
    .venv/bin/python -m server.learners.lunar.ddqn --seed 1 --minutes 40 \
        --out server/learners/lunar/data/expert.pt
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

OBS_DIM = 8
N_ACTIONS = 4
ENV_ID = "LunarLander-v3"


# -- hyperparameters ---------------------------------------------------------------------------


@dataclass(frozen=True)
class DDQNConfig:
    hidden: int = 128  # paper: hidden-layer size 128
    lr: float = 1e-3  # paper: learning rate 0.001
    gamma: float = 0.99
    batch_size: int = 128
    buffer_size: int = 50_000
    learning_starts: int = 1_000  # env steps before the first update
    train_every: int = 4  # env steps per gradient update (CleanRL's train_frequency)
    target_every: int = 250  # gradient updates between hard copies to the target network
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 50_000  # linear decay over this many env steps
    grad_clip: float = 10.0


# -- network -----------------------------------------------------------------------------------


def q_network(hidden: int = 128) -> nn.Sequential:
    """The 3-layer MLP: 8 -> hidden -> hidden -> 4 Q-values."""
    return nn.Sequential(
        nn.Linear(OBS_DIM, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, N_ACTIONS),
    )


# -- replay buffer -----------------------------------------------------------------------------


class ReplayBuffer:
    """A ring buffer of transitions in preallocated numpy arrays."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.obs = np.zeros((size, OBS_DIM), np.float32)
        self.next_obs = np.zeros((size, OBS_DIM), np.float32)
        self.actions = np.zeros(size, np.int64)
        self.rewards = np.zeros(size, np.float32)
        self.terminated = np.zeros(size, np.float32)
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return self.size if self.full else self.pos

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Add a batch of N transitions (arrays with leading dimension N)."""
        idx = (self.pos + np.arange(len(actions))) % self.size
        self.obs[idx], self.next_obs[idx] = obs, next_obs
        self.actions[idx], self.rewards[idx], self.terminated[idx] = actions, rewards, terminated
        self.full = self.full or self.pos + len(actions) >= self.size
        self.pos = int((self.pos + len(actions)) % self.size)

    def sample(self, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(0, len(self), size=n)
        return (
            torch.from_numpy(self.obs[idx]),
            torch.from_numpy(self.actions[idx]),
            torch.from_numpy(self.rewards[idx]),
            torch.from_numpy(self.next_obs[idx]),
            torch.from_numpy(self.terminated[idx]),
        )


# -- agent -------------------------------------------------------------------------------------


class DDQN:
    """A Double-DQN learner. `observe` stores transitions and updates every `train_every` steps."""

    def __init__(self, cfg: DDQNConfig = DDQNConfig(), seed: int = 0) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        torch.manual_seed(seed)
        self.q = q_network(cfg.hidden)
        self.q_target = q_network(cfg.hidden)
        self.q_target.load_state_dict(self.q.state_dict())
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.buffer = ReplayBuffer(cfg.buffer_size)
        self.env_steps = 0
        self.updates = 0
        self._since_update = 0

    @torch.no_grad()
    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q(s, .) for a batch of observations (N, 8) -> (N, 4)."""
        return self.q(torch.as_tensor(np.asarray(obs, np.float32))).numpy()

    def epsilon(self) -> float:
        c = self.cfg
        frac = min(1.0, self.env_steps / c.eps_decay_steps)
        return c.eps_start + frac * (c.eps_end - c.eps_start)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Epsilon-greedy actions for a batch of observations (N, 8) -> (N,)."""
        greedy = self.q_values(obs).argmax(axis=1)
        explore = self.rng.random(len(greedy)) < self.epsilon()
        return np.where(explore, self.rng.integers(0, N_ACTIONS, len(greedy)), greedy)

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Store N transitions; run one gradient update per `train_every` env steps."""
        self.buffer.add(obs, actions, rewards, next_obs, terminated)
        self.env_steps += len(actions)
        self._since_update += len(actions)
        if self.env_steps < self.cfg.learning_starts:
            return
        while self._since_update >= self.cfg.train_every:
            self._since_update -= self.cfg.train_every
            self.update()

    def update(self) -> float:
        c = self.cfg
        obs, act, rew, nxt, term = self.buffer.sample(c.batch_size, self.rng)
        with torch.no_grad():
            # Double DQN: the online network picks a', the target network values it.
            a_next = self.q(nxt).argmax(dim=1, keepdim=True)
            q_next = self.q_target(nxt).gather(1, a_next).squeeze(1)
            target = rew + c.gamma * (1.0 - term) * q_next
        q_sa = self.q(obs).gather(1, act.unsqueeze(1)).squeeze(1)
        loss = nn.functional.smooth_l1_loss(q_sa, target)
        self.opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), c.grad_clip)
        self.opt.step()
        self.updates += 1
        if self.updates % c.target_every == 0:
            self.q_target.load_state_dict(self.q.state_dict())
        return float(loss.detach())


def load_q(path: Path, hidden: int = 128) -> nn.Sequential:
    """A frozen Q-network from a saved state dict (e.g. the cached expert)."""
    net = q_network(hidden)
    net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net


# -- the expert's training loop ----------------------------------------------------------------


def evaluate_greedy(q: nn.Module, episodes: int, seed: int) -> list[float]:
    """Greedy returns of `q` on `episodes` fresh episodes (reset seeds seed, seed+1, ...)."""
    env = gym.make(ENV_ID)
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        done, total = False, 0.0
        while not done:
            with torch.no_grad():
                a = int(q(torch.as_tensor(obs[None], dtype=torch.float32)).argmax())
            obs, r, term, trunc, _ = env.step(a)
            total += float(r)
            done = term or trunc
        returns.append(total)
    env.close()
    return returns


def train_expert(
    seed: int,
    out: Path,
    minutes: float,
    max_steps: int = 600_000,
    n_envs: int = 4,
    target_return: float = 230.0,
    eval_every: int = 20_000,
    log: Path | None = None,
) -> dict:
    """Train a Double-DQN expert until its greedy mean return over 20 evaluation episodes
    exceeds `target_return` (or the step / time budget runs out); keep the best checkpoint."""
    torch.set_num_threads(1)
    agent = DDQN(DDQNConfig(), seed=seed)
    envs = [gym.make(ENV_ID) for _ in range(n_envs)]
    obs = np.stack([e.reset(seed=seed * 1000 + i)[0] for i, e in enumerate(envs)])
    t0, next_eval, best, episodes = time.time(), eval_every, -np.inf, 0
    ep_ret = np.zeros(n_envs)
    recent: list[float] = []
    record: dict = {"seed": seed, "config": asdict(agent.cfg), "evals": []}

    def say(msg: str) -> None:
        line = f"[{time.time() - t0:7.1f}s] {msg}"
        print(line, flush=True)
        if log:
            with log.open("a") as f:
                f.write(line + "\n")

    while agent.env_steps < max_steps and time.time() - t0 < minutes * 60:
        actions = agent.act(obs)
        nxt, rew, term = np.empty_like(obs), np.empty(n_envs), np.empty(n_envs)
        done = np.zeros(n_envs, bool)
        for i, e in enumerate(envs):
            o, r, te, tr, _ = e.step(int(actions[i]))
            nxt[i], rew[i], term[i], done[i] = o, r, te, te or tr
            ep_ret[i] += r
            if done[i]:
                episodes += 1
                recent = (recent + [ep_ret[i]])[-50:]
                ep_ret[i] = 0.0
        agent.observe(obs, actions, rew, nxt, term)
        obs = nxt.copy()
        # reset finished envs after storing the final transition
        for i in np.flatnonzero(done).tolist():
            obs[i] = envs[i].reset()[0]
        if agent.env_steps >= next_eval:
            next_eval += eval_every
            rets = evaluate_greedy(agent.q, 20, seed=10_000 + agent.env_steps)
            mean = float(np.mean(rets))
            record["evals"].append({"env_steps": agent.env_steps, "mean_return": mean})
            say(
                f"steps {agent.env_steps} episodes {episodes} eps {agent.epsilon():.2f} "
                f"train50 {np.mean(recent):.1f} greedy20 {mean:.1f}"
            )
            if mean > best:
                best = mean
                torch.save(agent.q.state_dict(), out)
                record.update(best_env_steps=agent.env_steps, best_mean_return=mean)
            if mean > target_return:
                break
    record.update(total_env_steps=agent.env_steps, wall_s=time.time() - t0)
    if best > -np.inf:  # an independent check of the saved weights on 100 unseen episodes
        rets = evaluate_greedy(load_q(out), 100, seed=900_000)
        record.update(check_100_mean=float(np.mean(rets)), check_100_min=float(np.min(rets)))
        say(f"saved {out}: check on 100 episodes mean {np.mean(rets):.1f}")
    out.with_suffix(".json").write_text(json.dumps(record, indent=1))
    return record


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="Train the cached Double-DQN LunarLander expert.")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--minutes", type=float, default=40.0)
    ap.add_argument("--max-steps", type=int, default=600_000)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "data" / "expert.pt")
    ap.add_argument("--log", type=Path, default=None)
    a = ap.parse_args()
    train_expert(a.seed, a.out, a.minutes, a.max_steps, log=a.log)
