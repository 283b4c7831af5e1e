"""The Double-DQN learner and the cached expert (ddqn.py)."""

from __future__ import annotations

import json

import numpy as np
import torch

from server.learners.lunar.ddqn import DDQN, DDQNConfig, evaluate_greedy, load_q, q_network
from server.learners.lunar.student import numpy_q
from server.learners.lunar.study import EXPERT_PATH


def test_network_is_the_papers_three_layer_mlp_of_width_128() -> None:
    linears = [m for m in q_network() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(8, 128), (128, 128), (128, 4)]


def test_double_dqn_target_uses_online_argmax_and_target_value() -> None:
    """On one repeated transition, Q(s, a) converges to r + gamma * Q_target(s', argmax_online)."""
    torch.manual_seed(0)
    cfg = DDQNConfig(
        batch_size=8, learning_starts=0, train_every=1, target_every=10**9, lr=1e-2, buffer_size=8
    )
    agent = DDQN(cfg, seed=0)
    s, s2 = np.full((1, 8), 0.1, np.float32), np.full((1, 8), -0.2, np.float32)
    for _ in range(8):
        agent.buffer.add(s, np.array([1]), np.array([2.0]), s2, np.array([0.0]))
    with torch.no_grad():
        q_tgt = agent.q_target(torch.as_tensor(s2))[0]
    for _ in range(600):
        agent.update()
    with torch.no_grad():
        a_star = int(agent.q(torch.as_tensor(s2))[0].argmax())
        expected = 2.0 + cfg.gamma * float(q_tgt[a_star])
        got = float(agent.q(torch.as_tensor(s))[0, 1])
    assert abs(got - expected) < 0.05


def test_numpy_q_matches_torch_and_follows_updates() -> None:
    agent = DDQN(DDQNConfig(batch_size=4, learning_starts=0, train_every=1, buffer_size=16))
    q = numpy_q(agent.q)
    obs = np.random.default_rng(0).normal(size=(5, 8)).astype(np.float32)
    np.testing.assert_allclose(q(obs), agent.q_values(obs), atol=1e-5)
    agent.observe(obs[:4], np.array([0, 1, 2, 3]), np.ones(4), obs[1:], np.zeros(4))
    np.testing.assert_allclose(q(obs), agent.q_values(obs), atol=1e-5)


def test_cached_expert_lands() -> None:
    """The committed expert (under 1 MB) scores above 200 on unseen episodes."""
    assert EXPERT_PATH.stat().st_size < 1_000_000
    record = json.loads(EXPERT_PATH.with_suffix(".json").read_text())
    assert record["check_100_mean"] > 200
    returns = evaluate_greedy(load_q(EXPERT_PATH), 5, seed=4242)
    assert np.mean(returns) > 200
