"""`psnlab simulate`: a whole study run by simulated, learning participants through the real
server — study and bot participants created in the configured database, a `psnlab` server
process started beside (headless: no viser view), the bots (driver.py + bot.py) taking part N at
a time over HTTP and the control WebSocket, then the analysis report.

Environment: PSNLAB_SIMULATE_URL uses an already running server instead of starting one (it must
share the configured database); PSNLAB_BOT_TIME_SCALE (default 4) sets how much faster than real
time the bots' trials run; PSNLAB_SIMULATE_OUT the folder results go under (default
results/simulate); PSNLAB_BOT_RETURN_P the chance that a bot comes back for each later session of
a protocol with sessions (default 0.9). A multi-session protocol's delays cost no real time:
each bot moves its own study clock to its return (server/study/clock.py, bot.py).

On a cluster (`--cluster ADDRESS`, server/learners/cluster.py) every bot is one task of the
engine, `bot_task`, run on whichever worker is free: the workers drive against the server's URL
(PSNLAB_SIMULATE_URL, e.g. the nginx in front of the app hosts, or the server this command
starts on 127.0.0.1 for a local cluster), so each machine's share of the bots drives at once.
A worker lost mid-bot has its bot run again elsewhere by the engine: the bot rejoins its
participant where the server has it (as a reload does), with its driver's seeded initial skill.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from server.config import ROOT, get_settings
from server.testing.harness import LiveServer

DEFAULT_TIME_SCALE = 4.0


@contextmanager
def headless_server(log_path: Path) -> Iterator[LiveServer]:
    """A `psnlab serve` process on the configured database, without viser views (bots do not
    watch)."""
    server = LiveServer(get_settings().database_url, log_path, {"PSNLAB_VIEWS": "false"})
    try:
        yield server.start()
    finally:
        server.stop()


RESULTS = ROOT / "results" / "simulate"


def results_dir(task: str, study_id: int) -> Path:
    """Where a simulated study's report, bots.json and power.csv go (PSNLAB_SIMULATE_OUT
    overrides the folder they are put under)."""
    return Path(os.environ.get("PSNLAB_SIMULATE_OUT", RESULTS)) / f"{task}_study_{study_id}"


def create(
    protocol: Path, participants: int, seed: int
) -> tuple[int, str, list[tuple[str, str]], int]:
    """The study and its bot participants: (study id, task, [(code, condition)], trials each)."""
    from server.storage import db, repo
    from server.study import estimators
    from server.study.protocol import load_protocol

    model, text = load_protocol(protocol)
    if model.task not in ("racing", "parking"):
        raise SystemExit(f"psnlab simulate: no synthetic driver for task {model.task!r}")
    db.upgrade()
    with db.session_scope() as s:
        study = estimators.create_study(
            s, model, text, name=f"{model.name} (simulated)", seed=seed, actor="simulate"
        )
        people = repo.create_participants(s, study, participants, is_bot=True, actor="simulate")
        return study.id, model.task, [(p.code, p.condition) for p in people], model.n_trials()


def bot_seed(seed: int, i: int) -> int:
    """The seed of the study's i-th bot (its driver's skill and noise)."""
    return seed * 100_003 + i


def _return_p() -> float:
    from server.learners.bot import RETURN_P

    return float(os.environ.get("PSNLAB_BOT_RETURN_P", RETURN_P))


async def run_bots(
    base_url: str,
    people: list[tuple[str, str]],
    workers: int,
    seed: int,
    time_scale: float,
    on_trial: Any = None,
) -> list[Any]:
    """All bots, `workers` at a time, in this process's event loop."""
    from server.learners.bot import run_bot

    gate = asyncio.Semaphore(workers)
    return_p = _return_p()

    async def one(i: int, code: str) -> Any:
        async with gate:
            return await run_bot(base_url, code, bot_seed(seed, i), time_scale, on_trial, return_p)

    return await asyncio.gather(
        *(one(i, c) for i, (c, _) in enumerate(people)), return_exceptions=True
    )


def bot_task(base_url: str, code: str, seed: int, time_scale: float, return_p: float) -> Any:
    """One bot from its first step to its last: a task of the engine. A bot that fails is
    returned as its exception (a result, recorded as a failed bot); only a lost worker makes
    the engine run the task again."""
    from server.learners.bot import run_bot

    try:
        return asyncio.run(run_bot(base_url, code, seed, time_scale, None, return_p))
    except Exception as e:  # the bot's failure is its result, not a retry
        return RuntimeError(f"{type(e).__name__}: {e}")


def run_bots_on(
    address: str,
    base_url: str,
    people: list[tuple[str, str]],
    seed: int,
    time_scale: float,
    on_bot: Any = None,
) -> list[Any]:
    """All bots as tasks of the cluster at `address`, as many at once as it has threads;
    `on_bot(code, result)` as each finishes. Results in the order of `people`."""
    from server.learners import cluster as engine

    return_p = _return_p()
    tasks: list[engine.Task] = [
        (code, (base_url, code, bot_seed(seed, i), time_scale, return_p))
        for i, (code, _) in enumerate(people)
    ]
    got: dict[str, Any] = {}
    for code, result in engine.run(bot_task, tasks, address):
        got[str(code)] = result
        if on_bot is not None:
            on_bot(code, result)
    return [got[c] for c, _ in people]


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def main(
    protocol: Path,
    participants: int = 60,
    workers: int = 2,
    seed: int = 0,
    cluster: str | None = None,
) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    if participants < 1 or workers < 1:
        raise SystemExit("psnlab simulate: --participants and --workers must be >= 1")
    time_scale = float(os.environ.get("PSNLAB_BOT_TIME_SCALE", DEFAULT_TIME_SCALE))
    # SIGTERM unwinds like Ctrl-C, so the server this command started is stopped too
    signal.signal(signal.SIGTERM, _interrupt)
    console = Console(stderr=True)
    study_id, task, people, n_trials = create(Path(protocol), participants, seed)
    out = results_dir(task, study_id)
    out.mkdir(parents=True, exist_ok=True)
    at_once = f"on the cluster {cluster}" if cluster else f"{workers} at once"
    console.print(
        f"study {study_id}: {participants} bots x {n_trials} trials, {at_once}, "
        f"time scale {time_scale:g}"
    )
    t0 = time.monotonic()
    url = os.environ.get("PSNLAB_SIMULATE_URL")
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    ) as bar:
        job = bar.add_task("trials", total=participants * n_trials)

        def tick(_code: str, _end: dict[str, Any]) -> None:
            bar.advance(job)

        def finished(_code: str, result: Any) -> None:  # a cluster reports whole bots
            bar.advance(job, 0 if isinstance(result, BaseException) else len(result.trials))

        def drive(base: str) -> list[Any]:
            if cluster:
                return run_bots_on(cluster, base, people, seed, time_scale, finished)
            return asyncio.run(run_bots(base, people, workers, seed, time_scale, tick))

        if url:
            results = drive(url)
        else:
            with headless_server(out / "server.log") as server:
                results = drive(server.base)
    wall = time.monotonic() - t0
    failed = [
        (c, r) for (c, _), r in zip(people, results, strict=True) if isinstance(r, BaseException)
    ]
    rows = [
        {
            "code": c,
            "condition": cond,
            "skill_before": r.skill_before,
            "skill_after": r.skill_after,
            "wall_s": r.wall_s,
            "loop_latency_s": r.loop_latency_s,
            "server_errors": r.server_errors,
            "sessions": r.sessions,
            "trials": [
                {k: m.get(k) for k in ("trial_id", "end_reason", "metrics")} for m in r.trials
            ],
        }
        for (c, cond), r in zip(people, results, strict=True)
        if not isinstance(r, BaseException)
    ]
    (out / "bots.json").write_text(
        json.dumps(
            {
                "study_id": study_id,
                "wall_s": wall,
                "workers": workers,
                "cluster": cluster,
                "time_scale": time_scale,
                "bots": rows,
            },
            indent=1,
            default=float,
        )
    )
    console.print(
        f"study {study_id}: {len(rows)} of {participants} bots finished in "
        f"{wall:.0f} s wall ({at_once}, time scale {time_scale:g})"
    )
    for code, exc in failed:
        console.print(f"[red]bot {code} failed: {exc!r}[/red]")
    from server.study.protocol import load_protocol

    phases = {ph.name for ph in load_protocol(Path(protocol))[0].phases}
    if not {"baseline", "evaluation"} <= phases:  # e.g. zpd_calibration: data for `zpd train`
        console.print(
            f"no learning report: the protocol has phases {sorted(phases)}; "
            f"train the estimator with `psnlab zpd train --study {study_id}`"
        )
    elif (ROOT / "analysis" / "report.py").exists() and rows:
        from analysis.report import main as report_main

        path = report_main(study_id, out)
        console.print(f"report: {path}")
    print(
        json.dumps(
            {
                "study_id": study_id,
                "wall_s": round(wall, 1),
                "finished": len(rows),
                "failed": len(failed),
                "out": str(out),
            }
        )
    )
    if failed:
        raise SystemExit(1)
    return study_id
