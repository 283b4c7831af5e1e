"""The trial runner's end reason is truthful: a trial that runs out of time ends `time_limit`
(status completed, the task not completed), whether the task's clock or the runner's ran out
first."""

from __future__ import annotations

import threading

import pytest

from server.assist.policy import make_policy
from server.sim import Simulation, make_task
from server.study import tick_tuning
from server.study.metrics import trial_metrics
from server.study.plan import reset_options, trial_plan
from server.study.protocol import parse_protocol
from server.study.runner import RunnerConfig, TrialResult, TrialRunner, time_limit_ticks

PARKING = """name: t
task: parking
conditions: [none]
texts: {consent: a, instructions: b}
phases: [{name: baseline, start: in_distribution}]
trial: {time_limit_s: 1.5, countdown_s: 0}
"""


class Sink:
    overflowed = False

    def __init__(self) -> None:
        self.rows = 0

    def add(self, row: tuple) -> None:
        self.rows += 1


def run_trial(task_limit_s: float | None, runner_limit_s: float) -> tuple[TrialResult, object]:
    proto = parse_protocol(PARKING)
    kwargs = proto.task_kwargs()
    if task_limit_s is not None:
        kwargs["time_limit"] = task_limit_s
    sim = Simulation(make_task(proto.task, **kwargs))
    cfg = RunnerConfig(
        trial_id=1,
        time_limit_s=runner_limit_s,
        countdown_s=0.0,
        time_scale=20.0,
        reset_options=reset_options(trial_plan(proto, "none")[0]),
    )
    ended = threading.Event()
    results: list[TrialResult] = []

    def on_end(result: TrialResult) -> None:
        results.append(result)
        ended.set()

    r = TrialRunner(sim, make_policy("none", sim.task), cfg, Sink(), on_end)
    r.start()
    assert ended.wait(60.0)
    r.join(5.0)
    sim.close()
    return results[0], sim.task


@pytest.fixture(autouse=True)
def _no_mlockall(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tick_tuning, "lock_memory", lambda: False)  # not in the test process


@pytest.mark.parametrize(
    ("task_limit_s", "runner_limit_s"),
    [
        (None, 1.5),  # as a study builds it: both clocks at the protocol's limit
        (1.0, 5.0),  # the task's clock first: its timed_out makes `done`
        (60.0, 1.0),  # the runner's clock first
    ],
)
def test_a_trial_that_hits_the_limit_ends_time_limit(
    task_limit_s: float | None, runner_limit_s: float
) -> None:
    result, task = run_trial(task_limit_s, runner_limit_s)
    assert (result.status, result.end_reason) == ("completed", "time_limit")
    limit = min(task_limit_s or runner_limit_s, runner_limit_s)
    assert result.sim_time_s == pytest.approx(limit)
    metrics = trial_metrics(task, result)
    assert metrics["task_completed"] is False and metrics["success"] is False


def test_the_limit_is_counted_in_whole_ticks() -> None:
    """The tick count is the trial's clock: 3.7 s at 60 Hz is tick 222, though 222 * (1 / 60)
    is below 3.7 in floating point (compared as floats, the trial would run one tick more)."""
    assert time_limit_ticks(3.7, 1 / 60) == 222
    assert time_limit_ticks(1.5, 1 / 60) == 90
    assert time_limit_ticks(3.71, 1 / 60) == 223  # the first tick at or past the limit
    assert time_limit_ticks(1e-3, 1 / 60) == 1
    result, _ = run_trial(60.0, 3.7)
    assert (result.end_reason, result.ticks) == ("time_limit", 222)
    assert len(result.arrays["t"]) == 222  # every tick's row kept for the metrics
