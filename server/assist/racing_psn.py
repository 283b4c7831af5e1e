"""PSN for High Performance Racing (Section 5.1, Eq. 2, Algorithm 1).

At fixed intervals along the track (`interval_m`), each of the B = 5 expert laps gives a goal:
its first point past the start of the next interval. The route planner (our stand-in for
CARLA's Global Route Planner) joins the car to that lap and follows it to the goal: the B
waypoint trajectories are the beam B_t(s). Each is scored by Eq. 2,

    J = w1 * mean_i phi_zpd(s_i) + w2 * R,

- the phi term over the trajectory's own states: its waypoints to the goal every
  `PHI_EVERY_M` metres, heading along the path and the expert lap's speed there (x
  `speed_scale`), as the expert would drive them;
- R, the inverse trajectory length, made commensurate with the phi term (which spans [0, 1]):
  R = clip(1 - (L_b / L_min - 1) / R_SPAN, 0, 1), so the shortest trajectory of the beam
  scores 1 and one R_SPAN (25 %) longer scores 0. The 1 / L of the paper is nearly constant
  across routes to the same goal (the longest of a beam is a median ~2 % longer than the
  shortest), so as it stands the phi term alone would decide; R_SPAN is chosen so that a
  typical difference in length across the beam weighs about as much as a typical difference
  in mean phi (`psnlab bench nudge` reports both spreads: docs/psn.md). A candidate whose
  closed-loop rollout under pi_shared(alpha') (T = `horizon_s`; the user's control predicted
  by holding the last input, `user_model="hold"`) hits a barrier scores R = 0.

The expert (PID + pure pursuit) then follows the chosen route, blended with the user at alpha'
(Eq. 1); the beam is searched again every `replan_s` or when the car reaches the goal."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from server.assist.base import AssistancePolicy, Decision, sim_state
from server.assist.blending import blend_continuous
from server.assist.params import AssistParams
from server.assist.psn_core import BeamRecord, adaptive_alpha, score_j
from server.control.racing_expert import REJOIN_M, RouteFollower, prepared_lines
from server.control.route_planner import Route, plan_route
from server.sim.vehicle import clamp_control

ROLLOUT_HOLD = 3  # ticks a rollout holds the expert's control
MIN_GOAL_AHEAD = 0.35  # a goal closer than this share of an interval moves to the next one
PHI_EVERY_M = 2.0  # spacing of the trajectory states at which phi_zpd is averaged
R_SPAN = 0.25  # a trajectory this much longer than the beam's shortest scores R = 0


def inverse_length_reward(lengths: np.ndarray, collided: np.ndarray) -> np.ndarray:
    """R of Eq. 2 for racing: the inverse trajectory length on the phi term's scale (module
    doc); 1 for the shortest trajectory of the beam, 0 from R_SPAN longer or on a collision."""
    lengths = np.maximum(np.asarray(lengths, float), 1e-6)
    excess = lengths / lengths.min() - 1.0
    return np.clip(1.0 - excess / R_SPAN, 0.0, 1.0) * (1.0 - np.asarray(collided, float))


def trajectory_states(route: Route, speed_scale: float, every_m: float = PHI_EVERY_M) -> np.ndarray:
    """The states (M, 7) of a waypoint trajectory from the car to its goal: position, heading
    along the path, the expert's speed (x `speed_scale`) as forward velocity."""
    pts = route.points[: max(route.goal_index, 1) + 1]
    step = max(int(round(every_m / max(route.spacing, 1e-6))), 1)
    idx = np.arange(0, len(pts), step)
    nxt = np.minimum(idx + 1, len(route.points) - 1)
    d = route.points[nxt, :2] - route.points[np.maximum(nxt - 1, 0), :2]
    out = np.zeros((len(idx), 7))
    out[:, 0], out[:, 1] = pts[idx, 0], pts[idx, 1]
    out[:, 2] = np.arctan2(d[:, 1], d[:, 0])
    out[:, 3] = pts[idx, 2] * speed_scale
    return out


class RacingPSN(AssistancePolicy):
    mode = "psn"

    def __init__(self, task: str, params: AssistParams) -> None:
        super().__init__(task, params)
        self.beam = params.beam_for("racing")
        self.decision_ms: list[float] = []
        self.follower: RouteFollower | None = None

    def reset(self, sim: Any) -> None:
        task = sim.task
        self.track = task.track
        lines = prepared_lines(task, self.params.corridor_m)
        if self.beam > len(lines):
            raise ValueError(f"beam B = {self.beam} but the task has {len(lines)} expert laps")
        self.lines = lines[: self.beam]
        # track progress (arc length) of every point of every line, for the interval goals
        self.line_s = [self.track.progress(self.track.project(ln[:, :2])[0]) for ln in self.lines]
        # each line's points sorted by track progress: goals and nearest points by bisection
        self.line_order = [np.argsort(ls, kind="stable") for ls in self.line_s]
        self.line_sorted = [ls[o] for ls, o in zip(self.line_s, self.line_order, strict=True)]
        self.horizon = max(int(round(self.params.horizon_s / sim.dt)), 1)
        self.replan_ticks = max(int(round(self.params.replan_s / sim.dt)), 1)
        self.dt = sim.dt
        self.vehicle = sim.params
        self._since = self.replan_ticks  # search at the first tick
        self._goal_s: float | None = None
        self._last_user = np.zeros(3)
        self.candidate: int | None = None
        self.goal_xy: tuple[float, float] | None = None
        self.follower = None
        self.last_scores: np.ndarray | None = None
        self._record: BeamRecord | None = None

    # -- the beam --------------------------------------------------------------------------

    def _progress(self, state: np.ndarray) -> float:
        return float(self.track.progress(self.track.project(state[:2])[0]))

    def _next_interval(self, s_car: float) -> float:
        iv = self.params.interval_m
        s_next = (np.floor(s_car / iv) + 1.0) * iv
        if s_next - s_car < MIN_GOAL_AHEAD * iv:
            s_next += iv
        return float(s_next)

    def candidates(self, state: np.ndarray) -> tuple[list[Route], float]:
        """One route per expert lap to its first point past the next interval's start."""
        length = self.track.length
        s_car = self._progress(state)
        s_next = self._next_interval(s_car)
        ahead = (s_next - s_car) % length
        routes = []
        for ln, order, srt in zip(self.lines, self.line_order, self.line_sorted, strict=True):
            n = len(ln)
            i0 = int(order[np.searchsorted(srt, s_car) % n])
            gi = int(order[np.searchsorted(srt, (s_car + ahead) % length) % n])
            routes.append(
                plan_route(
                    state[:2],
                    ln,
                    gi,
                    i0,
                    beyond_m=150.0,
                    closed=True,
                    uniform=True,
                    rejoin_m=REJOIN_M,
                )
            )
        return routes, s_next % length

    def search(self, sim: Any, alpha_p: float, user: np.ndarray) -> int:
        """Algorithm 1, lines 14-18: beam of B rollouts under pi_shared(alpha'), argmax J."""
        t0 = time.perf_counter()
        state = sim_state(sim)
        routes, goal_s = self.candidates(state)
        base = self.follower
        rollout_f = (
            base.clone_for(routes)
            if base is not None
            else RouteFollower(
                routes,
                self.dt,
                self.params.lookahead_m,
                self.params.lookahead_s,
                self.params.speed_scale,
                self.vehicle,
            )
        )
        rollout_f.dt = self.dt * ROLLOUT_HOLD
        u_user = user if self.params.user_model == "hold" else np.zeros(3)

        held: list[np.ndarray] = []

        def controller(states: np.ndarray, k: int) -> np.ndarray:
            # the expert is re-evaluated every ROLLOUT_HOLD ticks (20 Hz) inside a rollout
            if k % ROLLOUT_HOLD == 0:
                held[:] = [blend_continuous(u_user[None, :], rollout_f(states, k), alpha_p)]
            return held[0]

        ro = sim.rollout(controller, self.horizon, len(routes))
        lengths = np.array([r.length_to_goal for r in routes])
        reward = inverse_length_reward(lengths, ro.collided[:, -1])
        trajs = [trajectory_states(r, self.params.speed_scale) for r in routes]
        if self.phi_zpd is not None:
            phi_all = self.phi_zpd(np.concatenate(trajs))
            cuts = np.cumsum([len(t) for t in trajs])[:-1]
            phi_mean = np.array([p.mean() for p in np.split(phi_all, cuts)])
        else:
            phi_mean = np.zeros(len(routes))
        j = score_j(phi_mean[:, None], reward, self.params.w1, self.params.w2)
        best = int(np.argmax(j))
        self.last_scores = j
        goals = np.array([r.points[min(r.goal_index, len(r.points) - 1), :2] for r in routes])
        self._record = BeamRecord.of(
            phi_mean[:, None], reward, j, best, alpha_p, goals, list(range(len(routes)))
        )
        chosen = routes[best]
        if self.follower is None:
            self.follower = RouteFollower(
                [chosen],
                self.dt,
                self.params.lookahead_m,
                self.params.lookahead_s,
                self.params.speed_scale,
                self.vehicle,
            )
        else:
            self.follower.set_routes([chosen], keep_state=True)
        gp = chosen.points[min(chosen.goal_index, len(chosen.points) - 1)]
        self.goal_xy = (float(gp[0]), float(gp[1]))
        self._goal_s = goal_s
        self.candidate = best
        self.decision_ms.append((time.perf_counter() - t0) * 1000.0)
        return best

    # -- per tick ----------------------------------------------------------------------------

    def _goal_reached(self, state: np.ndarray) -> bool:
        if self._goal_s is None:
            return True
        d = (self._progress(state) - self._goal_s) % self.track.length
        return d < 0.5 * self.track.length  # at or past the goal along the track

    def act(self, sim: Any, user_control: np.ndarray) -> Decision:
        u_user = clamp_control(user_control)
        self._last_user = u_user
        state = sim_state(sim)
        phi_s = self.phi_of(state)
        phi_for_alpha = 0.0 if not np.isfinite(phi_s) else phi_s
        alpha_p = float(
            adaptive_alpha(self.params.alpha, phi_for_alpha)
            if self.params.adaptive_alpha
            else self.params.alpha
        )
        self._since += 1
        if self._since >= self.replan_ticks or self._goal_reached(state):
            self.search(sim, alpha_p, u_user)
            self._since = 0
        assert self.follower is not None
        u_exp = self.follower(state[None, :])[0]
        applied = clamp_control(blend_continuous(u_user, u_exp, alpha_p))
        record, self._record = self._record, None  # reported once, on the search's tick
        return Decision(applied, alpha_p, phi_s, self.candidate, self.goal_xy, record)
