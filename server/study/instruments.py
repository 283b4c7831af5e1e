"""Built-in questionnaire instruments: a protocol names one in a single item, e.g.
`- {id: tlx, type: nasa_tlx}`, and it becomes several stored answers with stable ids.

NASA-TLX (Hart & Staveland, 1988), raw ("RTLX", Hart 2006: no pairwise weighting): six
subscales rated 0-100 in steps of 5 (the paper form's 21 marks), stored as
`<item id>_<subscale>` (tlx_mental, tlx_physical, tlx_temporal, tlx_performance, tlx_effort,
tlx_frustration for `id: tlx`). Performance runs from "Perfect" (0) to "Failure" (100), so
that on every subscale a higher number means more workload; the raw TLX score is the mean of
the six (`raw_tlx`)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Subscale:
    key: str
    title: str
    prompt: str
    low: str
    high: str


NASA_TLX: tuple[Subscale, ...] = (
    Subscale(
        "mental", "Mental demand", "How mentally demanding was the task?", "Very low", "Very high"
    ),
    Subscale(
        "physical",
        "Physical demand",
        "How physically demanding was the task?",
        "Very low",
        "Very high",
    ),
    Subscale(
        "temporal",
        "Temporal demand",
        "How hurried or rushed was the pace of the task?",
        "Very low",
        "Very high",
    ),
    Subscale(
        "performance",
        "Performance",
        "How successful were you in accomplishing what you were asked to do?",
        "Perfect",
        "Failure",
    ),
    Subscale(
        "effort",
        "Effort",
        "How hard did you have to work to accomplish your level of performance?",
        "Very low",
        "Very high",
    ),
    Subscale(
        "frustration",
        "Frustration",
        "How insecure, discouraged, irritated, stressed, and annoyed were you?",
        "Very low",
        "Very high",
    ),
)
TLX_MIN, TLX_MAX, TLX_STEP = 0, 100, 5
TLX_PROMPT = "How did you find the driving? Mark each scale."
# The longest suffix ("_frustration") must fit questionnaire_responses.item_id (64).
MAX_ID = 64 - max(len(s.key) + 1 for s in NASA_TLX)
INSTRUMENTS = ("nasa_tlx",)


def tlx_ids(item_id: str) -> list[str]:
    """The stored item ids of a NASA-TLX item, in the standard order."""
    return [f"{item_id}_{s.key}" for s in NASA_TLX]


def answer_ids(item: Any) -> list[str]:
    """The ids under which an item's answers arrive and are stored."""
    return tlx_ids(item.id) if item.type == "nasa_tlx" else [item.id]


def item_view(item: Any) -> dict[str, Any]:
    """An item as the participant page gets it; an instrument with its subscales."""
    out = item.model_dump()
    if item.type == "nasa_tlx":
        out["prompt"] = item.prompt or TLX_PROMPT
        out["min"], out["max"], out["step"] = TLX_MIN, TLX_MAX, TLX_STEP
        out["subscales"] = [
            {
                "id": f"{item.id}_{s.key}",
                "title": s.title,
                "prompt": s.prompt,
                "labels": [s.low, s.high],
            }
            for s in NASA_TLX
        ]
    return out


def tlx_values(item: Any, answers: Mapping[str, Any]) -> list[tuple[str, float]]:
    """Check one NASA-TLX item's answers; returns (stored id, value) pairs. Raises ValueError
    with a sentence for the participant (the subscale's title, not its id)."""
    out = []
    for s, sid in zip(NASA_TLX, tlx_ids(item.id), strict=True):
        v = answers.get(sid)
        if v is None or v == "":
            if item.required:
                raise ValueError(f"{s.title}: please mark the scale")
            continue
        if (
            isinstance(v, bool)
            or not isinstance(v, int | float)
            or not np.isfinite(v)
            or not TLX_MIN <= v <= TLX_MAX
            or float(v) % TLX_STEP
        ):
            raise ValueError(
                f"{s.title}: choose a value from {TLX_MIN} to {TLX_MAX} in steps of {TLX_STEP}"
            )
        out.append((sid, float(v)))
    return out


def raw_tlx(values: Iterable[float | None]) -> float:
    """The raw TLX score: the mean of the six subscales (NaN unless all six are there)."""
    v = [np.nan if x is None else float(x) for x in values]
    return float(np.mean(v)) if len(v) == len(NASA_TLX) and np.isfinite(v).all() else np.nan
