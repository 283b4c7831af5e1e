"""One way to print a benchmark: a table for people, one JSON line for machines."""

from __future__ import annotations

import json
import math
import numbers
import platform
from collections.abc import Mapping, Sequence
from typing import Any


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, numbers.Real) and not math.isfinite(value)):
        return "n/a"  # not measured in this run (the JSON line says null)
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e5 else f"{value:,.0f}"
    return str(value)


def table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Render rows (dicts with the same keys) as a plain aligned text table."""
    if not rows:
        return "(no rows)"
    keys = list(rows[0].keys())
    cells = [[_fmt(r.get(k, "")) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = "  ".join(k.ljust(w) for k, w in zip(keys, widths, strict=True))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(out)


def _strict(value: Any) -> Any:
    """`value` with every non-finite float as None: JSON has no NaN or Infinity, and a figure
    a run could not measure reads null, never a number."""
    if isinstance(value, numbers.Real) and not isinstance(value, numbers.Integral):
        return float(value) if math.isfinite(value) else None  # numpy's float32 included
    if isinstance(value, Mapping):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    return value


def emit(
    name: str,
    rows: Sequence[Mapping[str, Any]],
    summary: Mapping[str, Any],
    json_out: bool = False,
) -> dict[str, Any]:
    """Print the table of `rows`, then the summary; with `json_out` the summary (plus the
    benchmark's name and the machine) as one JSON object on the last line."""
    print(f"== psnlab bench {name} ==")
    print(table(rows))
    machine = f"{platform.machine()} {platform.python_version()}"
    result = {"bench": name, **summary, "machine": machine}
    if json_out:
        print(json.dumps(_strict(result), default=float, allow_nan=False))
    else:
        print()
        for k, v in summary.items():
            print(f"{k}: {_fmt(v)}")
    return result
