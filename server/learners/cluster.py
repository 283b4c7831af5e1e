"""Run simulated students as tasks of an existing engine: Dask distributed (`pip install
psnlab[cluster]`, docs/scaling.md "Simulations on a cluster").

A task is a pure function of its key and arguments (method, seed, parameters): `run(fn, tasks,
address)` yields `(key, result)` as each task finishes, in the order they finish. Without an
address the tasks run in local spawned processes (`workers` of them), as the studies always
did; with an address they go to a running Dask scheduler (`dask scheduler`, `dask worker`)
through `distributed.Client(address)`, `client.submit(..., pure=True, retries=2)` and
`as_completed`. Scheduling, retries and a worker lost mid-task (its task is run again on another
worker) are the engine's; each key is yielded once.

`more(key, result)` may return further tasks that could only start once a result was known
(`blended_matched` waits for the PSN student of its seed); they are submitted at once.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Hashable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

Task = tuple[Hashable, tuple[Any, ...]]  # (key, positional arguments of fn)
More = Callable[[Hashable, Any], Iterable[Task]]

INSTALL = "pip install 'psnlab[cluster]'  (Dask distributed)"


def run(
    fn: Callable[..., Any],
    tasks: Iterable[Task],
    address: str | None = None,
    workers: int = 2,
    more: More | None = None,
) -> Iterator[tuple[Hashable, Any]]:
    """Yield `(key, fn(*args))` for every task as it finishes (locally or on `address`)."""
    if address is None:
        yield from _run_local(fn, list(tasks), workers, more)
    else:
        yield from _run_dask(fn, list(tasks), address, more)


def _run_local(
    fn: Callable[..., Any], tasks: list[Task], workers: int, more: More | None
) -> Iterator[tuple[Hashable, Any]]:
    ctx = mp.get_context("spawn")  # a clean torch in every worker
    with ProcessPoolExecutor(max(1, workers), mp_context=ctx) as pool:
        running: dict[Future[Any], Hashable] = {}
        seen: set[Hashable] = set()

        def submit(batch: Iterable[Task]) -> None:
            for key, args in batch:
                if key not in seen:
                    seen.add(key)
                    running[pool.submit(fn, *args)] = key

        submit(tasks)
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                key = running.pop(fut)
                result = fut.result()
                yield key, result
                if more is not None:
                    submit(more(key, result))


def connect(address: str) -> Any:
    """A `distributed.Client` of the scheduler at `address` (ImportError names the extra)."""
    try:
        from distributed import Client
    except ImportError as e:  # the optional extra
        raise ImportError(f"--cluster needs Dask distributed: {INSTALL}") from e
    return Client(address, set_as_default=False)


def _run_dask(
    fn: Callable[..., Any], tasks: list[Task], address: str, more: More | None
) -> Iterator[tuple[Hashable, Any]]:
    from distributed import as_completed

    client = connect(address)
    try:
        keys: dict[str, Hashable] = {}
        seen: set[Hashable] = set()

        def submit(batch: Iterable[Task]) -> list[Any]:
            futs = []
            for key, args in batch:
                if key in seen:
                    continue
                seen.add(key)
                fut = client.submit(fn, *args, pure=True, retries=2)
                keys[fut.key] = key
                futs.append(fut)
            return futs

        done = as_completed(submit(tasks), loop=client.loop)
        for fut in done:
            key = keys[fut.key]
            result = fut.result()  # a task that failed three times raises here
            fut.release()
            yield key, result
            if more is not None:
                for extra in submit(more(key, result)):
                    done.add(extra)
    finally:
        client.close()
