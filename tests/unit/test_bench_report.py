"""A benchmark's JSON line is JSON: a figure a run could not measure (NaN, None) reads null,
and the table for people says "n/a" for it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server.bench.load import _per
from server.bench.report import emit


def _reject(constant: str) -> None:
    raise ValueError(f"not JSON: {constant}")


def test_unmeasured_figures_are_null_in_the_json_line_and_n_a_in_the_table(
    capsys: pytest.CaptureFixture[str],
) -> None:
    rows = [{"participants": 8, "cpu": float("nan"), "hz": None, "late": 0.5}]
    summary = {
        "at_8": float("nan"),
        "inf": float("inf"),
        "f32": np.float32("nan"),  # not a Python float: json's default=float would pass it on
        "runs": {"8": {"x": [1.0, float("nan")]}},
    }
    emit("probe", rows, summary, json_out=True)
    out = capsys.readouterr().out.strip().splitlines()
    line = json.loads(out[-1], parse_constant=_reject)  # NaN or Infinity would raise here
    assert line["at_8"] is None and line["inf"] is None and line["f32"] is None
    assert line["runs"] == {"8": {"x": [1.0, None]}}
    assert out[3].split() == ["8", "n/a", "n/a", "0.5"]  # under the title, header, rule


def test_a_window_figure_is_none_when_the_run_had_no_window() -> None:
    assert _per(None, 20.0, 3) is None and _per(1.0, None, 3) is None
    assert _per(2.0, 8.0, 3) == 0.25
