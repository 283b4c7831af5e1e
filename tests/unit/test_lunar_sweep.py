"""The sweep file of `psnlab sweep`: a grid is every combination, a list is itself, dotted names
reach nested configs, and unknown names are clear errors."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from server.learners.lunar.sweep import config_of, format_summary, points_of, summarise


def test_a_grid_is_every_combination_and_points_are_a_list() -> None:
    grid = points_of({"grid": {"method": ["psn"], "psn.beam": [2, 3], "psn.alpha": [0.1, 0.3]}})
    assert len(grid) == 4 and {(p["psn.beam"], p["psn.alpha"]) for p in grid} == {
        (2, 0.1),
        (2, 0.3),
        (3, 0.1),
        (3, 0.3),
    }
    assert points_of({"points": [{"method": "none"}]}) == [{"method": "none"}]
    with pytest.raises(ValueError, match="exactly one"):
        points_of({"grid": {"alpha": [1]}, "points": []})


def test_parameters_set_the_students_config() -> None:
    method, cfg = config_of({"method": "psn", "psn.beam": 2, "alpha": 0.3}, episodes=7)
    assert method == "psn" and cfg.psn.beam == 2 and cfg.alpha == 0.3 and cfg.episodes == 7
    with pytest.raises(ValueError, match="unknown parameter 'psn.nope'"):
        config_of({"psn.nope": 1}, episodes=2)
    with pytest.raises(ValueError, match="unknown method"):
        config_of({"method": "copilot"}, episodes=2)


def test_the_summary_is_mean_and_standard_error_over_seeds() -> None:
    rows = pd.DataFrame(
        {
            "params": ["a", "a", "b", "b"],
            "seed": [0, 1, 0, 1],
            "unassisted_return": [1.0, 3.0, 0.0, 0.0],
            "assisted_return": [0.0] * 4,
            "training_return": [0.0] * 4,
            "landing_rate": [0.0] * 4,
            "crashes": [0, 0, 0, 0],
        }
    )
    s = summarise(rows)
    assert s.unassisted_return_mean.tolist() == [2.0, 0.0]
    assert s.unassisted_return_se.tolist() == pytest.approx([1.0, 0.0])  # sd sqrt(2) / sqrt(2)
    assert format_summary(s).unassisted_return.iloc[0] == "2.00 ± 1.00"


def test_the_sweep_figure_draws_each_parameter_set(tmp_path: Path) -> None:
    from PIL import Image

    from server.learners.lunar.plots import plot_sweep

    rows = pd.DataFrame(
        {
            "params": ['{"alpha": 0.1}'] * 2 + ['{"alpha": 0.5}'] * 2,
            "param_method": ["blended"] * 4,
            "param_alpha": [0.1, 0.1, 0.5, 0.5],
            "seed": [0, 1, 0, 1],
            "episodes": [10] * 4,
            "unassisted_return": [1.0, 3.0, -2.0, 0.0],
            "landing_rate": [0.0, 0.5, 0.0, 0.0],
            "crashes": [3, 1, 4, 4],
        }
    )
    path = tmp_path / "sweep.png"
    # the x labels name what varies between the sets (alpha), not what all share (method)
    assert plot_sweep(rows, path) == ["alpha = 0.1", "alpha = 0.5"]
    with Image.open(path) as im:
        assert im.format == "PNG" and im.width > 1000
    import matplotlib.pyplot as plt

    assert not plt.get_fignums()  # the figure was closed, not left open per sweep
