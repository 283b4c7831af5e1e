"""A scripted perfect-information driver: pure pursuit on a path with a speed reference, used to
record the expert laps and by tests. (The assistance's expert controllers live in server/control.)

Pure pursuit (rear axle at distance lr behind the CoG): with the target point at lookahead L_d
along the path and alpha its bearing in the body frame, delta = atan(2 L sin(alpha) / L_d); the
steer command divides by the vehicle's speed-dependent full lock. Speed: a proportional
acceleration command on v_ref taken `preview` seconds ahead, split into throttle and brake."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.sim.vehicle import VX, VY, YAW, VehicleParams, X, Y


@dataclass
class PathFollower:
    path: np.ndarray  # (N, 2) closed (or open) path
    speed: np.ndarray  # (N,) reference speed [m/s] (negative: reverse)
    params: VehicleParams
    closed: bool = True
    lookahead_min: float = 7.0  # [m]
    lookahead_time: float = 0.45  # [s]
    preview: float = 0.35  # [s]
    k_speed: float = 0.8  # [1/s] acceleration per m/s of speed error, in g
    window: int = 60
    k_yaw: float = 0.08  # [rad per rad/s] yaw-rate damping gain

    def __post_init__(self) -> None:
        self.path = np.asarray(self.path, float)
        self.speed = np.asarray(self.speed, float)
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self.ds = float(np.mean(seg))
        self._hint: np.ndarray | None = None

    def reset(self) -> None:
        self._hint = None

    def nearest(self, xy: np.ndarray) -> np.ndarray:
        n = len(self.path)
        if self._hint is None or len(self._hint) != len(xy):
            d2 = ((xy[:, None, :] - self.path[None, :, :]) ** 2).sum(-1)
            idx = d2.argmin(axis=1)
        else:
            cand = self._hint[:, None] + np.arange(-self.window // 4, self.window)
            cand = cand % n if self.closed else np.clip(cand, 0, n - 1)
            d2 = ((xy[:, None, :] - self.path[cand]) ** 2).sum(-1)
            idx = cand[np.arange(len(xy)), d2.argmin(axis=1)]
        self._hint = idx
        return idx

    def __call__(self, state: np.ndarray, _k: int = 0) -> np.ndarray:
        """Controls (..., 3) for states (..., 7)."""
        S = np.atleast_2d(state)
        p = self.params
        n = len(self.path)
        idx = self.nearest(S[:, [X, Y]])
        v = np.hypot(S[:, VX], S[:, VY])
        ld = np.maximum(self.lookahead_min, self.lookahead_time * v)
        ahead = idx + np.round(ld / self.ds).astype(int)
        ahead = ahead % n if self.closed else np.minimum(ahead, n - 1)
        tgt = self.path[ahead]
        c, s = np.cos(S[:, YAW]), np.sin(S[:, YAW])
        rx, ry = S[:, X] - p.lr * c, S[:, Y] - p.lr * s  # rear axle
        dx, dy = tgt[:, 0] - rx, tgt[:, 1] - ry
        reverse = self.speed[idx] < 0
        bx = dx * c + dy * s
        by = -dx * s + dy * c
        bx = np.where(reverse, -bx, bx)
        alpha = np.arctan2(by, bx)
        dist = np.maximum(np.hypot(dx, dy), 1e-3)
        delta = np.arctan(2.0 * p.wheelbase * np.sin(alpha) / dist)
        delta = np.where(reverse, -delta, delta)
        # yaw-rate damping: countersteer when the car rotates faster than the path asks for
        kap = 2.0 * np.sin(alpha) / dist
        delta = delta - self.k_yaw * (S[:, 5] - S[:, VX] * kap) * np.where(reverse, 0.0, 1.0)
        lock = p.delta_max / (1.0 + (np.abs(S[:, VX]) / p.v_steer) ** 2)
        steer = np.clip(delta / lock, -1.0, 1.0)
        pv = idx + np.round(self.preview * np.maximum(v, 1.0) / self.ds).astype(int)
        pv = pv % n if self.closed else np.minimum(pv, n - 1)
        v_ref = self.speed[pv]
        signed_v = S[:, VX]
        err = np.where(reverse, signed_v - v_ref, v_ref - signed_v)  # > 0: speed up
        a = self.k_speed * err
        # no more throttle than the rear tyres can take beside the cornering force
        lat = np.abs(S[:, VX] * S[:, 5]) / (p.mu * 9.81)
        fwd_pedal = np.clip(a, 0.0, 1.0) * np.clip(1.5 * (1.0 - lat * lat), 0.0, 1.0)
        brk_pedal = np.clip(-a, 0.0, 1.0)
        throttle = np.where(reverse, brk_pedal, fwd_pedal)
        brake = np.where(reverse, fwd_pedal, brk_pedal)  # brake drives in reverse
        out = np.column_stack((steer, throttle, brake))
        return out.reshape(np.shape(state)[:-1] + (3,))
