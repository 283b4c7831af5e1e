"""PSN for High Performance Racing (Section 5.1, Eq. 2, Algorithm 1).

At fixed intervals along the track (`interval_m`), each of the B = 5 expert laps gives a goal:
its first point past the start of the next interval. The route planner joins the car to that
lap and follows it to the goal; the expert (PID + pure pursuit) follows the route, and
pi_shared(alpha') blends it with the user's control, which over the horizon is predicted by
holding the last input (`user_model="hold"`; "zero" predicts no input). Each candidate is rolled
out with the simulation's batch rollout (T = `horizon_s`) and scored by
    J = w1 * mean_i phi_zpd(s_i) + w2 * R,  R = (L_min / L_b) * (1 - collided_b),
where L_b is the route length to candidate b's goal: the inverse trajectory length, scaled so
that the shortest candidate scores 1 and both terms lie in [0, 1]; a candidate whose rollout hits
a barrier scores R = 0. The first action of argmax J is executed (the live expert follows that
route until the next decision), and the beam is searched again every `replan_s` or when the car
reaches the goal."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from server.assist.blending import blend_continuous
from server.assist.params import AssistParams
from server.assist.policy import AssistancePolicy, Decision, sim_state
from server.assist.psn_core import adaptive_alpha, score_j
from server.control.racing_expert import REJOIN_M, RouteFollower, prepared_lines
from server.control.route_planner import Route, plan_route
from server.sim.vehicle import clamp_control

ROLLOUT_HOLD = 3  # ticks a rollout holds the expert's control
MIN_GOAL_AHEAD = 0.35  # a goal closer than this share of an interval moves to the next one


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
            routes.append(plan_route(state[:2], ln, gi, i0, beyond_m=150.0, closed=True,
                                     uniform=True, rejoin_m=REJOIN_M))
        return routes, s_next % length

    def search(self, sim: Any, alpha_p: float, user: np.ndarray) -> int:
        """Algorithm 1, lines 14-18: beam of B rollouts under pi_shared(alpha'), argmax J."""
        t0 = time.perf_counter()
        state = sim_state(sim)
        routes, goal_s = self.candidates(state)
        base = self.follower
        rollout_f = (base.clone_for(routes) if base is not None else
                     RouteFollower(routes, self.dt, self.params.lookahead_m,
                                   self.params.lookahead_s, self.params.speed_scale,
                                   self.vehicle))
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
        reward = (lengths.min() / np.maximum(lengths, 1e-6)) * (1.0 - ro.collided[:, -1])
        if self.phi_zpd is not None:
            phi = self.phi_zpd(ro.states[:, 1:].reshape(-1, 7)).reshape(len(routes), -1)
        else:
            phi = np.zeros((len(routes), self.horizon))
        j = score_j(phi, reward, self.params.w1, self.params.w2)
        best = int(np.argmax(j))
        self.last_scores = j
        chosen = routes[best]
        if self.follower is None:
            self.follower = RouteFollower([chosen], self.dt, self.params.lookahead_m,
                                          self.params.lookahead_s, self.params.speed_scale,
                                          self.vehicle)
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
        alpha_p = float(adaptive_alpha(self.params.alpha, phi_for_alpha)
                        if self.params.adaptive_alpha else self.params.alpha)
        self._since += 1
        if self._since >= self.replan_ticks or self._goal_reached(state):
            self.search(sim, alpha_p, u_user)
            self._since = 0
        assert self.follower is not None
        u_exp = self.follower(state[None, :])[0]
        applied = clamp_control(blend_continuous(u_user, u_exp, alpha_p))
        return Decision(applied, alpha_p, phi_s, self.candidate, self.goal_xy)
