"""Top-down PNGs of the two worlds (`psnlab plot track`, `psnlab plot parking`), with the expert
trajectories coloured by speed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Polygon

from server.sim.geometry import Box, WorldGeometry

GRASS, ASPHALT, BARRIER = "#6b8f47", "#3c3c3c", "#d9d9d9"


def _road(ax: plt.Axes, geo: WorldGeometry) -> None:
    for left, right in geo.road_strips:
        if geo.road_closed:
            ring = np.vstack((left, left[:1], right[:1], right[::-1]))
            ax.add_patch(Polygon(ring, closed=True, fc=ASPHALT, ec="none", zorder=1))
        else:
            ax.add_patch(
                Polygon(
                    np.vstack((left, right[::-1])), closed=True, fc=ASPHALT, ec="none", zorder=1
                )
            )


def _box(ax: plt.Axes, b: Box, **kw: object) -> None:
    ax.add_patch(Polygon(b.corners(), closed=True, **kw))


def _speed_lines(
    ax: plt.Axes, paths: list[np.ndarray], vmax: float, lw: float = 1.4
) -> LineCollection:
    lc = None
    for p in paths:
        seg = np.stack((p[:-1, :2], p[1:, :2]), axis=1)
        lc = LineCollection(
            list(seg), cmap="plasma", norm=plt.Normalize(0, vmax), linewidths=lw, zorder=5
        )
        lc.set_array(p[:-1, 2])
        ax.add_collection(lc)
    assert lc is not None
    return lc


def plot_track(out: Path = Path("track.png")) -> Path:
    from server.sim.racing import RacingTask

    task = RacingTask()
    geo = task.geometry()
    fig, ax = plt.subplots(figsize=(12, 11))
    ax.set_facecolor(GRASS)
    _road(ax, geo)
    for b in geo.barriers:
        pts = np.vstack((b.points, b.points[:1]))
        ax.plot(pts[:, 0], pts[:, 1], color=BARRIER, lw=1.6, zorder=3)
    for m in geo.markings[:2]:
        ax.plot(*np.vstack((m.points, m.points[:1])).T, color="white", lw=0.5, zorder=2)
    # kerbs where the track bends sharply
    tr = task.track
    tight = np.abs(tr.curvature) > 1 / 80
    le, re = tr.edges()
    for edge in (le, re):
        for i in np.flatnonzero(tight):
            ax.plot(
                *edge[[i, (i + 1) % tr.n]].T,
                color="red" if (i // 2) % 2 else "white",
                lw=2.5,
                zorder=2,
                solid_capstyle="butt",
            )
    ax.plot(*geo.start_line.T, color="white", lw=3, zorder=4)
    for k, sl in enumerate(geo.sector_lines, start=1):
        ax.plot(*sl.T, color="yellow", lw=2, zorder=4)
        ax.annotate(
            f"S{k + 1}",
            sl[0],
            color="yellow",
            fontsize=10,
            zorder=6,
            xytext=(4, 4),
            textcoords="offset points",
        )
    ax.annotate(
        "START / FINISH",
        geo.start_line[0],
        color="white",
        fontsize=10,
        xytext=(4, 6),
        textcoords="offset points",
    )
    experts = task.expert_trajectories
    vmax = max(float(e[:, 3].max()) for e in experts)
    lc = _speed_lines(ax, [e[:, [1, 2, 3]] for e in experts], vmax, lw=0.9)
    fig.colorbar(lc, ax=ax, shrink=0.6, label="expert speed [m/s]")
    # corner labels at the tightest points
    from scipy.signal import argrelmax

    peaks = [
        i
        for i in argrelmax(np.abs(tr.curvature), order=25, mode="wrap")[0]
        if abs(tr.curvature[i]) > 1 / 150
    ]
    for n, i in enumerate(peaks, start=1):
        off = tr.normal_left[i] * np.sign(tr.curvature[i]) * 25
        ax.annotate(
            f"T{n}",
            tr.centerline[i] + off,
            color="black",
            fontsize=9,
            ha="center",
            weight="bold",
            zorder=6,
        )
    lo_x, lo_y, hi_x, hi_y = geo.bounds
    ax.set_xlim(lo_x, hi_x)
    ax.set_ylim(lo_y, hi_y)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    times = ", ".join(f"{e[-1, 0]:.1f}" for e in experts)
    ax.set_title(
        f"{tr.name}: {tr.length / 1000:.2f} km, 12 m wide; "
        f"5 expert laps (start to finish, s): {times}"
    )
    out = Path(out)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


def parking_expert_runs() -> list[np.ndarray]:
    """The scripted manoeuvre from each of the 8 candidate starts: arrays (N, 3) x, y, speed."""
    from server.sim.parking import ParkingTask
    from server.sim.parking_script import ParkingManeuver
    from server.sim.simulation import Simulation

    task = ParkingTask()
    sim = Simulation(task)
    runs = []
    for k in range(len(task.parking_start_candidates)):
        info = sim.reset(options={"start": "candidate", "index": k})
        script = ParkingManeuver(task.spot, task.params)
        rows = []
        while not info.done:
            s = info.state
            rows.append((s[0], s[1], abs(s[3])))
            info = sim.step(script(s))
        runs.append(np.array(rows))
    sim.close()
    return runs


def plot_parking(out: Path = Path("parking.png")) -> Path:
    from server.sim.parking import ParkingTask

    task = ParkingTask()
    geo = task.geometry()
    fig, ax = plt.subplots(figsize=(14, 6.5))
    ax.set_facecolor("#9a9a9a")  # sidewalks
    _road(ax, geo)
    for m in geo.markings:
        color = {"white": "white", "yellow": "#f2c200"}.get(m.color, m.color)
        ax.plot(
            *m.points.T,
            color=color,
            lw=1.2 if not m.dashed else 1.0,
            ls=(0, (6, 6)) if m.dashed else "-",
            zorder=2,
        )
    for b in geo.boxes:
        if b.kind == "parked_car":
            _box(ax, b, fc="#2f6db5", ec="black", lw=0.8, zorder=4)
        elif b.kind == "curb":
            _box(ax, b, fc="#b5b5b5", ec="#e0e0e0", lw=2.0, zorder=1.5)
    if geo.target is not None:
        _box(ax, geo.target, fc="none", ec="#38e038", lw=2, ls="--", zorder=3)
        ax.annotate(
            "target: 13 m gap",
            (geo.target.x, -1.6),
            color="#1a7a1a",
            ha="center",
            fontsize=9,
            weight="bold",
            zorder=6,
        )
    for k, s in enumerate(task.parking_start_candidates):
        _box(ax, Box(s[0], s[1], s[2], 4.5, 1.8, 0, "c"), fc="none", ec="orange", lw=0.8, zorder=5)
        ax.annotate(
            str(k), (s[0], s[1]), color="orange", fontsize=7, ha="center", va="center", zorder=6
        )
    for kind, color in (("in_distribution", "white"), ("out_of_distribution", "red")):
        for s in task.start_states(kind, n=8, seed=1):
            d = np.array([np.cos(s[2]), np.sin(s[2])]) * 6
            ax.annotate(
                "",
                s[:2] + d,
                s[:2],
                arrowprops={"arrowstyle": "->", "color": color, "lw": 1.0},
                zorder=6,
            )
    ax.annotate(
        "approach starts: in-distribution (white), out-of-distribution (red)",
        (-58, 7.2),
        color="white",
        fontsize=8,
        zorder=6,
    )
    runs = parking_expert_runs()
    lc = _speed_lines(ax, runs, max(float(r[:, 2].max()) for r in runs), lw=1.4)
    fig.colorbar(lc, ax=ax, shrink=0.5, pad=0.01, label="manoeuvre speed [m/s]")
    ax.set_xlim(-62, 40)
    ax.set_ylim(-3, 21.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (traffic on the near side drives to +x)")
    ax.set_ylabel("y [m]")
    ax.set_title(
        "Parallel parking street: target gap (green), the 8 candidate parking starts "
        "(orange) and their scripted manoeuvres",
        fontsize=11,
    )
    out = Path(out)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
