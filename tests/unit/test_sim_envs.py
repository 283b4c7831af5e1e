"""gymnasium environments pass the env checker and are reproducible."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from server.sim.envs import ParkingEnv, RacingEnv


@pytest.mark.parametrize("env_cls", [RacingEnv, ParkingEnv])
def test_env_checker_passes(env_cls: type) -> None:
    env = env_cls()
    check_env(env, skip_render_check=True)
    env.close()


def test_racing_env_rewards_progress_and_reproduces() -> None:
    env = RacingEnv()
    obs_a, _ = env.reset(seed=4)
    total, trace = 0.0, []
    for _ in range(300):
        obs, r, term, trunc, info = env.step(np.array([0.0, 1.0, 0.0], np.float32))
        total += r
        trace.append(obs)
    obs_b, _ = env.reset(seed=4)
    again = [env.step(np.array([0.0, 1.0, 0.0], np.float32))[0] for _ in range(300)]
    env.close()
    assert np.array_equal(obs_a, obs_b) and np.array_equal(np.array(trace), np.array(again))
    assert total > 0.5  # over 50 m of track progress in 5 s
    assert not term and not trunc
