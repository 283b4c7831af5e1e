"""Questionnaire instruments in the analysis frames: NASA-TLX (server/study/instruments.py).

`data.answers` holds the six subscale answers as rows like any item (`tlx_mental`, ...);
`data.participants` gets, per NASA-TLX item of the protocol (`id: tlx`), one float64 column
per subscale (`tlx_mental` ... `tlx_frustration`, 0-100, higher = more workload, performance
included) and the raw TLX score `tlx_raw_tlx` = their mean (NaN unless all six were answered),
beside the condition, so that `data.participants.groupby("condition")["tlx_raw_tlx"]` is the
workload comparison."""

from __future__ import annotations

from typing import Any

import pandas as pd

from server.study.instruments import tlx_ids


def tlx_items(protocol: dict[str, Any] | None) -> list[str]:
    """The ids of the protocol's NASA-TLX items, in questionnaire order."""
    return [
        str(i["id"])
        for i in (protocol or {}).get("questionnaire") or []
        if isinstance(i, dict) and i.get("type") == "nasa_tlx"
    ]


def tlx_scores(answers: pd.DataFrame, item_ids: list[str]) -> pd.DataFrame:
    """Per participant (index participant_id): `<id>_<subscale>` and `<id>_raw_tlx`."""
    cols: dict[str, pd.Series] = {}
    for item_id in item_ids:
        ids = tlx_ids(item_id)
        sub = answers[answers["item_id"].isin(ids)]
        wide = sub.pivot_table(
            index="participant_id", columns="item_id", values="value_num", aggfunc="last"
        ).reindex(columns=ids)
        for c in ids:
            cols[c] = wide[c].astype("float64")
        cols[f"{item_id}_raw_tlx"] = wide[ids].mean(axis=1, skipna=False).astype("float64")
    return pd.DataFrame(cols)


def add_tlx(
    participants: pd.DataFrame, answers: pd.DataFrame, protocol: dict[str, Any] | None
) -> pd.DataFrame:
    """`participants` with the NASA-TLX columns joined (NaN for those who did not answer)."""
    items = tlx_items(protocol)
    if not items:
        return participants
    scores = tlx_scores(answers, items)
    out = participants.join(scores, on="participant_id")
    for c in scores.columns:  # a study nobody has answered yet still has the columns
        out[c] = out[c].astype("float64")
    return out
