"""`psnlab bench stream`: what one tick of the 3D view costs on the tick thread.

Builds the racing world in a real viser server, connects 0, 1 and 4 headless viser clients
(server/testing/probe.py; each has reported a camera, so every tick also drives its chase
camera), and times `ParticipantScene.update` over 600 ticks of a car lapping the centreline.
"""

from __future__ import annotations

import time

import numpy as np

from server.bench.report import emit
from server.sim import make_task
from server.stream.scene import ParticipantScene
from server.stream.viser_host import ViserHost
from server.testing.probe import ProbeClient

TICKS = 600


def _poses(task, ticks: int) -> np.ndarray:
    tr = task.track
    states = np.zeros((ticks, 7))
    idx = (np.arange(ticks) * 0.4).astype(int) % tr.n  # ~48 m/s at ds = 2 m
    states[:, 0:2] = tr.centerline[idx]
    states[:, 2] = tr.heading[idx]
    states[:, 6] = 0.2 * np.sin(np.arange(ticks) / 20.0)
    return states


def main(json_out: bool = False) -> None:
    task = make_task("racing")
    geometry = task.geometry()
    poses = _poses(task, TICKS)
    rows = []
    summary: dict[str, float] = {}
    for n_clients in (0, 1, 4):
        host = ViserHost()
        t0 = time.perf_counter()
        scene = ParticipantScene(host.server, geometry)
        build_ms = (time.perf_counter() - t0) * 1e3
        clients = [ProbeClient(f"ws://127.0.0.1:{host.port}/") for _ in range(n_clients)]
        deadline = time.perf_counter() + 5.0
        while len(host.server.get_clients()) < n_clients and time.perf_counter() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # let each client's camera report land
        cost = np.empty(TICKS)
        next_tick = time.perf_counter()
        for k in range(TICKS):
            t = time.perf_counter()
            scene.update(poses[k], goal=poses[(k + 30) % TICKS, :2], seq=k, tick=k)
            cost[k] = time.perf_counter() - t
            next_tick += 1 / 60
            time.sleep(max(0.0, next_tick - time.perf_counter()))  # real 60 Hz pacing
        time.sleep(0.2)
        frames = sum(c.frames for c in clients)
        for c in clients:
            c.close()
        host.stop()
        ms = cost * 1e3
        rows.append(
            {
                "clients": n_clients,
                "build_ms": build_ms,
                "mean_ms": float(ms.mean()),
                "p50_ms": float(np.percentile(ms, 50)),
                "p99_ms": float(np.percentile(ms, 99)),
                "max_ms": float(ms.max()),
                "frames_per_client_s": frames / max(n_clients, 1) / (TICKS / 60),
            }
        )
        summary[f"update_mean_ms_{n_clients}c"] = float(ms.mean())
        summary[f"update_p99_ms_{n_clients}c"] = float(np.percentile(ms, 99))
    # The first build in a process also pays one-off warm-up (imports, first serialisation).
    summary["build_ms_first"] = rows[0]["build_ms"]
    summary["build_ms_warm"] = float(np.median([r["build_ms"] for r in rows[1:]]))
    emit("stream", rows, summary, json_out)


if __name__ == "__main__":
    main()
