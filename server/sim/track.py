"""A closed circuit: centreline resampled at a fixed arc-length step, track widths either side,
heading, curvature, and a nearest-point progress lookup. Loadable from a racetrack-database CSV
(`# x_m, y_m, w_tr_right_m, w_tr_left_m`, one centreline point per row, the loop implicit)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

DS = 2.0  # centreline sample spacing [m]


class PeriodicCubicSpline:
    """The C2 periodic cubic spline through (x[i], y[i]) with y[-1] == y[0]: the interpolant
    scipy's `CubicSpline(x, y, bc_type="periodic")` gives, in numpy alone, so that a
    participant's worker does not load scipy (~50 MB resident) for one spline.

    Second derivatives M_i solve, cyclically over i = 0..n-1 (h_i = x[i+1] - x[i]):
    h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1}
        = 6 ((y_{i+1} - y_i) / h_i - (y_i - y_{i-1}) / h_{i-1})."""

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        x, y = np.asarray(x, float), np.asarray(y, float)
        if y.ndim == 1:
            y = y[:, None]
        h = np.diff(x)
        if len(x) < 3 or np.any(h <= 0):
            raise ValueError("a periodic spline needs >= 3 strictly increasing knots")
        n = len(h)
        slope = np.diff(y, axis=0) / h[:, None]
        prev = np.roll(np.arange(n), 1)  # i - 1, cyclically
        a = np.zeros((n, n))
        a[np.arange(n), np.arange(n)] = 2.0 * (h[prev] + h)
        a[np.arange(n), prev] += h[prev]
        a[np.arange(n), (np.arange(n) + 1) % n] += h
        m = np.linalg.solve(a, 6.0 * (slope - slope[prev]))
        self.x, self.y, self.h = x, y, h
        self.m = np.vstack((m, m[:1]))  # M_n = M_0

    def __call__(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, float)
        i = np.clip(np.searchsorted(self.x, u, side="right") - 1, 0, len(self.h) - 1)
        t = (u - self.x[i])[:, None]
        h = self.h[i][:, None]
        m0, m1 = self.m[i], self.m[i + 1]
        y0, y1 = self.y[i], self.y[i + 1]
        b = (y1 - y0) / h - h * (2.0 * m0 + m1) / 6.0
        return y0 + t * (b + t * (m0 / 2.0 + t * (m1 - m0) / (6.0 * h)))


@njit(cache=True)
def _project_rows(
    P: np.ndarray,
    cl: np.ndarray,
    nl: np.ndarray,
    hint: np.ndarray,
    window: int,
    idx_out: np.ndarray,
    d_out: np.ndarray,
) -> None:
    """Nearest centreline sample to each point P[i] within +-window samples of hint[i]
    (window < 0: all samples), and its signed lateral offset along the left normal."""
    n = cl.shape[0]
    for i in range(P.shape[0]):
        best, bi = 1e300, 0
        if window < 0:
            lo, hi = 0, n
        else:
            lo, hi = hint[i] - window, hint[i] + window + 1
        for j in range(lo, hi):
            k = j % n
            dx, dy = P[i, 0] - cl[k, 0], P[i, 1] - cl[k, 1]
            d2 = dx * dx + dy * dy
            if d2 < best:
                best, bi = d2, k
        idx_out[i] = bi
        d_out[i] = (P[i, 0] - cl[bi, 0]) * nl[bi, 0] + (P[i, 1] - cl[bi, 1]) * nl[bi, 1]


@njit(cache=True)
def project_point(
    x: float, y: float, cl: np.ndarray, nl: np.ndarray, hint: int, window: int
) -> tuple[int, float]:
    """Scalar `_project_rows` for the live simulation's tick (no array allocation)."""
    n = cl.shape[0]
    best, bi = 1e300, 0
    lo, hi = (0, n) if window < 0 else (hint - window, hint + window + 1)
    for j in range(lo, hi):
        k = j % n
        dx, dy = x - cl[k, 0], y - cl[k, 1]
        d2 = dx * dx + dy * dy
        if d2 < best:
            best, bi = d2, k
    return bi, (x - cl[bi, 0]) * nl[bi, 0] + (y - cl[bi, 1]) * nl[bi, 1]


@dataclass
class Track:
    """A closed circuit sampled every `ds` metres (sample i is at arc length s[i] = i * ds)."""

    centerline: np.ndarray  # (N, 2)
    w_right: np.ndarray  # (N,) half-width to the right edge [m]
    w_left: np.ndarray  # (N,) half-width to the left edge [m]
    name: str = "track"
    ds: float = field(init=False)
    s: np.ndarray = field(init=False)
    heading: np.ndarray = field(init=False)
    curvature: np.ndarray = field(init=False)
    normal_left: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.centerline, dtype=float)
        if c.ndim != 2 or c.shape[1] != 2 or len(c) < 8:
            raise ValueError("centerline must be (N >= 8, 2)")
        self.centerline = c
        nxt = np.roll(c, -1, axis=0)
        seg = np.linalg.norm(nxt - c, axis=1)
        self.ds = float(seg.mean())
        self.s = np.arange(len(c)) * self.ds
        tang = np.roll(c, -1, axis=0) - np.roll(c, 1, axis=0)
        self.heading = np.arctan2(tang[:, 1], tang[:, 0])
        self.normal_left = np.stack((-np.sin(self.heading), np.cos(self.heading)), axis=1)
        dpsi = np.angle(np.exp(1j * (np.roll(self.heading, -1) - np.roll(self.heading, 1))))
        self.curvature = dpsi / (2.0 * self.ds)
        self.w_right = np.broadcast_to(np.asarray(self.w_right, float), (len(c),)).copy()
        self.w_left = np.broadcast_to(np.asarray(self.w_left, float), (len(c),)).copy()

    @property
    def length(self) -> float:
        return float(len(self.centerline) * self.ds)

    @property
    def n(self) -> int:
        return len(self.centerline)

    def edges(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Left and right edge polylines (N, 2), pushed outward by `margin`."""
        left = self.centerline + self.normal_left * (self.w_left + margin)[:, None]
        right = self.centerline - self.normal_left * (self.w_right + margin)[:, None]
        return left, right

    def offset_line(self, d: np.ndarray) -> np.ndarray:
        """Points at lateral offsets d (N,) (positive left) from the centreline."""
        return self.centerline + self.normal_left * np.asarray(d, float)[:, None]

    def project(
        self, xy: np.ndarray, hint: np.ndarray | int | None = None, window: int = 40
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest centreline sample index and signed lateral offset (positive left) of points
        (..., 2). With `hint` (a previous index) only +-`window` samples around it are searched."""
        P = np.ascontiguousarray(xy, dtype=float).reshape(-1, 2)
        idx = np.empty(len(P), dtype=np.int64)
        d = np.empty(len(P))
        if hint is None:
            h = np.zeros(len(P), dtype=np.int64)
            w = -1
        else:
            h = np.broadcast_to(np.asarray(hint, dtype=np.int64), (len(P),)).copy()
            w = window
        _project_rows(P, self.centerline, self.normal_left, h, w, idx, d)
        shape = np.shape(xy)[:-1]
        return idx.reshape(shape), d.reshape(shape)

    def progress(self, idx: np.ndarray | int) -> np.ndarray:
        """Arc length [m] of sample index/indices."""
        return np.asarray(idx) * self.ds

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def from_points(
        cls,
        pts: np.ndarray,
        w_right: np.ndarray | float,
        w_left: np.ndarray | float,
        name: str = "track",
        ds: float = DS,
    ) -> Track:
        """A periodic cubic spline through control points, resampled every ~ds metres."""
        pts = np.asarray(pts, float)
        if np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]
        wr = np.broadcast_to(np.asarray(w_right, float), (len(pts),))
        wl = np.broadcast_to(np.asarray(w_left, float), (len(pts),))
        closed = np.vstack((pts, pts[:1]))
        chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
        data = np.column_stack((closed, np.r_[wr, wr[:1]], np.r_[wl, wl[:1]]))
        spl = PeriodicCubicSpline(chord, data)
        # re-parameterise by true arc length
        fine = np.linspace(0.0, chord[-1], 20 * len(pts) + 2000)
        fxy = spl(fine)[:, :2]
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(fxy, axis=0), axis=1))]
        n = max(int(round(arc[-1] / ds)), 8)
        u = np.interp(np.arange(n) * arc[-1] / n, arc, fine)
        out = spl(u)
        return cls(out[:, :2], out[:, 2], out[:, 3], name=name)

    @classmethod
    def from_csv(cls, path: str | Path, ds: float = DS) -> Track:
        """Load a racetrack-database CSV: columns x_m, y_m, w_tr_right_m, w_tr_left_m."""
        path = Path(path)
        try:
            arr = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{path}: not a racetrack-database CSV ({exc})") from exc
        if arr.shape[1] != 4 or len(arr) < 4:
            raise ValueError(f"{path}: need >= 4 rows of x_m, y_m, w_tr_right_m, w_tr_left_m")
        if np.any(arr[:, 2:] <= 0):
            raise ValueError(f"{path}: track widths must be positive")
        return cls.from_points(arr[:, :2], arr[:, 2], arr[:, 3], name=path.stem, ds=ds)

    def to_csv(self, path: str | Path) -> None:
        np.savetxt(
            path,
            np.column_stack((self.centerline, self.w_right, self.w_left)),
            delimiter=",",
            fmt="%.4f",
            header="x_m,y_m,w_tr_right_m,w_tr_left_m",
        )


# Our circuit ("PSN Park"), counter-clockwise, start/finish on the main straight at the origin
# heading +x. Fast sweepers on the east side, a chicane on the back straight, and a long run
# down the west side into a tight left-hander that leads back onto the main straight.
PSN_PARK_POINTS = np.array(
    [
        [0.0, 0.0],
        [200.0, 0.0],
        [400.0, 0.0],
        [520.0, 10.0],  # main straight
        [620.0, 60.0],
        [680.0, 150.0],
        [700.0, 260.0],  # T1-T2 fast left sweeper
        [680.0, 360.0],
        [610.0, 420.0],
        [560.0, 470.0],  # T3 right, into the infield
        [560.0, 520.0],
        [600.0, 545.0],  # T4 hairpin-ish left
        [680.0, 570.0],
        [710.0, 640.0],
        [680.0, 730.0],
        [600.0, 775.0],  # T5 long left
        [500.0, 780.0],
        [400.0, 780.0],  # back straight
        [360.0, 780.0],
        [340.0, 784.0],
        [325.0, 796.0],
        [305.0, 798.0],
        [290.0, 786.0],
        [270.0, 780.0],  # chicane (left-right)
        [180.0, 780.0],
        [90.0, 760.0],
        [20.0, 710.0],  # T7 fast left
        [-20.0, 640.0],
        [-80.0, 590.0],
        [-150.0, 560.0],  # T8 right kink, T9 left
        [-200.0, 500.0],
        [-215.0, 400.0],
        [-215.0, 250.0],  # west straight
        [-215.0, 100.0],
        [-215.0, 50.0],
        [-210.0, 22.0],
        [-195.0, 5.0],
        [-170.0, 0.0],
        [-120.0, 0.0],
        [-60.0, 0.0],  # T10 tight left, entered fast
    ]
)
TRACK_HALF_WIDTH = 6.0  # 12 m wide


def psn_park() -> Track:
    return Track.from_points(PSN_PARK_POINTS, TRACK_HALF_WIDTH, TRACK_HALF_WIDTH, name="psn_park")
