"""A participant's way through a protocol: the steps of the page sequence and the trial list.

Both are pure functions of the protocol (and, for shuffled calibration phases, of a seed), so the
server can always tell a returning participant where they are from `current_step` alone."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from server.sim.parking import N_CANDIDATES
from server.study.protocol import Protocol

PRE_STEPS = ("consent", "instructions", "controls")
POST_STEPS = ("questionnaire", "debrief")
# A later session begins at its return step `session:K` (server/study/sessions.py: the link
# says when to come back, starts the session inside its window, or says it was missed), then
# checks the controls again (the participant may be back on another device).
SESSION_STEP = "session:"


@dataclass(frozen=True)
class TrialSpec:
    seq: int  # position in the trial list
    phase: str
    phase_index: int  # k of the phase's trials, from 0
    phase_trials: int
    assistance: str  # none | blended | blended_matched | psn
    start_variant: str
    start_index: int | None = None  # `candidates`: which start-of-parking candidate
    session: int = 1  # the protocol session (from 1)


def trial_plan(protocol: Protocol, condition: str, seed: int = 0) -> list[TrialSpec]:
    specs: list[TrialSpec] = []
    rng = np.random.default_rng(seed)
    for phase in protocol.phases:
        session = phase.session or 1
        if phase.mix:
            modes: list[str] = [m for m, k in phase.mix.items() for _ in range(k)]
            modes = [modes[i] for i in rng.permutation(len(modes))]
        else:
            mode = condition if phase.assistance == "condition" else phase.assistance
            modes = [mode] * phase.trials
        cells: list[int | None] = [None] * len(modes)
        if phase.start == "candidates":
            # distinct candidate cells in random order, so that a calibration study's
            # participants together cover the whole approach region
            cells = [
                int(c)
                for c in rng.choice(
                    N_CANDIDATES, size=len(modes), replace=len(modes) > N_CANDIDATES
                )
            ]
        for k, mode in enumerate(modes):
            specs.append(
                TrialSpec(
                    len(specs),
                    phase.name,
                    k,
                    phase.trials,
                    mode,
                    phase.start,
                    cells[k],
                    session=session,
                )
            )
    return specs


def reset_options(spec: TrialSpec) -> dict[str, Any] | None:
    """The simulation's reset options for a trial. `candidates` (parking calibration): each of
    the phase's trials starts from its own cell of the approach region (`trial_plan`)."""
    if spec.start_variant == "default":
        return None
    if spec.start_variant == "candidates":
        index = spec.phase_index if spec.start_index is None else spec.start_index
        return {"start": "candidate", "index": index % N_CANDIDATES}
    return {"start": spec.start_variant}


def session_trials(protocol: Protocol) -> list[int]:
    """The number of trials of each session, in order."""
    counts = [0] * protocol.n_sessions()
    for phase in protocol.phases:
        counts[(phase.session or 1) - 1] += phase.trials
    return counts


def steps(protocol: Protocol) -> list[str]:
    """Step names: consent, instructions, controls, trial:0 .. trial:n-1, questionnaire, debrief;
    with sessions, each later session K's trials follow `session:K` and `controls`."""
    post = POST_STEPS if protocol.questionnaire else POST_STEPS[1:]
    out: list[str] = [*PRE_STEPS]
    seq = 0
    for k, n in enumerate(session_trials(protocol), 1):
        if k > 1:
            out += [f"{SESSION_STEP}{k}", "controls"]
        out += [f"trial:{i}" for i in range(seq, seq + n)]
        seq += n
    return [*out, *post]


def session_of_step(protocol: Protocol, index: int) -> int:
    """The session (from 1) that step `index` belongs to (a return step: the one it begins)."""
    names = steps(protocol)
    k = 1
    for name in names[: min(max(index, 0), len(names) - 1) + 1]:
        if name.startswith(SESSION_STEP):
            k = int(name[len(SESSION_STEP) :])
    return k


def step_index(protocol: Protocol, name: str) -> int:
    return steps(protocol).index(name)


def step_name(protocol: Protocol, index: int) -> str:
    names = steps(protocol)
    return names[min(max(index, 0), len(names) - 1)]
