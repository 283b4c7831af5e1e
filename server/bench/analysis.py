"""`psnlab bench analysis [--samples N] [--json]`: generate a study of 60 participants x 10
trials (the parking protocol) with about N samples in total (default 6.5 M: 3 minutes at 60 Hz
a trial), then time what an analyst does: load it, analyse it (gains, safety, every Welch
test) and draw every figure of the report. The figures read a uniform subsample of the samples;
the analysis reads only the per-trial metrics. Generation is timed apart (not part of the
budget of 60 s)."""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path

from server.bench.report import emit

PARTICIPANTS = 60
TRIALS = 10  # the parking protocol: 2 baseline, 4 practice, 2 evaluation, 2 out-of-distribution


def main(samples: int = 6_500_000, json_out: bool = False, keep: Path | None = None) -> dict:
    import analysis
    from analysis.gains import analyse
    from analysis.report import figure_samples, make_figures
    from analysis.synth import SynthSpec, samples_per_trial_for, write_study
    from server.storage import db

    if samples < PARTICIPANTS * TRIALS:
        raise ValueError(f"--samples must be at least {PARTICIPANTS * TRIALS}")
    with tempfile.TemporaryDirectory(prefix="psnlab-bench-analysis-") as tmp:
        path = (keep or Path(tmp)) / "bench.sqlite"
        url = f"sqlite:///{path}"
        t0 = time.perf_counter()
        db.upgrade(url)
        engine = db.make_engine(url)
        spec = SynthSpec(
            task="parking",
            n_per_condition=PARTICIPANTS // 3,
            seed=0,
            samples_per_trial=samples_per_trial_for(samples, PARTICIPANTS, TRIALS),
        )
        made = write_study(engine, spec)
        engine.dispose()
        t_gen = time.perf_counter() - t0

        t0 = time.perf_counter()
        data = analysis.load(url, study_id=made.study_id)
        fig_samples = figure_samples(data)
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        results = analyse(data)
        t_analyse = time.perf_counter() - t0
        t0 = time.perf_counter()
        figs = make_figures(data, results, fig_samples)
        for fig in figs.values():  # rendering is part of the cost
            fig.canvas.draw()
        t_figures = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
    total = t_load + t_analyse + t_figures
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows = [
        {"step": "generate (not timed in seconds)", "seconds": t_gen, "rows": made.samples},
        {"step": "load (trials + figure subsample)", "seconds": t_load, "rows": len(fig_samples)},
        {
            "step": "analyse (gains, safety, Welch)",
            "seconds": t_analyse,
            "rows": len(results.tests),
        },
        {"step": "figures (draw all)", "seconds": t_figures, "rows": len(figs)},
    ]
    summary = {
        "samples": made.samples,
        "participants": made.participants,
        "trials": made.trials,
        "seconds": round(total, 3),
        "load_s": round(t_load, 3),
        "analyse_s": round(t_analyse, 3),
        "figures_s": round(t_figures, 3),
        "generate_s": round(t_gen, 3),
        "db_mb": round(size_mb, 1),
        "peak_rss_mb": round(peak_mb, 1),
        "within_60s": total <= 60.0,
    }
    return emit("analysis", rows, summary, json_out)
