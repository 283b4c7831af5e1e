"""`cluster.run` without an address: local spawned processes yield every task's result once,
and tasks that `more` returns when a result arrives run too (a repeated key runs once)."""

from __future__ import annotations

from collections.abc import Hashable, Iterable
from typing import Any

from server.learners import cluster


def test_local_run_yields_each_key_once_and_runs_later_tasks() -> None:
    def more(key: Hashable, result: Any) -> Iterable[cluster.Task]:
        return [("later", (-5,)), ("a", (-1,))] if key == "a" else []

    got = list(cluster.run(abs, [("a", (-1,)), ("b", (-2,)), ("b", (-2,))], workers=2, more=more))
    assert sorted(got) == [("a", 1), ("b", 2), ("later", 5)]
