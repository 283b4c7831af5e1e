"""Synthetic drivers: human-like controllers whose skill is a parameter set, and a learning rule.

This is a MODEL, not evidence about people. It was written down here before any simulated study
was run with it; its constants were checked only for plausibility on single unassisted laps (a
novice finishes a lap, sometimes touching a barrier) and were not changed after looking at any
comparison between conditions.

History (so that the record is honest): the racing model ran its first study as written here
except that repeated statuses were not yet dropped (they carried dt = 0, so only the segment
averages weighted them twice). The parking driver's first pilot through the server was stopped
after 7 trials because of perception bugs, seen on the unassisted baseline trials only: the
direction of motion was guessed from the manoeuvre phase instead of seen, repeated statuses
(the server re-sends when its tick lags) hid the motion, the pull-forward step reversed on the
brake, and the approach speed loop (gain 1.5) oscillated; fixed as described below, then rerun.

What the driver perceives
-------------------------
Only what a participant's page receives: the control WebSocket's `status` messages (20 per second
of simulated time for bots): t, x, y, yaw, speed, collisions, alpha (the assistance share applied
this tick) and the task's outcome (racing: progress, off_track; parking: phase, parked). A
perceived message is pushed into a FIFO and used only once it is `delay` seconds old (reaction
delay, Sec. "reaction" below). Between messages the last command is held and shaped tick by tick.

Racing driver (preview steering with a chosen pace)
---------------------------------------------------
Reference line. The expert laps (`RacingTask.expert_trajectories`, B = 5) are projected onto the
centreline (`Track.project`), giving per centreline sample i an expert lateral offset d_E(i) and
an expert speed v_E(i) (means over the 5 laps, smoothed). The driver's own line is a per-segment
blend of the centreline and the expert line, segment j = 50 m of track:
    d_ref(i) = w_j * d_E(i),             w_j in [0, 1]  (line skill of segment j)
Steering (pure pursuit on the driver's line, with a preview distance that grows with speed):
    L = max(L_min, T_p * v), L_min = 12 m   lookahead point P on the line, L ahead of the car
    eta = bearing of P from the rear axle in the car's frame
    delta = g * atan(2 * wheelbase * sin(eta) / L)      g: steering-gain calibration (1 = exact)
    u_steer* = delta / lock(v),  lock(v) = delta_max / (1 + (v / v_steer)^2)   (the car's ratio)
Target speed (the chosen pace c_j of the segment, previewing the slowest expert speed ahead):
    v* = c_j * min{ v_E(i') : i' within T_v * v metres ahead }
    a = k_v (v* - v);  throttle* = clip(a, 0, 1), brake* = clip(-a, 0, 1)
Motor noise: an Ornstein-Uhlenbeck process n (time constant 0.3 s, stationary SD sigma) is added
to the steering command, and a tenth of it to the pedals. Limited steering rate: the command
moves at most `steer_rate` (command units per second) towards u_steer* + n.
Reaction: the driver acts on the perceived state of `delay` seconds ago (FIFO of statuses),
which it partly anticipates (as people do, an internal forward model): the delayed pose is carried
forward PREDICT * delay seconds with its speed and the yaw rate seen between the last two delayed
percepts.
Recovery: stuck (below 1 m/s for 1.5 s after the start) it holds the brake (which reverses) with
the wheel turned away from its target for 1.5 s, then drives on, as players do.

Skill parameters of a racing driver: per-segment pace c_j and line weight w_j; global motor noise
sigma, steering-gain calibration g; fixed traits delay, T_p, T_v, steer_rate, k_v.

Learning rule (racing). Practice changes the skill only through what the driver experiences, and
under assistance an outcome is attributed to the learner only in proportion to 1 - alpha (paper,
Sec. 3.3: "students can only attribute observed outcomes to their own actions when assistance is
low"). On leaving segment j, with kappa = mean(1 - alpha) over the statuses received in j (the
applied alpha of every tick, from the status messages), h = min(1, mean(v / v_E)) how close to the
limit the segment was driven (state-dependent: slowly driven corners teach little), and `incident`
= a collision onset or leaving the track in j:
    clean:     c_j += eta_c * kappa * h * (c_max - c_j)        push the pace where it went well
               w_j += eta_w * kappa * h * (1 - w_j)            the line of the limit is learnt
    incident:  c_j -= eta_x * kappa * (c_j - c_min)            caution where it went wrong
Motor noise and steering calibration follow the power law of practice in own-control time:
    P = sum over statuses of (1 - alpha) * dt
    sigma = sigma_inf + (sigma_0 - sigma_inf) * (1 + P / P_0)^(-beta),   likewise g -> 1.
(Every trial is practice: baseline and evaluation laps count too, at alpha = 0.)

Parking driver (approach pose, then a reverse-in manoeuvre)
-----------------------------------------------------------
Deliberately simpler than the racing driver. Approach: pure pursuit along the
right lane (y = 4.15 m, lookahead 8 m, heading-correction gain k_h multiplies the steering) at
v_a, then a proportional stop at x_stop = x_ideal + b_x beside the gap. Reverse-in: the classic
two-arc manoeuvre of `server/sim/parking_script.py` re-derived on the perceived pose, with skill
errors: it starts the first (right-lock) arc b_1 metres late, uses a fraction `lock` of full lock,
switches to the counter arc b_2 rad of heading early/late, then straightens and stops at the
spot's x. After a collision or when stopped off the spot it pulls forward and retries (at most
twice). Speed: pedal = 0.3 per m/s of error; the direction of motion (the status carries |v|)
is seen from the last two delayed percepts. Skill: b_x, b_1, b_2 (biases, 0 = expert), lock,
k_h, sigma (motor noise), delay.
Learning rule (parking), at the end of each attempt, kappa_m = mean(1 - alpha) over the
manoeuvre's statuses, kappa_a over the approach's:
    b_k *= 1 - eta_b * kappa_m        (k = 1, 2: the manoeuvre's timing errors)
    b_x *= 1 - eta_b * kappa_a,  lock += eta_b * kappa_m * (1 - lock)
    k_h += eta_h * kappa_a * min(1, |psi_0| / 0.3) * (1 - k_h)   heading correction is learnt
                                  only from starts that needed it (the states visited)
    a collision in the manoeuvre with kappa_m > 0 moves b_1 by -0.5 m * kappa_m (learnt caution)
    sigma follows the power law above in own-control time.

Forgetting between sessions (both drivers; a protocol with sessions over days). Between the
end of one session and the start of the next, after a delay of Delta t hours, every learnt
parameter theta decays towards the driver's own novice value theta_0 (its draw, below) by the
power law of forgetting (Wixted & Ebbesen 1991; Rubin & Wenzel 1996: retention falls as a
power function of time, fast at first and ever more slowly):
    theta <- theta_0 + (theta - theta_0) * R(Delta t),    R(Delta t) = (1 + Delta t / tau)^(-d)
with tau = 6 h and d = 0.10 (ForgettingRates): R(24 h) = 0.85, R(7 d) = 0.71, R(30 d) = 0.62,
i.e. a motor skill keeps most of what was learnt over days and loses a slowly growing share
(Arthur et al. 1998's meta-analysis of skill decay: small losses within a day or two, larger
over weeks; continuous control tasks like driving decay least). Racing: the per-segment pace c_j
and line weight w_j; parking: b_x, b_1, b_2, lock, k_h; for both, the own-control practice time
P decays the same way (P <- P * R(Delta t)), so motor noise and the steering calibration drift
back along their power law of practice. Nothing else changes: the fixed traits (delay, T_p,
T_v, steer rate) are not learnt, so they are not forgotten. The rule is the same in every
condition: a difference in what remains comes from what was learnt, not from how it decays.
Written down with these constants before the first multi-session study was run; not tuned.

Population. `draw_racing_driver(rng)` / `draw_parking_driver(rng)` draw novices with the ranges
in POPULATION_* (uniform; seeded by the study seed and the participant's index)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.sim.vehicle import DEFAULT_PARAMS, VehicleParams

SEGMENT_M = 50.0  # racing skill is held per 50 m of track
NOISE_TAU = 0.3  # [s] motor-noise correlation time
PREDICT = 0.8  # share of its own reaction delay a driver compensates by anticipation
RECOVER_SPEED, RECOVER_AFTER, RECOVER_FOR = 1.0, 1.5, 1.5  # stuck: below 1 m/s for 1.5 s

# Population ranges of novice traits (uniform draws).
POPULATION_RACING: dict[str, tuple[float, float]] = {
    "pace": (0.60, 0.80),  # c_j at the start, share of the expert speed
    "line": (0.0, 0.3),  # w_j at the start
    "sigma": (0.04, 0.10),  # steering noise SD (command units)
    "gain": (0.75, 1.35),  # steering-gain calibration g_0
    "delay": (0.15, 0.30),  # [s]
    "lookahead_t": (0.55, 0.85),  # T_p [s]
    "preview_t": (0.8, 1.6),  # T_v [s]
    "steer_rate": (2.0, 4.0),  # command units / s
}
POPULATION_PARKING: dict[str, tuple[float, float]] = {
    "b_x": (-3.0, 3.0),  # [m]
    "b_1": (-1.5, 1.5),  # [m]
    "b_2": (-0.15, 0.15),  # [rad]
    "lock": (0.6, 0.9),
    "k_h": (0.2, 0.6),
    "sigma": (0.03, 0.08),
    "delay": (0.15, 0.30),
}


@dataclass
class LearningRates:
    """The learning rule's constants (see the module doc)."""

    eta_c: float = 0.15
    eta_w: float = 0.15
    eta_x: float = 0.30
    c_max: float = 0.97
    c_min: float = 0.40
    sigma_inf: float = 0.015
    p0: float = 60.0  # [s] of own-control practice
    beta: float = 0.5
    eta_b: float = 0.25
    eta_h: float = 0.25


@dataclass
class ForgettingRates:
    """The forgetting rule's constants (see the module doc): R(h) = (1 + h / tau_h)^(-d)."""

    tau_h: float = 6.0
    d: float = 0.10

    def retained(self, hours: float) -> float:
        return (1.0 + max(hours, 0.0) / self.tau_h) ** (-self.d)


def power_law(x0: float, x_inf: float, practice_s: float, p0: float, beta: float) -> float:
    """x(P) = x_inf + (x0 - x_inf) (1 + P / P0)^-beta: the power law of practice."""
    return x_inf + (x0 - x_inf) * (1.0 + practice_s / p0) ** (-beta)


class _Perception:
    """FIFO of perceived statuses; `delayed(t_now)` is the newest at least `delay` old."""

    def __init__(self, delay: float) -> None:
        self.delay = delay
        self.q: deque[dict[str, Any]] = deque()
        self.current: dict[str, Any] | None = None
        self.previous: dict[str, Any] | None = None

    def predicted(self, k_pred: float) -> tuple[float, float, float, float]:
        """(x, y, yaw, speed) of the delayed percept carried forward k_pred * delay seconds
        with its speed and the yaw rate seen between the last two delayed percepts."""
        c, p = self.current, self.previous
        assert c is not None, "no percept yet"
        x, y, yaw, v = float(c["x"]), float(c["y"]), float(c["yaw"]), float(c["speed"])
        r = 0.0
        if p is not None and c["t"] > p["t"]:
            dpsi = (yaw - float(p["yaw"]) + math.pi) % (2 * math.pi) - math.pi
            r = dpsi / (c["t"] - p["t"])
        h = k_pred * self.delay
        mid = yaw + 0.5 * r * h
        return x + v * h * math.cos(mid), y + v * h * math.sin(mid), yaw + r * h, v

    def signed_speed(self) -> float:
        """Speed with the sign of the motion seen between the last two delayed percepts
        (forward positive): the status carries |v| only, a driver sees which way it rolls."""
        c, p = self.current, self.previous
        assert c is not None, "no percept yet"
        v = float(c["speed"])
        if p is None or v < 0.05:
            return v
        dx, dy = float(c["x"]) - float(p["x"]), float(c["y"]) - float(p["y"])
        yaw = float(c["yaw"])
        return v if dx * math.cos(yaw) + dy * math.sin(yaw) >= 0.0 else -v

    def push(self, status: dict[str, Any]) -> bool:
        """Queue a percept; False for a repeat of the last one (the server re-sends the status
        when its tick has not advanced), which carries nothing new."""
        if self.q and status["t"] <= self.q[-1]["t"]:
            return False
        self.q.append(status)
        while self.q and self.q[0]["t"] <= status["t"] - self.delay:
            self.previous, self.current = self.current, self.q.popleft()
        if self.current is None:  # nothing old enough yet (trial start): use the first
            self.current = self.q[0]
        return True


class _MotorNoise:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng, self.n = rng, 0.0

    def step(self, sigma: float, dt: float) -> float:
        a = math.exp(-dt / NOISE_TAU)
        self.n = a * self.n + sigma * math.sqrt(1.0 - a * a) * float(self.rng.standard_normal())
        return self.n


# -- racing ------------------------------------------------------------------------------------


@dataclass
class RacingSkill:
    pace: np.ndarray  # (K,) c_j
    line: np.ndarray  # (K,) w_j
    sigma0: float
    gain0: float
    delay: float
    lookahead_t: float
    preview_t: float
    steer_rate: float
    k_v: float = 0.5
    lookahead_min: float = 12.0
    practice_s: float = 0.0  # P: own-control time so far

    def copy(self) -> RacingSkill:
        fields: dict[str, Any] = {
            k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()
        }
        return RacingSkill(**fields)


class ExpertReference:
    """Per-centreline-sample expert lateral offset d_E and speed v_E (means of the B = 5 laps)."""

    def __init__(self, task: Any) -> None:
        tr = task.track
        n = tr.n
        d_sum, v_sum, cnt = np.zeros(n), np.zeros(n), np.zeros(n)
        for e in task.expert_trajectories:
            idx, d = tr.project(e[:, 1:3])
            np.add.at(d_sum, idx, d)
            np.add.at(v_sum, idx, e[:, 3])
            np.add.at(cnt, idx, 1.0)
        have = cnt > 0
        i = np.arange(n)
        ext = np.concatenate((i[have] - n, i[have], i[have] + n))

        def fill(vals: np.ndarray) -> np.ndarray:
            v = vals[have] / cnt[have]
            out = np.interp(i, ext, np.concatenate((v, v, v)))
            k = np.ones(9) / 9  # smooth over +-8 m, circularly
            return np.convolve(np.concatenate((out[-4:], out, out[:4])), k, "valid")

        self.d = fill(d_sum)
        self.v = np.maximum(fill(v_sum), 5.0)
        self.n, self.ds = n, tr.ds
        self.n_segments = max(1, int(round(tr.length / SEGMENT_M)))

    def segment(self, idx: int) -> int:
        return min(int(idx * self.n_segments // self.n), self.n_segments - 1)


def draw_racing_driver(rng: np.random.Generator, n_segments: int) -> RacingSkill:
    P = POPULATION_RACING
    u = {k: float(rng.uniform(*r)) for k, r in P.items()}
    jitter = rng.uniform(-0.03, 0.03, n_segments)
    return RacingSkill(
        pace=np.clip(u["pace"] + jitter, 0.4, 0.97),
        line=np.full(n_segments, u["line"]),
        sigma0=u["sigma"],
        gain0=u["gain"],
        delay=u["delay"],
        lookahead_t=u["lookahead_t"],
        preview_t=u["preview_t"],
        steer_rate=u["steer_rate"],
    )


@dataclass
class _SegmentVisit:
    j: int = -1
    kappa_sum: float = 0.0
    h_sum: float = 0.0
    n: int = 0
    incident: bool = False


def _practise(driver: Any, status: dict[str, Any]) -> float | None:
    """Credit the driver's own practice for the time since its last status: the share 1 - alpha
    that was its own control (the paper's attribution argument). Returns that share, or None
    for a status to ignore (not driving, or repeated: the tick has not advanced)."""
    if status.get("phase") != "driving":
        return None
    t = float(status["t"])
    if driver.last_t is not None and t <= driver.last_t:
        return None
    dt = 0.0 if driver.last_t is None else t - driver.last_t
    driver.last_t = t
    own = 1.0 - min(max(float(status.get("alpha", 0.0)), 0.0), 1.0)
    driver.skill.practice_s += own * dt
    return own


class RacingDriver:
    """Perceives statuses, outputs (steer, throttle, brake), learns on leaving each segment."""

    def __init__(
        self,
        task: Any,
        skill: RacingSkill,
        rng: np.random.Generator,
        rates: LearningRates | None = None,
        ref: ExpertReference | None = None,
        params: VehicleParams = DEFAULT_PARAMS,
    ) -> None:
        self.task, self.skill, self.rng = task, skill, rng
        self.rates = rates or LearningRates()
        self.ref = ref or ExpertReference(task)
        self.p = params
        self.novice = skill.copy()  # what forgetting decays towards
        self.forgetting = ForgettingRates()
        self.reset()

    # -- the parameters in effect -------------------------------------------------------------
    @property
    def sigma(self) -> float:
        r, s = self.rates, self.skill
        return power_law(s.sigma0, r.sigma_inf, s.practice_s, r.p0, r.beta)

    @property
    def gain(self) -> float:
        r, s = self.rates, self.skill
        return power_law(s.gain0, 1.0, s.practice_s, r.p0, r.beta)

    def reset(self) -> None:
        self.perception = _Perception(self.skill.delay)
        self.noise = _MotorNoise(self.rng)
        self.u = np.zeros(3)
        self.target = np.zeros(3)
        self.visit = _SegmentVisit()
        self.last_t: float | None = None
        self.last_collisions = 0
        self.hint: int | None = None
        self.slow_since: float | None = None
        self.reverse_until = -1.0

    # -- perception and learning --------------------------------------------------------------
    def observe(self, status: dict[str, Any]) -> None:
        """One status message (t, x, y, yaw, speed, collisions, alpha, outcome)."""
        own = _practise(self, status)
        if own is None:
            return
        idx = self._index(float(status["x"]), float(status["y"]))
        j = self.ref.segment(idx)
        if j != self.visit.j:
            self._learn(self.visit)
            self.visit = _SegmentVisit(j=j)
        v = self.visit
        v.kappa_sum += own
        v.h_sum += min(1.0, float(status["speed"]) / self.ref.v[idx])
        v.n += 1
        collisions = int(status.get("collisions", 0))
        off = bool((status.get("outcome") or {}).get("off_track", False))
        if collisions > self.last_collisions or off:
            v.incident = True
        self.last_collisions = collisions
        self.perception.push({**status, "idx": idx})
        self._plan()

    def end_trial(self) -> None:
        self._learn(self.visit)
        self.visit = _SegmentVisit()

    def forget(self, hours: float) -> float:
        """The forgetting rule (module doc) over a delay of `hours`; returns R."""
        r, s, n = self.forgetting.retained(hours), self.skill, self.novice
        s.pace = n.pace + (s.pace - n.pace) * r
        s.line = n.line + (s.line - n.line) * r
        s.practice_s *= r
        return r

    def _learn(self, v: _SegmentVisit) -> None:
        """The learning rule (module doc): credit kappa = mean(1 - alpha) of the segment."""
        if v.j < 0 or v.n == 0:
            return
        r, s = self.rates, self.skill
        kappa, h = v.kappa_sum / v.n, v.h_sum / v.n
        if v.incident:
            s.pace[v.j] -= r.eta_x * kappa * (s.pace[v.j] - r.c_min)
        else:
            s.pace[v.j] += r.eta_c * kappa * h * (r.c_max - s.pace[v.j])
            s.line[v.j] += r.eta_w * kappa * h * (1.0 - s.line[v.j])

    def _index(self, x: float, y: float) -> int:
        idx, _ = self.task.track.project(np.array([x, y]), hint=self.hint)
        self.hint = int(idx)
        return int(idx)

    # -- control ------------------------------------------------------------------------------
    def _plan(self) -> None:
        """The target command from the delayed percept: preview steering and the pace."""
        st = self.perception.current
        assert st is not None, "no percept yet"
        s, ref, tr, p = self.skill, self.ref, self.task.track, self.p
        x, y, yaw, v = self.perception.predicted(PREDICT)
        idx = self._index(x, y)
        j = ref.segment(idx)
        look = max(s.lookahead_min, s.lookahead_t * v)
        ia = (idx + int(round(look / ref.ds))) % ref.n
        w = s.line[ref.segment(ia)]
        px, py = tr.centerline[ia] + tr.normal_left[ia] * (w * ref.d[ia])
        c, sn = math.cos(yaw), math.sin(yaw)
        rx, ry = x - p.lr * c, y - p.lr * sn
        dx, dy = px - rx, py - ry
        eta = math.atan2(-dx * sn + dy * c, dx * c + dy * sn)
        dist = max(math.hypot(dx, dy), 1.0)
        delta = self.gain * math.atan(2.0 * p.wheelbase * math.sin(eta) / dist)
        lock = p.delta_max / (1.0 + (v / p.v_steer) ** 2)
        steer = delta / lock
        t = float(st["t"])
        if t < self.reverse_until:  # backing away from a barrier, wheel turned the other way
            self.target = np.array([-math.copysign(1.0, eta), 0.0, 1.0])
            return
        self.slow_since = (self.slow_since or t) if v < RECOVER_SPEED and t > 3.0 else None
        if self.slow_since is not None and t - self.slow_since > RECOVER_AFTER:
            self.reverse_until, self.slow_since = t + RECOVER_FOR, None
        n_prev = max(1, int(s.preview_t * v / ref.ds))
        ahead = (idx + np.arange(n_prev + 1)) % ref.n
        v_star = s.pace[j] * float(ref.v[ahead].min())
        a = s.k_v * (v_star - v)
        self.target = np.array([steer, min(max(a, 0.0), 1.0), min(max(-a, 0.0), 1.0)])

    def act(self, dt: float) -> tuple[float, float, float]:
        """The command for the next `dt` seconds of simulated time: noise and rate limit."""
        n = self.noise.step(self.sigma, dt)
        want = self.target[0] + n
        step = self.skill.steer_rate * dt
        self.u[0] = min(max(self.u[0] + min(max(want - self.u[0], -step), step), -1.0), 1.0)
        self.u[1] = min(max(self.target[1] + 0.1 * n, 0.0), 1.0)
        self.u[2] = min(max(self.target[2] - 0.1 * n, 0.0), 1.0) if self.target[2] > 0 else 0.0
        return float(self.u[0]), float(self.u[1]), float(self.u[2])

    def describe(self) -> dict[str, float]:
        s = self.skill
        return {
            "pace": float(s.pace.mean()),
            "line": float(s.line.mean()),
            "sigma": self.sigma,
            "gain": self.gain,
            "practice_s": s.practice_s,
        }


# -- parking -----------------------------------------------------------------------------------


@dataclass
class ParkingSkill:
    b_x: float
    b_1: float
    b_2: float
    lock: float
    k_h: float
    sigma0: float
    delay: float
    practice_s: float = 0.0

    def copy(self) -> ParkingSkill:
        return ParkingSkill(**self.__dict__)


def draw_parking_driver(rng: np.random.Generator) -> ParkingSkill:
    u = {k: float(rng.uniform(*r)) for k, r in POPULATION_PARKING.items()}
    return ParkingSkill(
        b_x=u["b_x"],
        b_1=u["b_1"],
        b_2=u["b_2"],
        lock=u["lock"],
        k_h=u["k_h"],
        sigma0=u["sigma"],
        delay=u["delay"],
    )


LANE_Y = 4.15  # the right lane's centre (server/sim/parking.py LANE1_Y)
X_STOP = 7.5  # where an expert stops beside the gap: in the middle of the candidate starts
APPROACH_SPEED = 4.0  # [m/s]
MANOEUVRE_SPEED = 1.2  # [m/s]
CLEARANCE = 0.6  # aim the arcs this far outside the spot (as parking_script.py)
K_SPEED_PARKING = 0.3  # pedal per m/s of speed error (1.5 oscillated with the reaction delay)


@dataclass
class _ParkingMemory:
    kappa_app: list[float] = field(default_factory=list)
    kappa_man: list[float] = field(default_factory=list)
    collided_in_manoeuvre: bool = False
    psi0: float | None = None


class ParkingDriver:
    """Approach, stop beside the gap, reverse in with two arcs; learns after each attempt."""

    def __init__(
        self,
        task: Any,
        skill: ParkingSkill,
        rng: np.random.Generator,
        rates: LearningRates | None = None,
        params: VehicleParams = DEFAULT_PARAMS,
    ) -> None:
        self.task, self.skill, self.rng = task, skill, rng
        self.rates = rates or LearningRates()
        self.p = params
        self.radius = params.wheelbase / math.tan(params.delta_max)
        self.novice = skill.copy()  # what forgetting decays towards
        self.forgetting = ForgettingRates()
        self.reset()

    @property
    def sigma(self) -> float:
        r, s = self.rates, self.skill
        return power_law(s.sigma0, r.sigma_inf, s.practice_s, r.p0, r.beta)

    def reset(self) -> None:
        self.perception = _Perception(self.skill.delay)
        self.noise = _MotorNoise(self.rng)
        self.mode = "approach"  # approach | stop | reverse0 | arc1 | arc2 | straight | hold | pull
        self.retries = 0
        self.u = np.zeros(3)
        self.target = np.zeros(3)
        self.mem = _ParkingMemory()
        self.last_t: float | None = None
        self.last_collisions = 0
        self.pull_until_x = 0.0

    def observe(self, status: dict[str, Any]) -> None:
        own = _practise(self, status)
        if own is None:
            return
        if self.mem.psi0 is None:
            self.mem.psi0 = float(status["yaw"])
        manoeuvring = self.mode not in ("approach", "stop")
        (self.mem.kappa_man if manoeuvring else self.mem.kappa_app).append(own)
        collisions = int(status.get("collisions", 0))
        if collisions > self.last_collisions and manoeuvring:
            self.mem.collided_in_manoeuvre = True
            if self.mode not in ("pull", "hold") and self.retries < 2:
                self.mode, self.retries = "pull", self.retries + 1
                self.pull_until_x = float(status["x"]) + 2.5
        self.last_collisions = collisions
        self.perception.push(status)
        self._plan()

    def end_trial(self) -> None:
        """The parking learning rule (module doc), once per attempt."""
        r, s, m = self.rates, self.skill, self.mem
        ka = float(np.mean(m.kappa_app)) if m.kappa_app else 0.0
        km = float(np.mean(m.kappa_man)) if m.kappa_man else 0.0
        s.b_1 *= 1.0 - r.eta_b * km
        s.b_2 *= 1.0 - r.eta_b * km
        s.b_x *= 1.0 - r.eta_b * ka
        s.lock += r.eta_b * km * (1.0 - s.lock)
        psi0 = abs(m.psi0 or 0.0)
        s.k_h += r.eta_h * ka * min(1.0, psi0 / 0.3) * (1.0 - s.k_h)
        if m.collided_in_manoeuvre:
            s.b_1 -= 0.5 * km
        self.mem = _ParkingMemory()

    def forget(self, hours: float) -> float:
        """The forgetting rule (module doc) over a delay of `hours`; returns R."""
        r, s, n = self.forgetting.retained(hours), self.skill, self.novice
        for name in ("b_x", "b_1", "b_2", "lock", "k_h"):
            a, b = getattr(n, name), getattr(s, name)
            setattr(s, name, a + (b - a) * r)
        s.practice_s *= r
        return r

    def _speed(self, v: float, target: float) -> tuple[float, float]:
        err = target - v  # reverse: brake drives backwards (vehicle.py), so the sign rule holds
        k = K_SPEED_PARKING
        return min(max(k * err, 0.0), 1.0), min(max(-k * err, 0.0), 1.0)

    def _plan(self) -> None:
        st = self.perception.current
        assert st is not None, "no percept yet"
        s, p, spot = self.skill, self.p, self.task.spot
        x, y, psi = float(st["x"]), float(st["y"]), float(st["yaw"])
        v = self.perception.signed_speed()
        ry = y - p.lr * math.sin(psi)
        rx = x - p.lr * math.cos(psi)
        steer, target_v = 0.0, -MANOEUVRE_SPEED
        x_stop = X_STOP + s.b_x
        if self.mode == "approach":
            tx, ty = x + 8.0, LANE_Y
            eta = math.atan2(ty - y, tx - x) - psi
            eta = (eta + math.pi) % (2 * math.pi) - math.pi
            steer = s.k_h * 4.0 * eta
            dist = x_stop - x
            target_v = min(APPROACH_SPEED, math.sqrt(max(2.0 * 1.5 * max(dist, 0.0), 0.0)))
            if dist < 0.3:
                self.mode = "stop"
        if self.mode == "stop":
            if v < 0.1:
                self.mode = "reverse0"
            else:
                self.target = np.array([0.0, 0.0, 1.0])
                return
        if self.mode == "reverse0":
            dy = max(ry - spot.y - CLEARANCE, 0.0)
            theta = math.acos(min(max(1.0 - dy / (2.0 * self.radius), -1.0), 1.0))
            if rx <= spot.x - p.lr + 2.0 * self.radius * math.sin(theta) + 0.5 - s.b_1:
                self.mode = "arc1"
        if self.mode == "arc1":
            steer = -s.lock
            r_eff = p.wheelbase / math.tan(p.delta_max * s.lock)
            if ry - r_eff * (1.0 - math.cos(psi + 0.1 + s.b_2)) <= spot.y + CLEARANCE:
                self.mode = "arc2"
        if self.mode == "arc2":
            steer = s.lock
            if psi <= 0.02:
                self.mode = "straight"
        if self.mode == "straight":
            dx = x - spot.x
            target_v = -MANOEUVRE_SPEED * min(max(dx / 1.5, -1.0), 1.0)
            direction = math.copysign(1.0, target_v) if abs(target_v) > 1e-3 else 1.0
            steer = direction * (-2.0 * psi - 0.5 * (y - spot.y))
            if abs(dx) < 0.3:
                self.mode = "hold"
        if self.mode == "pull":  # pull forward out of trouble, then try the arcs again
            target_v = MANOEUVRE_SPEED
            steer = min(max(-2.0 * psi + 0.5 * (3.8 - y), -1.0), 1.0)
            if x >= self.pull_until_x:  # far enough: stop (pedal against the motion)
                if abs(v) < 0.1:
                    self.mode = "reverse0"
                else:
                    pedal = min(1.0, 5.0 * abs(v))
                    self.target = np.array(
                        [steer, pedal if v < 0 else 0.0, pedal if v > 0 else 0.0]
                    )
                    return
        if self.mode == "hold":  # brake against the motion; nothing once stopped
            pedal = min(1.0, 5.0 * abs(v)) if abs(v) > 0.02 else 0.0
            self.target = np.array([0.0, pedal if v < 0 else 0.0, pedal if v > 0 else 0.0])
            return
        throttle, brake = self._speed(v, target_v)
        self.target = np.array([min(max(steer, -1.0), 1.0), throttle, brake])

    def act(self, dt: float) -> tuple[float, float, float]:
        n = self.noise.step(self.sigma, dt)
        step = 3.0 * dt
        want = self.target[0] + n
        self.u[0] = min(max(self.u[0] + min(max(want - self.u[0], -step), step), -1.0), 1.0)
        self.u[1], self.u[2] = self.target[1], self.target[2]
        return float(self.u[0]), float(self.u[1]), float(self.u[2])

    def describe(self) -> dict[str, float]:
        s = self.skill
        return {
            "b_x": s.b_x,
            "b_1": s.b_1,
            "b_2": s.b_2,
            "lock": s.lock,
            "k_h": s.k_h,
            "sigma": self.sigma,
            "practice_s": s.practice_s,
        }


def make_driver(
    task_name: str, task: Any, rng: np.random.Generator, ref: ExpertReference | None = None
) -> RacingDriver | ParkingDriver:
    """A novice drawn from the task's population."""
    if task_name == "racing":
        ref = ref or ExpertReference(task)
        return RacingDriver(task, draw_racing_driver(rng, ref.n_segments), rng, ref=ref)
    if task_name == "parking":
        return ParkingDriver(task, draw_parking_driver(rng), rng)
    raise ValueError(f"no synthetic driver for task {task_name!r}: racing | parking")
