"""Learnability estimators phi_zpd by the paper's two-model approach (Sections 3.2, 4, 5).

rho_sa is fitted on states of assisted episodes and rho_ua on states of unassisted ones, each
state labelled with the return that followed it; phi_zpd(s) = normalise(rho_sa(s) - rho_ua(s)).

Normalisation (`Normalisation`), chosen at fit time, fitted on the training states' gaps:
- "affine" (the default: Section 4's "affine normalization of the output difference", which
  Section 5 follows for the driving tasks): phi = clip((gap - lo) / (hi - lo), 0, 1) with lo, hi
  the 1st and 99th percentiles of the gaps, so the state where assistance helps least scores 0
  and where it helps most 1;
- "sigmoid" (Section 3): phi = 1 / (1 + exp(-gap / s)), s the gaps' standard deviation (a zero
  gap scores 0.5);
- "clipped": phi = clip(gap / scale, 0, 1), scale the 99th percentile of the positive gaps: an
  affine map anchored at a zero gap, so every state where assistance does not help (too easy,
  too hard, or hurt by help) scores exactly 0. The shipped defaults were fitted with it.

Three implementations behind one interface: LinearZPD (racing), TableZPD (parking), MLPZPD
(generic; LunarLander)."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
from numba import njit

from server.sim.track import project_point

DATA_DIR = Path(__file__).resolve().parent / "data"
SCALE_QUANTILE = 99.0
NORMS = ("affine", "sigmoid", "clipped")


@dataclass(frozen=True)
class Normalisation:
    """How a gap rho_sa - rho_ua becomes phi in [0, 1] (module docstring): `a`, `b` are lo, hi
    (affine), the spread (sigmoid) or the scale (clipped)."""

    kind: str
    a: float
    b: float = 0.0

    @classmethod
    def fitted(cls, kind: str, gaps: np.ndarray) -> Normalisation:
        g = np.asarray(gaps, float)
        if kind == "affine":
            lo, hi = (float(v) for v in np.percentile(g, [100 - SCALE_QUANTILE, SCALE_QUANTILE]))
            return cls(kind, lo, hi if hi > lo else lo + 1.0)
        if kind == "sigmoid":
            sd = float(g.std())
            return cls(kind, sd if sd > 0 else 1.0)
        if kind == "clipped":
            pos = g[g > 0]
            scale = float(np.percentile(pos, SCALE_QUANTILE)) if len(pos) else 1.0
            return cls(kind, scale if scale > 0 else 1.0)
        raise ValueError(f"unknown phi normalisation {kind!r}: use {', '.join(NORMS)}")

    def __call__(self, gap: np.ndarray) -> np.ndarray:
        if self.kind == "affine":
            return np.clip((gap - self.a) / (self.b - self.a), 0.0, 1.0)
        if self.kind == "sigmoid":
            return 0.5 * (1.0 + np.tanh(0.5 * gap / self.a))  # 1 / (1 + e^-x), overflow-free
        return np.clip(gap / self.a, 0.0, 1.0)

    def one(self, gap: float) -> float:
        """The same for one number, without numpy (PSN asks once a tick)."""
        if self.kind == "affine":
            return min(max((gap - self.a) / (self.b - self.a), 0.0), 1.0)
        if self.kind == "sigmoid":
            return 0.5 * (1.0 + math.tanh(0.5 * gap / self.a))
        return min(max(gap / self.a, 0.0), 1.0)

    def to_dict(self) -> dict[str, Any]:
        """The clipped form is stored as `scale` alone, as it always was, so the shipped
        estimators' content (and hash) is what it was."""
        if self.kind == "clipped":
            return {"scale": self.a}
        return {"scale": None, "norm": {"kind": self.kind, "a": self.a, "b": self.b}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation | None:
        if d.get("norm") is not None:
            n = d["norm"]
            return cls(str(n["kind"]), float(n["a"]), float(n.get("b", 0.0)))
        return None if d.get("scale") is None else cls("clipped", float(d["scale"]))


def _as_2d(states: np.ndarray) -> np.ndarray:
    s = np.asarray(states, dtype=float)
    if s.ndim == 1:
        s = s[None, :]
    if s.ndim != 2:
        raise ValueError(f"states must be (N, d), got shape {s.shape}")
    return s


def _check_fit_inputs(
    states_sa: np.ndarray, returns_sa: np.ndarray, states_ua: np.ndarray, returns_ua: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    xs, xu = _as_2d(states_sa), _as_2d(states_ua)
    rs, ru = np.asarray(returns_sa, float).ravel(), np.asarray(returns_ua, float).ravel()
    if len(xs) != len(rs) or len(xu) != len(ru):
        raise ValueError("each state needs exactly one return")
    if len(xs) == 0 or len(xu) == 0:
        raise ValueError("phi_zpd needs both assisted and unassisted states")
    if xs.shape[1] != xu.shape[1]:
        raise ValueError("assisted and unassisted states differ in dimension")
    if not (np.isfinite(xs).all() and np.isfinite(xu).all()):
        raise ValueError("states contain NaN or inf")
    if not (np.isfinite(rs).all() and np.isfinite(ru).all()):
        raise ValueError("returns contain NaN or inf")
    return xs, rs, xu, ru


class ZPDEstimator:
    """Common part: the gap rho_sa - rho_ua and its normalisation into [0, 1]."""

    kind = "base"

    def __init__(self) -> None:
        self.norm: Normalisation | None = None

    # -- to implement --------------------------------------------------------------------
    def _fit_models(self, xs: np.ndarray, rs: np.ndarray, xu: np.ndarray, ru: np.ndarray) -> None:
        raise NotImplementedError

    def gap(self, states: np.ndarray) -> np.ndarray:
        """rho_sa(s) - rho_ua(s): predicted return gained by assistance."""
        raise NotImplementedError

    def rho(self, states: np.ndarray, assisted: bool) -> np.ndarray:
        """rho_sa(s) (assisted) or rho_ua(s): the predicted return after each state."""
        raise NotImplementedError

    def posterior(
        self,
        states_sa: np.ndarray,
        returns_sa: np.ndarray,
        states_ua: np.ndarray,
        returns_ua: np.ndarray,
        prior_weight: float,
    ) -> ZPDEstimator:
        """A new estimator refitted on one learner's data on top of this one as the prior
        (Algorithm 1's UpdateZPD during a study): the prior counts as `prior_weight` of the
        learner's own data points, so a learner with little data stays near it. The
        normalisation is the prior's, so that phi keeps the population's units."""
        raise NotImplementedError(f"a {self.kind} phi_zpd cannot be refitted on a prior")

    def _params(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def _from_params(cls, p: dict[str, Any]) -> ZPDEstimator:
        raise NotImplementedError

    # -- shared --------------------------------------------------------------------------
    def fit(
        self,
        states_sa: np.ndarray,
        returns_sa: np.ndarray,
        states_ua: np.ndarray,
        returns_ua: np.ndarray,
        norm: str = "affine",
    ) -> Self:
        """Fit rho_sa, rho_ua and the normalisation `norm` (module docstring) of their gap."""
        if norm not in NORMS:
            raise ValueError(f"unknown phi normalisation {norm!r}: use {', '.join(NORMS)}")
        xs, rs, xu, ru = _check_fit_inputs(states_sa, returns_sa, states_ua, returns_ua)
        self._fit_models(xs, rs, xu, ru)
        self.norm = Normalisation.fitted(norm, self.gap(np.concatenate([xs, xu])))
        return self

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """phi_zpd(s) in [0, 1] for states (N, d) -> (N,)."""
        if self.norm is None:
            raise RuntimeError("phi_zpd estimator is not fitted")
        return self.norm(self.gap(_as_2d(states)))

    def to_dict(self) -> dict[str, Any]:
        norm = self.norm.to_dict() if self.norm is not None else {"scale": None}
        return {"kind": self.kind, **norm, **self._params()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ZPDEstimator:
        est = cls._from_params(d)
        est.norm = Normalisation.from_dict(d)
        return est


# -- racing: linear regression on track-frame features ----------------------------------------


def _track(name: str) -> Any:
    """A shipped circuit by name (an estimator is trained on, and valid for, one track)."""
    from server.sim.track import psn_park

    tracks = {"psn_park": psn_park}
    if name not in tracks:
        raise ValueError(f"unknown track {name!r} for a racing phi_zpd; known: {sorted(tracks)}")
    return tracks[name]()


COARSE = 8  # centreline samples (16 m) per sample of the coarse projection


@njit(cache=True)
def _feature_rows(
    st: np.ndarray,
    cl: np.ndarray,
    nl: np.ndarray,
    coarse_cl: np.ndarray,
    coarse_nl: np.ndarray,
    w_left: np.ndarray,
    w_right: np.ndarray,
    heading: np.ndarray,
    ds: float,
    centres: np.ndarray,
    spacing: float,
    length: float,
    v_scale: float,
    out: np.ndarray,
) -> None:
    """LinearZPD's feature rows f(s) of states st (N, 7) into out (N, 6 + 5 K), one state at a
    time: the live tick asks for one state at 60 Hz, where numpy's per-call cost was ~0.3 ms
    and a fifth of a PSN tick (docs/performance.md)."""
    for i in range(st.shape[0]):
        x, y = st[i, 0], st[i, 1]
        # track frame, coarse to fine: the nearest of every COARSE-th centreline sample, then
        # a window search around it (a tenth of an exhaustive search)
        ci, _ = project_point(x, y, coarse_cl, coarse_nl, 0, -1)
        idx, d = project_point(x, y, cl, nl, ci * COARSE, COARSE)
        half = w_left[idx] if d >= 0 else w_right[idx]
        u = d / max(half, 1e-6)
        psi = (st[i, 2] - heading[idx] + math.pi) % (2 * math.pi) - math.pi
        v = math.hypot(st[i, 3], st[i, 4]) / v_scale
        s = idx * ds
        out[i, 0], out[i, 1], out[i, 2] = 1.0, u, u * u
        out[i, 3], out[i, 4], out[i, 5] = psi, v, v * v
        uu = u * u
        for k in range(centres.shape[0]):
            dk = (s - centres[k] + length / 2) % length - length / 2
            g = math.exp(-0.5 * (dk / spacing) ** 2)
            b = 6 + 5 * k
            out[i, b], out[i, b + 1], out[i, b + 2] = g, g * u, g * uu
            out[i, b + 3], out[i, b + 4] = g * psi, g * v


class LinearZPD(ZPDEstimator):
    """rho(s) = w . f(s), ridge least squares (Section 5.1: "a Linear Regression model"), on
    features of the state in the track's frame, which is what tells one racing line from
    another at the same place:

    - u = d / w: lateral offset from the centreline, as a share of the half-width (-1 right
      edge, +1 left edge); u^2 tells the middle from both edges;
    - psi: heading relative to the track's tangent (rad, wrapped): pointing into or out of a
      corner;
    - v: speed |(vx, vy)| divided by the fastest training speed;
    - position along the track: periodic Gaussian bumps g_k(s) every `spacing_m` metres of arc
      length (width `spacing_m`), so that the model can vary around the lap.

    f(s) = [1, u, u^2, psi, v, v^2] followed by g_k(s) * [1, u, u^2, psi, v] for every bump k:
    learnability may depend on the line (u), the attitude (psi) and the speed (v) differently at
    each part of the track. 40 m bumps resolve a corner (entry, apex, exit are 40-80 m apart on
    PSN Park) while each keeps thousands of training states at 10 Hz.

    States are the sim's vehicle state (N, 7): x, y, yaw, vx, vy, yaw_rate, steer."""

    kind = "linear"
    N_LOCAL = 5  # local terms per bump: 1, u, u^2, psi, v

    def __init__(
        self, track: str = "psn_park", spacing_m: float = 40.0, ridge: float = 1e-3
    ) -> None:
        super().__init__()
        self.track_name, self.spacing_m, self.ridge = track, float(spacing_m), float(ridge)
        self.track = _track(track)
        tr = self.track
        self._coarse_cl = np.ascontiguousarray(tr.centerline[::COARSE])
        self._coarse_nl = np.ascontiguousarray(tr.normal_left[::COARSE])
        self.n_bumps = max(int(round(self.track.length / self.spacing_m)), 1)
        self.centres = np.arange(self.n_bumps) * (self.track.length / self.n_bumps)
        self.v_scale = 1.0
        self.w_sa: np.ndarray | None = None
        self.w_ua: np.ndarray | None = None
        self._one: tuple[np.ndarray, np.ndarray] | None = None  # phi_one's row and weight gap

    def features(self, states: np.ndarray) -> np.ndarray:
        st = np.ascontiguousarray(_as_2d(states))
        out = np.empty((len(st), 6 + self.N_LOCAL * self.n_bumps))
        self._fill(st, out)
        return out

    def _fill(self, st: np.ndarray, out: np.ndarray) -> None:
        tr = self.track
        _feature_rows(
            st,
            tr.centerline,
            tr.normal_left,
            self._coarse_cl,
            self._coarse_nl,
            tr.w_left,
            tr.w_right,
            tr.heading,
            float(tr.ds),
            self.centres,
            self.spacing_m,
            float(tr.length),
            self.v_scale,
            out,
        )

    def phi_one(self, state: np.ndarray) -> float:
        """phi_zpd of one state (d,) as a float, what PSN asks once a tick for alpha'
        (Algorithm 1, line 13; `AssistancePolicy.phi_of`): the batch's arithmetic on one state,
        in a feature row and a weight gap kept between calls. No arrays are made: 137 against
        206 us on a tick paced at 60 Hz, whose caches are cold (docs/performance.md)."""
        if self.norm is None or self.w_sa is None or self.w_ua is None:
            raise RuntimeError("LinearZPD is not fitted")
        if self._one is None:
            self._one = (np.empty((1, 6 + self.N_LOCAL * self.n_bumps)), self.w_sa - self.w_ua)
        row, w_gap = self._one
        self._fill(np.ascontiguousarray(state, dtype=np.float64).reshape(1, -1), row)
        return self.norm.one(float(row[0] @ w_gap))

    def _solve(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        f = self.features(x)
        a = f.T @ f + self.ridge * len(f) * np.eye(f.shape[1])
        a[0, 0] -= self.ridge * len(f)  # do not shrink the intercept
        return np.linalg.solve(a, f.T @ r)

    def _fit_models(self, xs: np.ndarray, rs: np.ndarray, xu: np.ndarray, ru: np.ndarray) -> None:
        allx = np.concatenate([xs, xu])
        self.v_scale = max(float(np.hypot(allx[:, 3], allx[:, 4]).max()), 1e-6)
        self.w_sa = self._solve(xs, rs)
        self.w_ua = self._solve(xu, ru)
        self._one = None  # phi_one's weight gap is the old one's

    def gap(self, states: np.ndarray) -> np.ndarray:
        if self.w_sa is None or self.w_ua is None:
            raise RuntimeError("LinearZPD is not fitted")
        return self.features(states) @ (self.w_sa - self.w_ua)

    def rho(self, states: np.ndarray, assisted: bool) -> np.ndarray:
        w = self.w_sa if assisted else self.w_ua
        if w is None:
            raise RuntimeError("LinearZPD is not fitted")
        return self.features(states) @ w

    def _solve_towards(self, x: np.ndarray, r: np.ndarray, w0: np.ndarray, k: float) -> np.ndarray:
        """argmin |F w - r|^2 + sum_j lam_j (w_j - w0_j)^2 with lam_j = k times the learner's
        mean squared feature j: on every feature the prior weighs as k of the learner's states
        (their share of it is n / (n + k)). A feature the learner never visited (a bump of the
        track they have not driven) keeps the prior's weight."""
        if len(x) == 0:
            return w0.copy()
        f = self.features(x)
        lam = k * np.maximum((f * f).mean(axis=0), 1e-9)
        a = f.T @ f + np.diag(lam)
        return np.linalg.solve(a, f.T @ r + lam * w0)

    def posterior(
        self,
        states_sa: np.ndarray,
        returns_sa: np.ndarray,
        states_ua: np.ndarray,
        returns_ua: np.ndarray,
        prior_weight: float,
    ) -> LinearZPD:
        if self.w_sa is None or self.w_ua is None or self.norm is None:
            raise RuntimeError("the prior LinearZPD is not fitted")
        xs, rs = _as_2d(states_sa).reshape(-1, 7), np.asarray(returns_sa, float).ravel()
        xu, ru = _as_2d(states_ua).reshape(-1, 7), np.asarray(returns_ua, float).ravel()
        if len(xs) + len(xu) == 0:
            raise ValueError("no states of the learner to refit on")
        est = LinearZPD(self.track_name, self.spacing_m, self.ridge)
        est.v_scale, est.norm = self.v_scale, self.norm  # the prior's units
        est.w_sa = self._solve_towards(xs, rs, self.w_sa, prior_weight)
        est.w_ua = self._solve_towards(xu, ru, self.w_ua, prior_weight)
        return est

    def _params(self) -> dict[str, Any]:
        return {
            "track": self.track_name,
            "spacing_m": self.spacing_m,
            "ridge": self.ridge,
            "v_scale": self.v_scale,
            "w_sa": None if self.w_sa is None else self.w_sa.tolist(),
            "w_ua": None if self.w_ua is None else self.w_ua.tolist(),
        }

    @classmethod
    def _from_params(cls, p: dict[str, Any]) -> LinearZPD:
        if "track" not in p:
            raise ValueError(
                "this racing phi_zpd was stored by an older version (position bumps "
                "without track-frame features); retrain it: psnlab zpd train"
            )
        est = cls(track=p["track"], spacing_m=p["spacing_m"], ridge=p["ridge"])
        est.v_scale = float(p["v_scale"])
        est.w_sa = np.asarray(p["w_sa"], float)
        est.w_ua = np.asarray(p["w_ua"], float)
        return est


# -- parking: a discretised table over approach states -----------------------------------------


class TableZPD(ZPDEstimator):
    """rho_sa, rho_ua = the average return (minus parking time) of assisted and unassisted
    trials whose approach ended in each cell of a grid over (x, y[, yaw]) (Section 5.2).

    A cell with data in only one condition, or none, takes the gap of the nearest cell that has
    both (grid distance), so that every approach state has an estimate."""

    kind = "table"

    def __init__(
        self, edges: list[np.ndarray] | list[list[float]], columns: tuple[int, ...] = (0, 1)
    ) -> None:
        super().__init__()
        self.edges = [np.asarray(e, float) for e in edges]
        self.columns = tuple(int(c) for c in columns)
        if len(self.edges) != len(self.columns):
            raise ValueError("one edge array per state column")
        if any(len(e) < 2 or np.any(np.diff(e) <= 0) for e in self.edges):
            raise ValueError("edges must be increasing with at least two values")
        self.shape = tuple(len(e) - 1 for e in self.edges)
        self.table_gap: np.ndarray | None = None
        self.mean_sa: np.ndarray | None = None  # rho_sa, rho_ua per cell (NaN: no data)
        self.mean_ua: np.ndarray | None = None
        self.count_sa = np.zeros(self.shape, int)
        self.count_ua = np.zeros(self.shape, int)

    def cells(self, states: np.ndarray) -> tuple[np.ndarray, ...]:
        s = _as_2d(states)
        return tuple(
            np.clip(np.searchsorted(e, s[:, c], side="right") - 1, 0, len(e) - 2)
            for e, c in zip(self.edges, self.columns, strict=True)
        )

    def _mean_table(self, x: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.ravel_multi_index(self.cells(x), self.shape)
        n = np.bincount(idx, minlength=int(np.prod(self.shape)))
        tot = np.bincount(idx, weights=r, minlength=int(np.prod(self.shape)))
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(n > 0, tot / np.maximum(n, 1), np.nan)
        return mean.reshape(self.shape), n.reshape(self.shape)

    def _fit_models(self, xs: np.ndarray, rs: np.ndarray, xu: np.ndarray, ru: np.ndarray) -> None:
        self.mean_sa, self.count_sa = self._mean_table(xs, rs)
        self.mean_ua, self.count_ua = self._mean_table(xu, ru)
        if not np.isfinite(self.mean_sa - self.mean_ua).any():
            raise ValueError("no cell has both assisted and unassisted trials")
        self.table_gap = _nearest_filled(self.mean_sa - self.mean_ua)

    def gap(self, states: np.ndarray) -> np.ndarray:
        if self.table_gap is None:
            raise RuntimeError("TableZPD is not fitted")
        return self.table_gap[self.cells(states)]

    def rho(self, states: np.ndarray, assisted: bool) -> np.ndarray:
        m = self.mean_sa if assisted else self.mean_ua
        if m is None:
            raise RuntimeError("this TableZPD keeps no per-cell returns (retrain it)")
        return _nearest_filled(m)[self.cells(states)]

    def posterior(
        self,
        states_sa: np.ndarray,
        returns_sa: np.ndarray,
        states_ua: np.ndarray,
        returns_ua: np.ndarray,
        prior_weight: float,
    ) -> TableZPD:
        """Per cell: where the learner has attempts in both conditions, the gap is the
        weighted mean of theirs (weight: the fewer of their two counts) and the prior's
        (weight `prior_weight`); elsewhere the prior's."""
        if self.table_gap is None or self.norm is None:
            raise RuntimeError("the prior TableZPD is not fitted")
        m_sa, n_sa = self._mean_table(_as_2d(states_sa), np.asarray(returns_sa, float).ravel())
        m_ua, n_ua = self._mean_table(_as_2d(states_ua), np.asarray(returns_ua, float).ravel())
        if n_sa.sum() + n_ua.sum() == 0:
            raise ValueError("no states of the learner to refit on")
        n = np.minimum(n_sa, n_ua).astype(float)
        own = np.where(n > 0, m_sa - m_ua, 0.0)
        est = TableZPD(self.edges, self.columns)
        est.table_gap = (n * own + prior_weight * self.table_gap) / (n + prior_weight)
        est.norm, est.count_sa, est.count_ua = self.norm, n_sa, n_ua
        return est

    def _params(self) -> dict[str, Any]:
        return {
            "edges": [e.tolist() for e in self.edges],
            "columns": list(self.columns),
            "table_gap": None if self.table_gap is None else self.table_gap.tolist(),
            **{  # NaN (no data) as null; absent on older tables, whose content is unchanged
                name: _nullable(m)
                for name, m in (("mean_sa", self.mean_sa), ("mean_ua", self.mean_ua))
                if m is not None
            },
            "count_sa": self.count_sa.tolist(),
            "count_ua": self.count_ua.tolist(),
        }

    @classmethod
    def _from_params(cls, p: dict[str, Any]) -> TableZPD:
        est = cls(p["edges"], tuple(p["columns"]))
        est.table_gap = None if p["table_gap"] is None else np.asarray(p["table_gap"], float)
        for name in ("mean_sa", "mean_ua"):
            if p.get(name) is not None:
                setattr(est, name, np.array(p[name], dtype=float))  # None -> NaN: no data
        est.count_sa = np.asarray(p["count_sa"], int)
        est.count_ua = np.asarray(p["count_ua"], int)
        return est


def _nullable(m: np.ndarray) -> list[Any]:
    """An array as nested lists with NaN as None (JSON's null)."""
    o = m.astype(object)
    o[~np.isfinite(m)] = None
    out: list[Any] = o.tolist()
    return out


def _nearest_filled(g: np.ndarray) -> np.ndarray:
    """A table whose NaN cells take the value of the nearest finite cell (grid distance)."""
    known = np.argwhere(np.isfinite(g))
    if len(known) == 0:
        raise ValueError("the table has no cell with data")
    filled = g.copy()
    for cell in np.argwhere(~np.isfinite(g)):
        k = known[np.argmin(((known - cell) ** 2).sum(1))]
        filled[tuple(cell)] = g[tuple(k)]
    return filled


# -- generic: two small MLPs (Section 4: 3 layers, hidden 16) ----------------------------------


def _mlp_forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    h = x
    for i, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h[:, 0]


class MLPZPD(ZPDEstimator):
    """rho_sa and rho_ua are 3-layer MLPs (d -> 16 -> 16 -> 1, ReLU), fitted with torch on
    standardised inputs and returns; inference is plain numpy (microseconds, no torch in a tick).
    """

    kind = "mlp"

    def __init__(self, hidden: int = 16, epochs: int = 400, lr: float = 1e-2, seed: int = 0):
        super().__init__()
        self.hidden, self.epochs, self.lr, self.seed = hidden, epochs, lr, seed
        self.x_mean: np.ndarray | None = None
        self.x_std: np.ndarray | None = None
        self.r_mean, self.r_std = 0.0, 1.0
        self.rho_sa: list[tuple[np.ndarray, np.ndarray]] = []
        self.rho_ua: list[tuple[np.ndarray, np.ndarray]] = []

    def _train_one(self, x: np.ndarray, r: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        import torch

        torch.set_num_threads(1)
        torch.manual_seed(self.seed)
        d, h = x.shape[1], self.hidden
        net = torch.nn.Sequential(
            torch.nn.Linear(d, h),
            torch.nn.ReLU(),
            torch.nn.Linear(h, h),
            torch.nn.ReLU(),
            torch.nn.Linear(h, 1),
        )
        opt = torch.optim.Adam(net.parameters(), lr=self.lr)
        xt = torch.as_tensor((x - self.x_mean) / self.x_std, dtype=torch.float32)
        rt = torch.as_tensor((r - self.r_mean) / self.r_std, dtype=torch.float32)[:, None]
        for _ in range(self.epochs):
            opt.zero_grad()
            loss = torch.nn.functional.mse_loss(net(xt), rt)
            loss.backward()
            opt.step()
        return [
            (m.weight.detach().numpy().astype(float), m.bias.detach().numpy().astype(float))
            for m in net
            if isinstance(m, torch.nn.Linear)
        ]

    def _fit_models(self, xs: np.ndarray, rs: np.ndarray, xu: np.ndarray, ru: np.ndarray) -> None:
        allx, allr = np.concatenate([xs, xu]), np.concatenate([rs, ru])
        self.x_mean, self.x_std = allx.mean(0), allx.std(0) + 1e-8
        self.r_mean, self.r_std = float(allr.mean()), float(allr.std() + 1e-8)
        self.rho_sa = self._train_one(xs, rs)
        self.rho_ua = self._train_one(xu, ru)

    def rho(self, states: np.ndarray, assisted: bool) -> np.ndarray:
        if not self.rho_sa or self.x_mean is None:
            raise RuntimeError("MLPZPD is not fitted")
        x = (_as_2d(states) - self.x_mean) / self.x_std
        out = _mlp_forward(self.rho_sa if assisted else self.rho_ua, x)
        return out * self.r_std + self.r_mean

    def gap(self, states: np.ndarray) -> np.ndarray:
        return self.rho(states, True) - self.rho(states, False)

    def _params(self) -> dict[str, Any]:
        def enc(layers: list[tuple[np.ndarray, np.ndarray]]) -> list[list[Any]]:
            return [[w.tolist(), b.tolist()] for w, b in layers]

        return {
            "hidden": self.hidden,
            "epochs": self.epochs,
            "lr": self.lr,
            "seed": self.seed,
            "x_mean": None if self.x_mean is None else self.x_mean.tolist(),
            "x_std": None if self.x_std is None else self.x_std.tolist(),
            "r_mean": self.r_mean,
            "r_std": self.r_std,
            "rho_sa": enc(self.rho_sa),
            "rho_ua": enc(self.rho_ua),
        }

    @classmethod
    def _from_params(cls, p: dict[str, Any]) -> MLPZPD:
        est = cls(p["hidden"], p["epochs"], p["lr"], p["seed"])
        est.x_mean = None if p["x_mean"] is None else np.asarray(p["x_mean"], float)
        est.x_std = None if p["x_std"] is None else np.asarray(p["x_std"], float)
        est.r_mean, est.r_std = float(p["r_mean"]), float(p["r_std"])

        def dec(v: list[list[Any]]) -> list[tuple[np.ndarray, np.ndarray]]:
            return [(np.asarray(w, float), np.asarray(b, float)) for w, b in v]

        est.rho_sa, est.rho_ua = dec(p["rho_sa"]), dec(p["rho_ua"])
        return est


# -- one way in and out ------------------------------------------------------------------------

KINDS: dict[str, type[ZPDEstimator]] = {"linear": LinearZPD, "table": TableZPD, "mlp": MLPZPD}


def from_dict(d: dict[str, Any]) -> ZPDEstimator:
    """Rebuild any estimator from its `to_dict()`."""
    kind = d.get("kind")
    if kind not in KINDS:
        raise ValueError(f"unknown phi_zpd estimator kind {kind!r}; known: {sorted(KINDS)}")
    return KINDS[kind].from_dict(d)


def content_sha256(d: dict[str, Any]) -> str:
    """The identity of an estimator: SHA-256 of its `to_dict()` as sorted, compact JSON. A
    stored estimator read back (SQLite or PostgreSQL JSON) hashes to the same value."""
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False, default=float)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def feature_set(d: dict[str, Any]) -> str:
    """What an estimator's inputs mean, so that it is only used where they mean the same:
    `linear:<track>` (racing's track-frame features of one circuit), `table:<columns>` (a grid
    over state columns, parking's x, y) or `mlp:<dimension>`."""
    kind = d.get("kind")
    if kind == "linear":
        return f"linear:{d.get('track')}"
    if kind == "table":
        return "table:" + ",".join("x y yaw vx vy yaw_rate steer".split()[c] for c in d["columns"])
    if kind == "mlp":
        return f"mlp:{len(d.get('x_mean') or [])}"
    raise ValueError(f"unknown phi_zpd estimator kind {kind!r}; known: {sorted(KINDS)}")


def default_path(task: str) -> Path:
    return DATA_DIR / f"zpd_{task}.json"


def shipped(task: str) -> dict[str, Any]:
    """The file shipped with the code for `task`: {"estimator": to_dict(), "provenance": ...}.
    A database imports it once as the task's version 0 (server/study/estimators.py); studies
    then run on the stored copy, so a new shipped file changes no existing study."""
    p = default_path(task)
    if not p.exists():
        raise FileNotFoundError(f"no default phi_zpd estimator for task {task!r} at {p}")
    data: dict[str, Any] = json.loads(p.read_text())
    return data


def load_default(task: str) -> ZPDEstimator:
    """The estimator shipped for `task`, for offline use (benchmarks, plots, notebooks); the
    platform's trials load theirs from the database."""
    return from_dict(shipped(task)["estimator"])
