"""blended_matched on the real racing simulation and expert: blended (Eq. 1, the very same
`act`) at an alpha drawn from the protocol's alpha_samples, anew every replan_s of simulated
time and only then, replayed exactly from the trial's seed; and its parameters refused when
they are missing or out of range."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from server.assist.blending import blend_continuous
from server.assist.params import AssistParams
from server.assist.policy import BlendedPolicy, MatchedBlendedPolicy, make_policy
from server.control.racing_expert import RacingExpert
from server.sim.racing import RacingTask
from server.sim.simulation import Simulation
from server.sim.vehicle import clamp_control

SAMPLES = (0.05, 0.2, 0.35, 0.5, 0.65, 0.8, 0.95)
USER = np.array([0.3, 0.6, 0.0])
START = {"s": 400.0, "speed": 20.0}


@pytest.fixture(scope="module")
def sim() -> Iterator[Simulation]:
    s = Simulation(RacingTask(), seed=0)
    yield s
    s.close()


def drive(
    sim: Simulation, trial: int, ticks: int = 300, **params: object
) -> tuple[list[float], list[np.ndarray], list[np.ndarray]]:
    """alpha, applied control and the expert's control (an independent RacingExpert on the
    same states) of every tick of one trial, the simulation reset with the seed `trial` (as
    the runner resets it with the trial's id)."""
    p = AssistParams(alpha_samples=SAMPLES, **params)  # type: ignore[arg-type]
    pol = make_policy("blended_matched", sim.task, p)
    ref = RacingExpert(p)
    sim.reset(seed=trial, options=START)
    pol.reset(sim)
    ref.reset(sim)
    alphas, applied, expert = [], [], []
    for _ in range(ticks):
        d = pol.act(sim, USER)
        alphas.append(d.alpha)
        applied.append(d.applied)
        expert.append(ref.control(sim))
        sim.step(d.applied)
    pol.close()
    return alphas, applied, expert


def test_alpha_is_drawn_from_the_samples_at_replan_boundaries_only(sim: Simulation) -> None:
    for replan_s, every in ((0.5, 30), (0.25, 15)):
        alphas, _, _ = drive(sim, trial=3, replan_s=replan_s)
        assert set(alphas) <= set(SAMPLES)
        changes = [k for k in range(1, len(alphas)) if alphas[k] != alphas[k - 1]]
        assert changes and all(k % every == 0 for k in changes)  # never between boundaries
        # each interval's alpha is one draw: constant over its ticks
        blocks = np.asarray(alphas).reshape(-1, every)
        assert (blocks == blocks[:, :1]).all()
        assert len(set(blocks[:, 0])) >= 3  # it does vary over the trial


def test_a_trial_replays_exactly_from_its_seed(sim: Simulation) -> None:
    first, _, _ = drive(sim, trial=7, ticks=240)
    again, _, _ = drive(sim, trial=7, ticks=240)
    assert first == again
    # another trial (its reset seed) or another protocol seed draws another sequence
    assert drive(sim, trial=8, ticks=240)[0] != first
    assert drive(sim, trial=7, ticks=240, seed=1)[0] != first


def test_the_applied_control_is_blended_by_eq_1_at_the_drawn_alpha(sim: Simulation) -> None:
    # one blending path: blended_matched inherits blended's act and only chooses the alpha
    assert MatchedBlendedPolicy.act is BlendedPolicy.act
    alphas, applied, expert = drive(sim, trial=5, ticks=120)
    for a, u, e in zip(alphas, applied, expert, strict=True):
        np.testing.assert_allclose(u, clamp_control(blend_continuous(USER, e, a)), atol=1e-12)


def test_without_samples_it_does_not_start() -> None:
    with pytest.raises(ValueError, match="alpha_samples"):
        make_policy("blended_matched", "racing", {})


@pytest.mark.parametrize(
    ("samples", "message"),
    [
        ([], "alpha_samples must not be empty"),
        ([0.2, 1.2], r"alpha_samples must each be in \[0, 1\], not 1.2"),
        ([-0.1], r"alpha_samples must each be in \[0, 1\]"),
        ([float("nan")], "alpha_samples must hold finite numbers"),
        ([True], "alpha_samples must hold finite numbers"),
        ("0.5", "alpha_samples must be a list"),
    ],
)
def test_assist_params_refuse_bad_samples(samples: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        AssistParams(alpha_samples=samples)  # type: ignore[arg-type]


def test_samples_are_kept_as_a_tuple() -> None:
    p = AssistParams.from_dict({"alpha_samples": [0, 0.25, 1]})
    assert p.alpha_samples == (0.0, 0.25, 1.0) and isinstance(p.alpha_samples, tuple)
    assert hash(p) == hash(AssistParams(alpha_samples=(0.0, 0.25, 1.0)))
    assert AssistParams.from_dict(p.to_dict()) == p
