"""The LunarLander simulated-student study (Section 4): `psnlab lunar --seeds --episodes
--workers --out [--cluster ADDRESS]` (a Dask scheduler's: server/learners/cluster.py).

Every (method, seed) pair is one student; students run in `workers` processes (torch 1 thread
each). Results are appended to `OUT/results.csv` (one row per student), `OUT/curves.csv`
(checkpoint evaluations) and `OUT/phi_heatmap_seed*.npz` (PSN's phi after 90 episodes) as each
student finishes, so an interrupted run keeps what it finished; a rerun with the same episodes
skips the students already in `results.csv` (add seeds by rerunning with a larger --seeds).
Figures: `OUT/lunar_results.png` (the paper's bars, standard error over seeds),
`OUT/lunar_phi_heatmap.png`, `OUT/lunar_curves.png`.

The methods are the paper's five and three ablations of PSN (`methods.ABLATIONS`).
`blended_matched` runs at the `alpha_mean` of the PSN student of the same seed and episode
count in `OUT/results.csv`, so it waits for that student; `matched_alpha` (`psnlab lunar
--matched-alpha`) sets one value for every seed instead.

Rows carry a `pi_shared` column naming the shared policy (Eq. 1) of PSN and blended. A
results.csv without it was written with the earlier definitions (docs/lunar/results.csv): the
study refuses to add rows to it."""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from server.learners.lunar.methods import METHODS
from server.learners.lunar.student import StudentConfig

EXPERT_PATH = Path(__file__).resolve().parent / "data" / "expert.pt"
TRAIN_EXPERT = (
    "python -m server.learners.lunar.ddqn --seed 1 --minutes 30 "
    "--out server/learners/lunar/data/expert.pt"
)


def run_student(
    method: str,
    seed: int,
    cfg: StudentConfig,
    expert_path: Path = EXPERT_PATH,
    progress: Any = None,
) -> dict[str, Any]:
    """Train one student; `progress` (a queue) receives 1 per finished training episode."""
    import torch

    from server.learners.lunar.ddqn import load_q
    from server.learners.lunar.student import Student, limit_blas_threads

    torch.set_num_threads(1)
    limit_blas_threads(1)  # numpy too: one student, one core
    student = Student(method, seed, load_q(expert_path), cfg)
    try:
        return student.learn(progress.put if progress is not None else None)
    finally:
        student.close()


def _append_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    df = pd.DataFrame(rows)
    if path.exists():
        header = pd.read_csv(path, nrows=0).columns.tolist()
        if header != df.columns.tolist():  # new columns: rewrite the file with their union
            both = pd.concat([pd.read_csv(path), df], ignore_index=True)
            both.to_csv(path, index=False)
            return
    df.to_csv(path, mode="a", header=not path.exists(), index=False)


def matched_alpha(out: Path, seed: int, episodes: int) -> float | None:
    """The `alpha_mean` of the PSN student of `seed` and `episodes` in `OUT/results.csv`, or
    None when it has not run yet."""
    path = Path(out) / "results.csv"
    if not path.exists():
        return None
    r = pd.read_csv(path)
    if "alpha_mean" not in r.columns:
        return None
    row = r[(r.method == "psn") & (r.seed == seed) & (r.episodes == episodes)]
    if row.empty or not np.isfinite(row.alpha_mean.iloc[-1]):
        return None
    return float(row.alpha_mean.iloc[-1])


def _save(out: Path, res: dict[str, Any]) -> None:
    s = res["summary"]
    _append_csv(out / "results.csv", [s])
    _append_csv(
        out / "curves.csv",
        [
            {"method": s["method"], "seed": s["seed"], "episodes": s["episodes"], **c}
            for c in res["curve"]
        ],
    )
    if res["heatmap"] is not None:
        h = res["heatmap"]
        np.savez_compressed(
            out / f"phi_heatmap_seed{s['seed']}_ep{s['episodes']}.npz",
            xy=h["xy"],
            phi=h["phi"],
            episode=h["episode"],
        )


def main(
    seeds: int = 10,
    episodes: int = 300,
    workers: int = 2,
    out: Path = Path("results/lunar"),
    methods: tuple[str, ...] = METHODS,
    config: StudentConfig | None = None,
    quiet: bool = False,
    matched: float | None = None,
    cluster: str | None = None,
) -> pd.DataFrame:
    """Run the study and write its CSV files and figures under `out`; returns results.csv.
    matched: blended_matched's alpha for every seed (default: each seed's PSN alpha_mean).
    cluster: a Dask scheduler's address; the students run there (server/learners/cluster.py)."""
    if seeds < 1 or episodes < 1 or workers < 1:
        raise ValueError("--seeds, --episodes and --workers must be at least 1")
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; known: {', '.join(METHODS)}")
    if not EXPERT_PATH.exists():
        raise FileNotFoundError(f"no cached expert at {EXPERT_PATH}; train it: {TRAIN_EXPERT}")
    cfg = replace(config or StudentConfig(), episodes=episodes)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done: set[tuple[str, int]] = set()
    if (out / "results.csv").exists():
        prev = pd.read_csv(out / "results.csv")
        if "pi_shared" not in prev.columns:
            raise ValueError(
                f"{out / 'results.csv'} was written with the earlier definitions (no pi_shared "
                "column): give a new --out"
            )
        done = {
            (m, int(s))
            for m, s, e in zip(prev.method, prev.seed, prev.episodes, strict=True)
            if e == episodes
        }
    jobs = [(m, s) for s in range(seeds) for m in methods if (m, s) not in done]
    # Longest first (PSN plans ahead at every step; Reddy and Bragg consult the expert's Q* at
    # every step, Reddy's copilot being Q* itself, nothing trained: methods.py), so that both
    # workers stay busy to the end instead of one finishing a long student alone.
    cost = {"psn": 0, "psn_w1_0": 0, "psn_phi_shuffled": 0, "reddy": 1, "bragg": 2}
    cost.update({"blended": 3, "blended_matched": 3, "none": 4})
    jobs.sort(key=lambda j: (cost.get(j[0], 5), j[1]))
    if matched is None:  # blended_matched needs its seed's PSN student, in this run or before
        for m, s in jobs:
            if m == "blended_matched" and "psn" not in methods and not _has_psn(out, s, episodes):
                raise ValueError(
                    f"blended_matched seed {s} needs the PSN student of seed {s} in "
                    f"{out / 'results.csv'}: add psn to the methods or give --matched-alpha"
                )

    def cfg_of(m: str, s: int) -> StudentConfig | None:
        """The job's config, or None while blended_matched waits for its PSN student."""
        if m != "blended_matched":
            return cfg
        a = matched if matched is not None else matched_alpha(out, s, episodes)
        return None if a is None else replace(cfg, matched_alpha=a)

    import typer  # the progress bar of the CLI

    total = len(jobs) * episodes
    if cluster is not None:
        _run_on_cluster(cluster, jobs, cfg_of, out, total, quiet)
    elif workers == 1 or len(jobs) <= 1:
        with typer.progressbar(length=total, label="students", hidden=quiet) as bar:
            for m, s in jobs:  # sorted: a seed's PSN runs before its blended_matched
                c = cfg_of(m, s)
                if c is None:
                    raise ValueError(f"blended_matched seed {s}: PSN seed {s} left no alpha_mean")
                _save(out, run_student(m, s, c, progress=_Bar(bar)))
    else:
        ctx = mp.get_context("spawn")  # a clean torch in every worker
        with ctx.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            q = manager.Queue()
            waiting = list(jobs)
            running: dict[Future[dict[str, Any]], tuple[str, int]] = {}

            def submit_ready() -> None:
                for m, s in list(waiting):
                    c = cfg_of(m, s)
                    if c is not None:
                        waiting.remove((m, s))
                        running[pool.submit(run_student, m, s, c, EXPERT_PATH, q)] = (m, s)

            with typer.progressbar(length=total, label="students", hidden=quiet) as bar:
                stop = threading.Event()
                pump = threading.Thread(target=_pump, args=(q, bar, stop), daemon=True)
                pump.start()
                try:
                    submit_ready()
                    while running:
                        finished, _ = wait(running, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            running.pop(fut)
                            _save(out, fut.result())
                        submit_ready()
                    if waiting:
                        left = ", ".join(f"{m} seed {s}" for m, s in waiting)
                        raise ValueError(f"{left}: no PSN alpha_mean of the same seed")
                finally:
                    stop.set()
                    pump.join()
    from server.learners.lunar import plots

    results = pd.read_csv(out / "results.csv")
    results = results[results.episodes == episodes]
    plots.plot_all(out, episodes)
    if not quiet:
        print(plots.summary_table(results).to_string())
        if (out / "tests.csv").exists():
            tests = pd.read_csv(out / "tests.csv")
            cols = ["metric", "a", "b", "n_a", "n_b", "mean_diff", "p", "p_holm", "stars"]
            print("\nWelch's t-tests over seeds, PSN against each method (Holm within a metric):")
            print(tests.loc[tests.a == "psn", cols].to_string(index=False))
        print(f"\nwrote {out}/results.csv, curves.csv, tests.csv and lunar_*.png")
    return results


def _run_on_cluster(
    address: str,
    jobs: list[tuple[str, int]],
    cfg_of: Any,
    out: Path,
    total: int,
    quiet: bool,
) -> None:
    """The students as tasks of the Dask scheduler at `address`, saved as each one arrives.
    A task is `run_student(method, seed, config)`: the workers load their own installed expert."""
    import typer

    from server.learners import cluster

    waiting = list(jobs)

    def ready() -> list[cluster.Task]:
        batch: list[cluster.Task] = []
        for m, s in list(waiting):
            c = cfg_of(m, s)
            if c is not None:
                waiting.remove((m, s))
                batch.append(((m, s), (m, s, c)))
        return batch

    with typer.progressbar(length=total, label="students", hidden=quiet) as bar:
        for _key, res in cluster.run(run_student, ready(), address, more=lambda k, r: ready()):
            _save(out, res)
            bar.update(int(res["summary"]["episodes"]))
    if waiting:
        left = ", ".join(f"{m} seed {s}" for m, s in waiting)
        raise ValueError(f"{left}: no PSN alpha_mean of the same seed")


def _has_psn(out: Path, seed: int, episodes: int) -> bool:
    return matched_alpha(out, seed, episodes) is not None


class _Bar:
    def __init__(self, bar: Any) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _pump(q: Any, bar: Any, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            bar.update(q.get(timeout=0.2))
        except queue.Empty:
            continue
        except (EOFError, OSError):
            return
