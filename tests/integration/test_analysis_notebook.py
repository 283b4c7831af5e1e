"""The analyst's notebook runs top to bottom (nbclient, the venv's python3 kernel) on a study
in a database this test creates."""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbclient import NotebookClient

from analysis.synth import SynthSpec, make_database

NOTEBOOK = Path(__file__).resolve().parents[2] / "analysis" / "notebooks" / "analysis.ipynb"


def test_notebook_runs_on_a_created_study(tmp_path, monkeypatch) -> None:
    url = f"sqlite:///{tmp_path / 'nb.sqlite'}"
    (made,) = make_database(
        url, SynthSpec(task="parking", n_per_condition=4, samples_per_trial=120, seed=5)
    )
    monkeypatch.setenv("PSNLAB_ANALYSIS_SOURCE", url)
    monkeypatch.setenv("PSNLAB_ANALYSIS_STUDY", str(made.study_id))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(
        nb, kernel_name="python3", timeout=300, resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "\n".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert url in text and "report.html" in text and "task: parking" in text
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 4  # bars, phi_zpd map, paths, learning curves
