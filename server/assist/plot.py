"""`psnlab plot zpd --task racing|parking`: heatmaps of phi_zpd like the paper's figures —
over the track at three speeds (racing), and over the parking approach grid (parking)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from server.assist.zpd import ZPDEstimator, load_default

SPEEDS = (20.0, 35.0, 50.0)  # m/s


def _racing(est: ZPDEstimator, out: Path) -> None:
    from server.sim.racing import RacingTask

    tr = RacingTask().track
    lat = np.linspace(-1.0, 1.0, 9)
    fig, axes = plt.subplots(1, len(SPEEDS), figsize=(6 * len(SPEEDS), 6), constrained_layout=True)
    for ax, v in zip(axes, SPEEDS, strict=True):
        d = lat[:, None] * np.where(lat[:, None] > 0, tr.w_left[None, :], tr.w_right[None, :])
        pts = tr.centerline[None, :, :] + tr.normal_left[None, :, :] * d[..., None]
        s = np.zeros((pts.shape[0] * pts.shape[1], 7))  # (lateral x along) points
        s[:, :2] = pts.reshape(-1, 2)
        s[:, 2] = np.tile(tr.heading, len(lat))
        s[:, 3] = v
        phi = est(s)
        left, right = tr.edges()
        for e in (left, right):
            ax.plot(*np.vstack([e, e[:1]]).T, color="0.3", lw=0.8)
        sc = ax.scatter(s[:, 0], s[:, 1], c=phi, s=3, cmap="RdYlGn", vmin=0, vmax=1)
        ax.set_title(f"phi_zpd at {v:.0f} m/s")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.colorbar(sc, ax=axes, shrink=0.7, label="phi_zpd (learnability)")
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _parking(est: ZPDEstimator, out: Path) -> None:
    from server.sim.parking import ParkingTask

    task = ParkingTask()
    xs, ys = np.linspace(-8, 16, 97), np.linspace(2.6, 6.5, 40)
    gx, gy = np.meshgrid(xs, ys)
    s = np.zeros((gx.size, 7))
    s[:, 0], s[:, 1] = gx.ravel(), gy.ravel()
    phi = est(s).reshape(gx.shape)
    fig, ax = plt.subplots(figsize=(10, 4), constrained_layout=True)
    im = ax.pcolormesh(gx, gy, phi, cmap="RdYlGn", vmin=0, vmax=1, shading="auto")
    for b in task.geometry().boxes:
        if b.kind == "parked_car" and abs(b.x) < 25 and b.y < 5:
            ax.add_patch(plt.Polygon(b.corners(), color="0.4"))
    sp = task.spot
    ax.add_patch(plt.Rectangle((sp.x - 2.25, sp.y - 0.9), 4.5, 1.8, fill=False, ls="--", color="k"))
    c = task.parking_start_candidates
    ax.scatter(c[:, 0], c[:, 1], marker="x", color="k", label="start-of-parking candidates")
    ax.axhline(0.0, color="0.2", lw=2)
    ax.set_xlim(-12, 18)
    ax.set_ylim(-0.5, 6.5)
    ax.set_aspect("equal")
    ax.set_title("phi_zpd over approach end states (heading 0)")
    ax.set_xlabel("x along the street [m]")
    ax.set_ylabel("y from the curb [m]")
    ax.legend(loc="upper left")
    fig.colorbar(im, ax=ax, label="phi_zpd (learnability)")
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_zpd(task: str, out: Path | None = None, estimator: ZPDEstimator | None = None) -> Path:
    if task not in ("racing", "parking"):
        raise ValueError(f"unknown task {task!r}: use racing or parking")
    est = estimator or load_default(task)
    out = Path(out or f"zpd_{task}.png")
    (_racing if task == "racing" else _parking)(est, out)
    return out
