"""The policy interface on the real simulation: none, blended (Eq. 1) and psn (Alg. 1)."""

from __future__ import annotations

import numpy as np
import pytest

from server.assist.params import AssistParams
from server.assist.policy import make_policy
from server.assist.zpd import load_default
from server.control.racing_expert import RacingExpert
from server.sim.parking import ParkingTask
from server.sim.racing import RacingTask
from server.sim.simulation import Simulation

USER = np.array([0.4, 0.3, 0.0])


@pytest.fixture(scope="module")
def racing_sim() -> Simulation:
    sim = Simulation(RacingTask(), seed=0)
    sim.reset(options={"s": 400.0, "speed": 30.0})
    return sim


def test_none_passes_the_user_through(racing_sim: Simulation) -> None:
    pol = make_policy("none", "racing", {})
    pol.reset(racing_sim)
    d = pol.act(racing_sim, np.array([2.0, 0.5, np.nan]))
    np.testing.assert_allclose(d.applied, [1.0, 0.5, 0.0])  # clamped, NaN -> 0
    assert d.alpha == 0.0 and d.candidate is None
    assert 0.0 <= d.phi_zpd <= 1.0  # reported for analysis in every mode


def test_blended_endpoints_on_the_real_expert(racing_sim: Simulation) -> None:
    user_only = make_policy("blended", "racing", {"alpha": 0.0})
    user_only.reset(racing_sim)
    np.testing.assert_allclose(user_only.act(racing_sim, USER).applied, USER)
    expert_only = make_policy("blended", racing_sim.task, AssistParams(alpha=1.0))
    expert_only.reset(racing_sim)
    ref = RacingExpert(AssistParams())
    ref.reset(racing_sim)
    np.testing.assert_allclose(expert_only.act(racing_sim, USER).applied, ref.control(racing_sim))


def test_psn_racing_uses_adaptive_alpha_and_picks_a_candidate(racing_sim: Simulation) -> None:
    pol = make_policy("psn", "racing", {})
    pol.reset(racing_sim)
    d = pol.act(racing_sim, USER)
    phi = float(load_default("racing")(racing_sim.state[None, :])[0])
    assert d.phi_zpd == pytest.approx(phi)
    assert d.alpha == pytest.approx(0.8 * (1.0 - phi))  # Algorithm 1, line 13
    assert d.candidate in range(5) and d.goal is not None
    assert pol.last_scores is not None
    assert d.candidate == int(np.argmax(pol.last_scores))  # Eq. 2: argmax J


def test_psn_racing_steers_for_a_planted_learnable_line_and_else_the_shortest() -> None:
    """Eq. 2 on the real beam: with phi = 1 only around another expert lap through one corner,
    PSN chooses that lap on the approach; with phi = 0 everywhere, the shortest route."""
    from server.bench.nudge import PlantedZPD, racing_region

    task = RacingTask()
    inside, s0, lap = racing_region(task)
    sim = Simulation(task, seed=0)
    pol = make_policy("psn", task, {})
    for phi, expect in ((PlantedZPD(inside), "planted"), (lambda s: np.zeros(len(s)), "short")):
        pol.phi_zpd = phi
        sim.reset(options={"s": (s0 - 30.0) % task.track.length, "speed": 25.0})
        pol.reset(sim)
        beam = pol.act(sim, np.zeros(3)).beam
        assert beam is not None and len(beam.j) == 5
        if expect == "planted":
            assert beam.chosen_id == lap and beam.phi_mean[lap] > max(
                p for i, p in enumerate(beam.phi_mean) if i != lap
            )
        else:
            assert beam.chosen == int(np.argmax(beam.reward)) and max(beam.reward) == 1.0
    sim.close()


def test_psn_parking_goes_for_the_most_learnable_of_its_sampled_candidates() -> None:
    task = ParkingTask()
    sim = Simulation(task, seed=0)
    phi = load_default("parking")(task.parking_start_candidates)
    pol = make_policy("psn", "parking", {"nmpc_sync": True})
    beams, chosen = set(), set()
    for seed in range(6):
        sim.reset(seed=seed)
        pol.reset(sim)
        sampled = pol.sampled
        assert len(set(sampled.tolist())) == 8  # B = 8 distinct cells of the region
        assert pol.candidate == int(sampled[np.argmax(phi[sampled])])  # Eq. 2, R constant
        d = pol.act(sim, np.zeros(3))
        goal = task.parking_start_candidates[pol.candidate]
        assert d.goal == pytest.approx((goal[0], goal[1]))
        assert d.beam is not None and d.beam.chosen_id == pol.candidate
        assert pol.act(sim, np.zeros(3)).beam is None  # one record per decision
        beams.add(tuple(sampled.tolist()))
        chosen.add(pol.candidate)
    assert len(beams) == 6  # every attempt samples its own beam
    pol.close()


def test_bad_modes_and_params_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown assistance mode"):
        make_policy("autopilot", "racing", {})
    with pytest.raises(ValueError, match="unknown task"):
        make_policy("none", "chess", {})
    with pytest.raises(ValueError):
        make_policy("psn", "racing", {"w1": 2.0})
    with pytest.raises(ValueError, match="resolved"):
        make_policy("psn", "racing", {"estimator": "3"})
