"""Trial exclusions by the client conditions the participant's page recorded (trials'
`client_*` columns; server/storage/client_columns.py CLIENT_CODEBOOK).

Criteria (`ExcludeTrialsIf`, the protocol's `exclude_trials_if:` or the report's option):
fps_median_below, fps_p5_below, latency_ms_above (median), dropped_controls_above
(controls_unsent + controls_dropped), focus_losses_above, visibility_losses_above. A trial that
meets any is excluded like one the experimenter excluded (`excluded` true, `exclusion_reason`
"client conditions: ..."), flagged `client_excluded`, so the gains, the methods paragraph and
the report's exclusions table all count it. A trial without client conditions (a bot, an old
export) is never excluded by them: what was not measured cannot be judged."""

from __future__ import annotations

from typing import Any

import pandas as pd

from server.study.client_conditions import ExcludeTrialsIf

# criterion -> (how the trial's value is read, comparison, what the reason says)
_RULES: dict[str, tuple[str, str, str]] = {
    "fps_median_below": ("client_fps_median", "<", "fps median"),
    "fps_p5_below": ("client_fps_p5", "<", "fps 5th percentile"),
    "latency_ms_above": ("client_latency_ms_median", ">", "input-to-pose latency ms"),
    "dropped_controls_above": ("dropped", ">", "controls not delivered"),
    "focus_losses_above": ("client_focus_losses", ">", "focus losses"),
    "visibility_losses_above": ("client_visibility_losses", ">", "visibility losses"),
}


def criteria(source: ExcludeTrialsIf | dict[str, Any] | None) -> ExcludeTrialsIf | None:
    """The criteria from a protocol dict's `exclude_trials_if`, a dict of them, or a model
    (unknown keys and bad values raise pydantic's ValidationError)."""
    if source is None or isinstance(source, ExcludeTrialsIf):
        return source
    return ExcludeTrialsIf.model_validate(source)


def flag(trials: pd.DataFrame, crit: ExcludeTrialsIf | None) -> pd.DataFrame:
    """`trials` with `client_excluded` and, for the trials meeting `crit`, `excluded` set and
    the reason written (an experimenter's exclusion and its reason are kept as they are)."""
    trials = trials.copy()
    hit = pd.Series(False, index=trials.index)
    why = pd.Series("", index=trials.index, dtype="object")
    for name, threshold in (crit.model_dump() if crit else {}).items():
        if threshold is None:
            continue
        column, op, label = _RULES[name]
        if column == "dropped":
            value = trials.get(
                "client_controls_unsent", pd.Series(pd.NA, index=trials.index)
            ).astype("Float64") + trials.get(
                "client_controls_dropped", pd.Series(pd.NA, index=trials.index)
            ).astype("Float64")
        else:
            value = trials.get(column, pd.Series(pd.NA, index=trials.index)).astype("Float64")
        met = (value < threshold) if op == "<" else (value > threshold)
        met = met.fillna(False).astype(bool)
        why = why.where(
            ~met,
            why
            + [
                f"; {label} {v:g} {op} {threshold:g}" if m else ""
                for v, m in zip(value.fillna(0), met, strict=True)
            ],
        )
        hit |= met
    new = hit & ~trials["excluded"].fillna(False).astype(bool)
    trials["client_excluded"] = new
    reason = "client conditions: " + why.str.removeprefix("; ")
    trials["exclusion_reason"] = trials["exclusion_reason"].astype("object").where(~new, reason)
    trials["exclusion_reason"] = trials["exclusion_reason"].astype("string")
    trials["excluded"] = trials["excluded"].fillna(False).astype(bool) | new
    return trials


def unflag(trials: pd.DataFrame) -> pd.DataFrame:
    """`trials` as before `flag`: its client exclusions undone."""
    if "client_excluded" not in trials:
        return trials
    trials = trials.copy()
    mine = trials["client_excluded"].astype(bool)
    trials["excluded"] = trials["excluded"].astype(bool) & ~mine
    trials["exclusion_reason"] = trials["exclusion_reason"].where(~mine, pd.NA)
    trials["client_excluded"] = False
    return trials


def parse_option(text: str) -> dict[str, float]:
    """`psnlab report --exclude-trials-if "fps_p5_below=20,latency_ms_above=200"`."""
    out: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"{part!r}: expected name=value")
        out[name.strip()] = float(value)
    return out
