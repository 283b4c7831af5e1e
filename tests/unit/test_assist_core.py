"""The equations of Sections 3-4: Eq. 1 blending, adaptive alpha, Eq. 2 scoring and selection,
the phi_zpd estimators' normalisation, and the discrete PSN beam search."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server.assist.blending import blend_continuous, mixture_probs
from server.assist.params import AssistParams
from server.assist.psn_core import adaptive_alpha, normalise_rewards, score_j, select_beam
from server.assist.psn_discrete import DiscretePSNParams, psn_discrete_action, softmax
from server.assist.zpd import MLPZPD, LinearZPD, TableZPD, from_dict


def test_adaptive_alpha_is_alpha_times_one_minus_phi() -> None:
    phi = np.array([0.0, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(adaptive_alpha(0.8, phi), 0.8 * (1 - phi))
    assert adaptive_alpha(0.8, 1.0) == 0.0
    assert adaptive_alpha(0.8, 0.0) == pytest.approx(0.8)


def test_blending_endpoints_and_midpoint() -> None:
    user, expert = np.array([-1.0, 0.2, 0.0]), np.array([0.5, 0.9, 0.3])
    np.testing.assert_allclose(blend_continuous(user, expert, 0.0), user)
    np.testing.assert_allclose(blend_continuous(user, expert, 1.0), expert)
    np.testing.assert_allclose(blend_continuous(user, expert, 0.8), 0.8 * expert + 0.2 * user)
    p = mixture_probs(np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 0.25)
    np.testing.assert_allclose(p, [0.25, 0, 0.75])


def test_psn_picks_highest_j_in_a_constructed_beam() -> None:
    phi = np.array([[0.9, 0.9, 0.9], [0.1, 0.1, 0.1], [0.5, 0.6, 0.7]])
    reward = np.array([0.0, 1.0, 0.5])
    # J = 0.5 * mean phi + 0.5 * R: 0.45, 0.55, 0.55 -> the first of the tie, candidate 1
    np.testing.assert_allclose(score_j(phi, reward, 0.5, 0.5), [0.45, 0.55, 0.55])
    assert select_beam(phi, reward, 0.5, 0.5) == 1
    assert select_beam(phi, reward, 1.0, 0.0) == 0  # learnability only
    assert select_beam(phi, reward, 0.0, 1.0) == 1  # reward only


def test_reward_normalisation() -> None:
    np.testing.assert_allclose(normalise_rewards(np.array([2.0, 4.0, 3.0])), [0, 1, 0.5])
    np.testing.assert_allclose(normalise_rewards(np.array([1.0, 1.0])), [0, 0])
    np.testing.assert_allclose(normalise_rewards(np.array([1.0, 2.0]), "ratio"), [0.5, 1])
    with pytest.raises(ValueError):
        normalise_rewards(np.array([1.0]), "bogus")


def _racing_like_data(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """States along a line x in [0, 200]; assistance helps only for x in [100, 200]."""
    n = 600
    s = np.zeros((n, 7))
    s[:, 0] = rng.uniform(0, 200, n)
    s[:, 1] = rng.normal(0, 2, n)
    s[:, 3] = rng.uniform(10, 40, n)
    helps = (s[:, 0] > 100).astype(float)
    base = -s[:, 3] * 0.1
    sa, ua = s[: n // 2], s[n // 2 :]
    r_sa = base[: n // 2] + 5.0 * helps[: n // 2] + rng.normal(0, 0.1, n // 2)
    r_ua = base[n // 2 :] + rng.normal(0, 0.1, n - n // 2)
    return sa, r_sa, ua, r_ua


@pytest.mark.parametrize("kind", ["linear", "table", "mlp"])
def test_phi_in_unit_interval_and_lowest_where_returns_are_equal(kind: str) -> None:
    rng = np.random.default_rng(0)
    sa, r_sa, ua, r_ua = _racing_like_data(rng)
    est = {
        "linear": lambda: LinearZPD(),
        "table": lambda: TableZPD([np.linspace(0, 200, 11), np.linspace(-10, 10, 3)], (0, 1)),
        "mlp": lambda: MLPZPD(epochs=150, lr=2e-2),
    }[kind]()
    est.fit(sa, r_sa, ua, r_ua)
    probe = np.zeros((400, 7))
    probe[:, 0] = np.linspace(-300, 500, 400)  # far outside the data too
    probe[:, 3] = 25.0
    phi = est(probe)
    assert phi.shape == (400,)
    assert np.all((phi >= 0) & (phi <= 1))
    equal, helps = (
        probe[(probe[:, 0] > 10) & (probe[:, 0] < 80)],
        probe[(probe[:, 0] > 120) & (probe[:, 0] < 190)],
    )
    # where assisted and unassisted returns agree, phi is (near) the lowest value it takes
    assert est(equal).mean() < 0.15
    assert est(helps).mean() > 0.6
    # storage round trip: through JSON, same outputs
    again = from_dict(json.loads(json.dumps(est.to_dict())))
    np.testing.assert_allclose(again(probe), phi, atol=1e-9)


def test_racing_phi_tells_lines_and_headings_apart_at_the_same_place() -> None:
    """Track-frame features: where assistance pays only on the left half of the track and when
    pointing into the corner, phi says so at the same position along the lap."""
    from server.sim.track import psn_park

    tr = psn_park()
    rng = np.random.default_rng(1)
    n = 20000
    i = rng.integers(0, tr.n, n)
    u = rng.uniform(-0.9, 0.9, n)
    psi = rng.normal(0, 0.15, n)
    s = np.zeros((n, 7))
    s[:, :2] = tr.centerline[i] + tr.normal_left[i] * (u * 6.0)[:, None]
    s[:, 2] = tr.heading[i] + psi
    s[:, 3] = rng.uniform(15, 40, n)
    zone = (tr.s[i] > 600) & (tr.s[i] < 800)
    helps = zone & (u > 0.2) & (psi > 0)
    half = n // 2
    r = rng.normal(0, 0.1, n) + 5.0 * helps
    est = LinearZPD().fit(s[:half], r[:half], s[half:], r[half:] - 5.0 * helps[half:])

    def probe(uu: float, pp: float) -> float:
        k = (tr.s > 650) & (tr.s < 750)
        st = np.zeros((int(k.sum()), 7))
        st[:, :2] = tr.centerline[k] + tr.normal_left[k] * uu * 6.0
        st[:, 2] = tr.heading[k] + pp
        st[:, 3] = 25.0
        return float(est(st).mean())

    assert probe(0.6, 0.2) > probe(-0.6, 0.2) + 0.3  # the lateral offset matters
    assert probe(0.6, 0.2) > probe(0.6, -0.2) + 0.2  # and the heading relative to the track
    with pytest.raises(ValueError, match="retrain"):  # an artifact of the old features
        from_dict(
            {
                "kind": "linear",
                "scale": 1.0,
                "centres": [[0, 0]],
                "width": 1.0,
                "ridge": 0.01,
                "v_scale": 1.0,
                "w_sa": [0.0],
                "w_ua": [0.0],
            }
        )


def test_racing_phi_of_one_state_is_the_batch_s_value_and_follows_a_refit() -> None:
    """`LinearZPD.phi_one` (once a tick, for alpha') keeps buffers between calls: it must give
    what the batch gives for every state, clipped ones included, and use the newest weights."""
    from server.sim.track import psn_park

    tr = psn_park()
    rng = np.random.default_rng(2)
    n = 400
    i = rng.integers(0, tr.n, n)
    s = np.zeros((n, 7))
    s[:, :2] = tr.centerline[i] + tr.normal_left[i] * rng.uniform(-8, 8, n)[:, None]
    s[:, 2] = tr.heading[i] + rng.normal(0, 0.3, n)
    s[:, 3] = rng.uniform(0, 45, n)
    r = rng.normal(0, 1.0, n) + 3.0 * (s[:, 3] > 25)
    est = LinearZPD().fit(s[:200], r[:200], s[200:], r[200:] * 0.2)
    batch = est(s)
    assert (batch == 0.0).any() and (batch == 1.0).any()  # states clipped at both ends
    for _ in range(2):
        batch = est(s)
        assert ((batch > 0.0) & (batch < 1.0)).any()
        one = np.array([est.phi_one(row) for row in s])
        np.testing.assert_allclose(one, batch, rtol=0, atol=1e-12)
        est.fit(s[:200], -r[:200], s[200:], r[200:])  # other weights: phi_one must follow


def test_equal_returns_give_exactly_zero_in_the_table() -> None:
    est = TableZPD([np.array([0.0, 1.0, 2.0])], (0,))
    s = np.array([[0.5], [1.5]])
    est.fit(s, np.array([-10.0, -5.0]), s, np.array([-10.0, -9.0]))
    np.testing.assert_allclose(est(s), [0.0, 1.0])


def test_estimators_reject_bad_input() -> None:
    with pytest.raises(ValueError):
        LinearZPD().fit(np.zeros((3, 7)), np.zeros(2), np.zeros((3, 7)), np.zeros(3))
    with pytest.raises(ValueError):
        MLPZPD().fit(np.zeros((0, 4)), np.zeros(0), np.zeros((3, 4)), np.zeros(3))
    with pytest.raises(ValueError):
        from_dict({"kind": "nope"})
    with pytest.raises(RuntimeError):
        LinearZPD()(np.zeros((1, 7)))


def test_params_defaults_are_the_papers_and_typos_are_errors() -> None:
    p = AssistParams()
    assert (p.alpha, p.w1, p.w2) == (0.8, 0.5, 0.5)
    assert p.beam_for("racing") == 5 and p.beam_for("parking") == 8
    assert p.nmpc_every == 8
    with pytest.raises(ValueError, match="alpah"):
        AssistParams.from_dict({"alpah": 0.5})
    for bad in ({"alpha": 1.5}, {"alpha": float("nan")}, {"beam": 0}, {"nmpc_every": 2.5}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            AssistParams.from_dict(bad)
    assert AssistParams.from_dict({"alpha": 0.3}).to_dict()["alpha"] == 0.3


def test_a_protocol_validates_assist_params_with_the_fields_path() -> None:
    """pydantic checks the dataclass inside a protocol: types first, then its own bounds."""
    from pydantic import ValidationError

    from server.study.protocol import AssistSettings

    assert AssistSettings.model_validate({"psn": {"beam": "3"}}).psn.beam == 3
    for bad, where in (
        ({"psn": {"alpah": 0.5}}, "psn.alpah"),
        ({"psn": {"beam": 2.5}}, "psn.beam"),
        ({"blended": {"alpha": 1.5}}, "alpha must be <= 1.0"),
    ):
        with pytest.raises(ValidationError, match=where):
            AssistSettings.model_validate(bad)


# -- discrete PSN --------------------------------------------------------------------------


def _chain() -> tuple:
    """A 1-D chain: action 0 moves left, 1 right; learnable states are on the left."""

    def step_fn(snap: float, a: int) -> tuple[float, np.ndarray, float, bool]:
        x = snap + (-1.0 if a == 0 else 1.0)
        return x, np.array([x]), 0.0, False

    def phi(obs: np.ndarray) -> np.ndarray:
        return np.clip(-obs[:, 0] / 3.0, 0.0, 1.0)

    return step_fn, phi


def test_discrete_psn_scores_its_beam_and_returns_the_best_first_action() -> None:
    step_fn, phi = _chain()
    q_student = lambda o: np.array([0.0, 0.0])  # noqa: E731 - indifferent student
    q_expert = lambda o: np.array([0.0, 3.0])  # noqa: E731 - expert prefers right
    params = DiscretePSNParams(alpha=0.5, beam=3, horizon=3, w1=1.0, w2=0.0)
    lefts = 0
    for seed in range(200):
        d = psn_discrete_action(
            0.0,
            np.array([0.0]),
            step_fn,
            q_student,
            q_expert,
            phi,
            np.random.default_rng(seed),
            params,
        )
        assert d.action == d.first_actions[int(np.argmax(d.scores))]
        assert d.alpha == pytest.approx(0.5)  # phi(0) = 0
        assert d.scores.shape == (3,)
        lefts += d.action == 0
    # the mixture alone moves left with p = 0.5 * 0.5 + 0.5 * softmax([0, 3])[0] ~ 0.27
    p_left = 0.5 * 0.5 + 0.5 * softmax(np.array([0.0, 3.0]))[0]
    assert p_left < 0.3
    assert lefts / 200 > 0.5  # PSN nudges towards the learnable side


def test_discrete_psn_handles_episode_end_and_bad_params() -> None:
    def step_fn(snap: int, a: int) -> tuple[int, np.ndarray, float, bool]:
        return snap + 1, np.array([float(snap + 1)]), 1.0, True  # ends at once

    d = psn_discrete_action(
        0,
        np.array([0.0]),
        step_fn,
        lambda o: np.zeros(2),
        lambda o: np.zeros(2),
        lambda o: np.zeros(len(o)),
        np.random.default_rng(0),
    )
    assert d.action in (0, 1)
    with pytest.raises(ValueError):
        psn_discrete_action(
            0,
            np.array([0.0]),
            step_fn,
            lambda o: np.zeros(2),
            lambda o: np.zeros(2),
            lambda o: np.zeros(len(o)),
            np.random.default_rng(0),
            DiscretePSNParams(beam=0),
        )
