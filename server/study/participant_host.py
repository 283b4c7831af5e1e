"""One participant's live parts in this process (`ParticipantHost`): the simulation, the viser
view and, during a trial, the TrialRunner. The app runs one per participant in its own process
without workers; a worker process runs one (`server/study/worker.py`) for `RemoteHost`
(`server/study/host.py`). At a trial's end it flushes the samples, computes the metrics and
reports them as an `EndSummary`."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NotRequired, Protocol, TypedDict

import numpy as np

from server.study.control_channel import ControlReceiver
from server.study.live_status import LiveStatus
from server.study.runner import RunnerConfig, RunnerEvent, TrialResult, TrialRunner
from server.study.tick_protocols import SampleSink

if TYPE_CHECKING:  # imported when a view is made: a host without one never loads viser
    from server.stream.scene import ParticipantScene
    from server.stream.viser_host import ViserHost

log = logging.getLogger(__name__)


class EndSummary(TypedDict):
    """What a host reports once per trial, at its end."""

    trial_id: int
    status: str  # completed | interrupted
    end_reason: str
    ticks: int
    metrics: dict[str, Any]
    decisions: NotRequired[list[dict[str, Any]]]  # PSN beam searches (TrialResult.decisions)


class SampleWriter(SampleSink, Protocol):
    """The trial's samples' writer (`server.storage.samples.SampleWriter`): the tick adds to it,
    the trial's end flushes it."""

    def flush(self, timeout: float = ...) -> bool: ...


class ParticipantHost:
    def __init__(
        self,
        task: str,
        task_kwargs: dict[str, Any],
        with_view: bool,
        writer: SampleWriter | None,
        label: str = "psnlab",
        controls: ControlReceiver | None = None,
        on_status: Callable[[int, LiveStatus], None] | None = None,
    ) -> None:
        """`controls`: in a worker, the channel its controls arrive on (each trial's runner
        drains it on the trial's thread); without one, `set_control` is called directly
        (threads of the app). `on_status(trial_id, status)`: in a worker, each new status, on
        the trial's thread."""
        from server.sim import Simulation, make_task

        if writer is None:  # (the app has no writer of its own when its hosts are workers)
            raise ValueError("a participant's host needs a sample writer")

        self.sim = Simulation(make_task(task, **task_kwargs))
        self.sim.rollout_open_loop(np.zeros((5, 60, 3)))  # compile the batch kernels now
        self.sim.step(np.zeros(3))
        self.sim.reset()
        self.writer = writer
        self.view: ViserHost | None = None
        self.scene: ParticipantScene | None = None
        self.port: int | None = None
        if with_view:
            from server.stream.scene import ParticipantScene
            from server.stream.viser_host import ViserHost

            self.view = ViserHost(label=label)
            self.scene = ParticipantScene(self.view.server, self.sim.task.geometry())
            self.scene.place(self.sim.state)
            self.port = self.view.port
        self.runner: TrialRunner | None = None
        self._controls = controls
        self._on_status = on_status
        self._running = False
        self._closed = False
        self.on_end: Callable[[EndSummary], None] = lambda summary: None
        self.on_event: Callable[[RunnerEvent], None] = lambda event: None
        self.on_exit: Callable[[], None] = lambda: None

    def start_trial(self, cfg: RunnerConfig, mode: str, params: dict[str, Any] | None) -> None:
        """Build the policy (raises if it cannot start) and start the runner."""
        from server.assist.policy import make_policy

        if self._closed:
            raise RuntimeError("the participant's host is closed")
        if cfg.time_scale > 1:
            # Faster than real time (bot sessions only) a solve's wall-clock time is k times
            # longer in simulated time than the parking expert is built for, and its plans go
            # stale (blended bots: 0 of 6 parked at k = 4). Solve in the tick instead: the
            # simulated clock then waits for the plan.
            params = {**(params or {}), "nmpc_sync": True}
        policy = make_policy(mode, self.sim.task, params)
        on_status = None
        if (publish := self._on_status) is not None:
            trial_id = cfg.trial_id

            def on_status(status: LiveStatus) -> None:
                publish(trial_id, status)

        runner = TrialRunner(
            self.sim,
            policy,
            cfg,
            self.writer,
            self._ended,
            self.scene,
            lambda event: self.on_event(event),
            self._controls,
            on_status,
        )
        self.runner, self._running = runner, True
        try:
            runner.start()  # drops stale controls, warms the policy up (tick_tuning): may raise
        except Exception:
            self._running = False
            policy.close()
            raise

    def _ended(self, result: TrialResult) -> None:
        """On the runner's thread: flush the samples, compute the metrics, report."""
        from server.study.metrics import trial_metrics

        flushed = self.writer.flush(timeout=5.0)
        try:
            metrics = trial_metrics(self.sim.task, result)
        except Exception:
            log.exception("metrics of trial %s failed", result.trial_id)
            metrics = {}
        metrics.update(
            late_ticks=result.late_ticks,
            max_lateness_ms=round(result.max_lateness_ms, 2),
            samples_flushed=bool(flushed),
        )
        status, reason = result.status, result.end_reason
        if status == "completed" and not flushed:
            status, reason = "interrupted", "storage"
        self._running = False  # ended: a new trial may start once the end is recorded
        self.on_end(
            {
                "trial_id": result.trial_id,
                "status": status,
                "end_reason": reason,
                "ticks": result.ticks,
                "metrics": metrics,
                "decisions": result.decisions,
            }
        )

    # -- the live trial ----------------------------------------------------------------------
    def set_control(self, seq: int, steer: float, throttle: float, brake: float) -> None:
        if self.runner is not None:
            self.runner.set_control(seq, steer, throttle, brake)

    def hold(self, reason: str, on: bool) -> None:
        if self.runner is not None:
            self.runner.hold(reason, on)

    def stop(self, reason: str) -> None:
        if self.runner is not None:
            self.runner.stop(reason)

    @property
    def alive(self) -> bool:
        return self._running

    @property
    def paused(self) -> bool:
        return self.runner is not None and self.runner.paused

    @property
    def status(self) -> LiveStatus:
        return self.runner.status if self.runner is not None else LiveStatus(phase="idle")

    @property
    def trial_id(self) -> int | None:
        return self.runner.cfg.trial_id if self.runner is not None else None

    @property
    def exited(self) -> bool:
        return self._closed

    def join(self, timeout: float | None = None) -> None:
        if self.runner is not None:
            self.runner.join(timeout)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.alive:
            self.stop("server_stopped")
            self.join(5.0)
        if self.view is not None:
            self.view.stop()
        self.sim.close()  # pybullet's world: most of a host's memory
