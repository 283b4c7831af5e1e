"""The `psnlab` command. Every capability registers its subcommand here; each command imports
what it calls inside its function, so that `psnlab --help` stays fast and a missing optional
part fails alone."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    help="PSN Lab: human-subject studies of learning-aware shared autonomy.",
    no_args_is_help=True,
    add_completion=False,
)
db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
study_app = typer.Typer(help="Studies.", no_args_is_help=True)
admin_app = typer.Typer(help="Experimenter accounts.", no_args_is_help=True)
bench_app = typer.Typer(
    help="Benchmarks: a table, and with --json one JSON line.", no_args_is_help=True
)
plot_app = typer.Typer(help="Figures of the worlds and estimators (PNG).", no_args_is_help=True)
zpd_app = typer.Typer(help="Learnability (phi_zpd) estimators.", no_args_is_help=True)
reminders_app = typer.Typer(
    help="Return-visit reminders of studies over days (SMTP).", no_args_is_help=True
)
app.add_typer(db_app, name="db")
app.add_typer(study_app, name="study")
app.add_typer(admin_app, name="admin")
app.add_typer(bench_app, name="bench")
app.add_typer(plot_app, name="plot")
app.add_typer(zpd_app, name="zpd")
app.add_typer(reminders_app, name="reminders")

JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object on the last line.")]


TEST_ONLY = {"playwright": "make venv-test system-deps (Playwright and Debian chromium)"}


@contextmanager
def _needs_packages() -> Iterator[None]:
    """Around a command's import and call: a missing test-only package is one line saying what
    to install, not a traceback."""
    try:
        yield
    except ModuleNotFoundError as exc:  # a test-only package: say in one line what to install
        top = (exc.name or "").split(".")[0]
        if top not in TEST_ONLY:
            raise
        typer.echo(
            f"psnlab: this needs {top}, a test-only package; install it with: {TEST_ONLY[top]}",
            err=True,
        )
        raise typer.Exit(2) from None


# -- platform ----------------------------------------------------------------------------------


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Interface to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    demo: Annotated[bool, typer.Option(help="Create the demo study and an admin if none.")] = False,
) -> None:
    """Serve the platform (participant pages, admin dashboard, APIs)."""
    with _needs_packages():
        from server import commands

        commands.serve(host=host, port=port, demo=demo)


@db_app.command("upgrade")
def db_upgrade(
    revision: str = "head",
    demo: Annotated[
        bool,
        typer.Option(
            help="Then create the demo study and an admin if none (as `serve --demo` does)."
        ),
    ] = False,
) -> None:
    """Apply migrations up to REVISION (default: head)."""
    with _needs_packages():
        from server import commands

        commands.db_upgrade(revision=revision, demo=demo)


@db_app.command("downgrade")
def db_downgrade(revision: str = "base") -> None:
    """Revert migrations down to REVISION (default: base)."""
    with _needs_packages():
        from server import commands

        commands.db_downgrade(revision=revision)


@study_app.command("create")
def study_create(
    protocol: Annotated[Path, typer.Option(help="Protocol YAML file.")],
    name: Annotated[str | None, typer.Option(help="Study name (default: the protocol's).")] = None,
    links: Annotated[int, typer.Option(help="Participant links to generate.")] = 0,
) -> None:
    """Create a study from a protocol file (validated; nothing is written if it is invalid)."""
    with _needs_packages():
        from server import commands

        commands.study_create(protocol=protocol, name=name, links=links)


@study_app.command("list")
def study_list() -> None:
    """List the studies."""
    with _needs_packages():
        from server import commands

        commands.study_list()


@admin_app.command("create")
def admin_create(
    username: Annotated[str, typer.Option(help="Login name.")],
    role: Annotated[str, typer.Option(help="admin | experimenter | analyst")] = "admin",
    password: Annotated[str | None, typer.Option(help="Password (default: generated).")] = None,
) -> None:
    """Create an experimenter account; prints a generated password when none is given."""
    with _needs_packages():
        from server import commands

        commands.admin_create(username=username, role=role, password=password)


# -- benchmarks --------------------------------------------------------------------------------


@bench_app.command("sim")
def bench_sim(json_out: JsonOpt = False) -> None:
    """Simulation: ticks/s, snapshot/restore, batch rollouts, pybullet's racecar."""
    with _needs_packages():
        from server.bench.sim import main

        main(json_out=json_out)


@bench_app.command("stream")
def bench_stream(json_out: JsonOpt = False) -> None:
    """The 3D view: per-tick scene update cost with 0, 1 and 4 viewers."""
    with _needs_packages():
        from server.bench.stream import main

        main(json_out=json_out)


@bench_app.command("admin-export")
def bench_admin_export(json_out: JsonOpt = False) -> None:
    """Streamed study export through the admin routes: time and the server's peak memory."""
    with _needs_packages():
        from server.bench.admin_export import main

        main(json_out=json_out)


@bench_app.command("assist")
def bench_assist(json_out: JsonOpt = False) -> None:
    """Assistance: PSN decision time, NMPC solve time, ticks missed at real-time pace."""
    with _needs_packages():
        from server.bench.assist import main

        main(json_out=json_out)


@bench_app.command("db")
def bench_db(json_out: JsonOpt = False) -> None:
    """Sample writer throughput on SQLite and PostgreSQL against the naive ORM way."""
    with _needs_packages():
        from server.bench.db import main

        main(json_out=json_out)


@bench_app.command("e2e")
def bench_e2e(
    browser_nice: Annotated[
        int, typer.Option(help="CPU priority of the browser below the server's (0: equal).")
    ] = 10,
    dpr: Annotated[
        float, typer.Option(help="Fixed render resolution of the view (0: the page's own).")
    ] = 0.0,
    presses: Annotated[int, typer.Option(help="Key presses in the rendering browser.")] = 80,
    headless_presses: Annotated[
        int, typer.Option(help="Key presses of the non-rendering client.")
    ] = 200,
    json_out: JsonOpt = False,
) -> None:
    """Input-to-pose latency: a non-rendering client, then a real browser (without Playwright
    the browser part is skipped, and says what to install)."""
    if presses < 1 or headless_presses < 1:
        raise typer.BadParameter("--presses and --headless-presses must be at least 1")
    with _needs_packages():
        from server.bench.e2e import main

        main(
            json_out=json_out,
            presses=presses,
            dpr=dpr or None,
            browser_nice=browser_nice,
            headless_presses=headless_presses,
        )


@bench_app.command("load")
def bench_load(
    participants: Annotated[str, typer.Option(help="Comma-separated N values.")] = "1,2,4,8,12",
    seconds: Annotated[float, typer.Option(help="Driving time per N.")] = 30.0,
    front: Annotated[
        str,
        typer.Option(
            help="nginx: through nginx, each view straight to its worker (a deployment); "
            "nginx-relay: through nginx, the app relaying each view (compose); "
            "app: straight to the app, which relays every view."
        ),
    ] = "nginx",
    json_out: JsonOpt = False,
) -> None:
    """N bot participants at once under PSN: tick rate, late ticks, CPU per participant."""
    with _needs_packages():
        from server.bench.load import main

        main(participants=participants, seconds=seconds, json_out=json_out, front=front)


@bench_app.command("analysis")
def bench_analysis(
    samples: Annotated[int, typer.Option(help="Samples in the generated study.")] = 6_500_000,
    json_out: JsonOpt = False,
) -> None:
    """Load, analyse and plot a generated study."""
    with _needs_packages():
        from server.bench.analysis import main

        main(samples=samples, json_out=json_out)


@bench_app.command("nudge")
def bench_nudge(json_out: JsonOpt = False) -> None:
    """PSN's mechanism: a planted phi_zpd under psn vs blended; the beam's spread with the
    shipped estimators."""
    with _needs_packages():
        from server.bench.nudge import main

        main(json_out=json_out)


@bench_app.command("refit")
def bench_refit(json_out: JsonOpt = False) -> None:
    """phi_zpd refitted during a study: does it follow a learner whose learnable region moves,
    where the frozen estimator does not? (a synthetic learner with a known truth)"""
    with _needs_packages():
        from server.bench.refit import main

        main(json_out=json_out)


@bench_app.command("day")
def bench_day(
    json_out: JsonOpt = False,
    participants: Annotated[int, typer.Option(help="Bot participants over the day.")] = 24,
) -> None:
    """A study day through one server: bots arriving over time, a worker killed, PostgreSQL
    restarted."""
    with _needs_packages():
        from server.bench.day import main

        main(json_out=json_out, participants=participants)


@bench_app.command("cluster")
def bench_cluster(
    json_out: JsonOpt = False,
    hosts: Annotated[int, typer.Option(help="App hosts behind nginx (one is killed).")] = 3,
    participants: Annotated[int, typer.Option(help="Bot participants.")] = 6,
    dask: Annotated[
        str | None,
        typer.Option(help="A Dask scheduler's address: the bots drive from its workers."),
    ] = None,
) -> None:
    """Several app hosts behind nginx with one PostgreSQL; one host killed with SIGKILL."""
    with _needs_packages():
        from server.bench.cluster import main

        main(json_out=json_out, hosts=hosts, participants=participants, dask=dask)


@bench_app.command("lunar")
def bench_lunar(json_out: JsonOpt = False) -> None:
    """LunarLander students: environment steps per second."""
    with _needs_packages():
        from server.bench.lunar import main

        main(json_out=json_out)


# -- figures, estimators, studies by simulation, analysis --------------------------------------


@plot_app.command("track")
def plot_track(out: Path = Path("track.png")) -> None:
    """Top-down racing track with the expert trajectories coloured by speed."""
    with _needs_packages():
        from server.sim import plot

        plot.plot_track(out=out)


@plot_app.command("parking")
def plot_parking(out: Path = Path("parking.png")) -> None:
    """Top-down parking street with the expert manoeuvres."""
    with _needs_packages():
        from server.sim import plot

        plot.plot_parking(out=out)


@plot_app.command("zpd")
def plot_zpd(
    task: Annotated[str, typer.Option(help="racing | parking")],
    out: Annotated[Path | None, typer.Option(help="PNG path.")] = None,
) -> None:
    """Heatmap of phi_zpd over the track or the parking approach grid."""
    with _needs_packages():
        from server.assist import plot

        typer.echo(f"wrote {plot.plot_zpd(task=task, out=out)}")


@zpd_app.command("train")
def zpd_train(
    study: Annotated[int, typer.Option(help="Study id with calibration trials.")],
    task: Annotated[str, typer.Option(help="racing | parking")],
    include_psn: Annotated[
        bool, typer.Option(help="Let PSN's trials feed rho_sa too (default: fixed-alpha only).")
    ] = False,
    out: Annotated[Path, typer.Option(help="Folder of the phi_zpd heatmap PNG.")] = Path(
        "results/zpd"
    ),
    norm: Annotated[
        str,
        typer.Option(
            help="How the gap becomes phi: affine (the paper's, Sections 4-5), sigmoid "
            "(Section 3) or clipped (zero where assistance does not help)."
        ),
    ] = "affine",
) -> None:
    """Train phi_zpd from a study's completed trials; store it as the task's next version with
    its quality report (held-out error by participant) and draw its heatmap."""
    with _needs_packages():
        from server import commands

        commands.zpd_train(study_id=study, task=task, include_psn=include_psn, out=out, norm=norm)


@zpd_app.command("list")
def zpd_list(task: Annotated[str | None, typer.Option(help="racing | parking")] = None) -> None:
    """The stored estimators: version, hash, feature set, source, held-out R^2."""
    with _needs_packages():
        from server import commands

        commands.zpd_list(task=task)


@zpd_app.command("show")
def zpd_show(
    task: Annotated[str, typer.Option(help="racing | parking")],
    version: Annotated[str, typer.Option(help="Version, hash prefix or 'default'.")] = "default",
    out: Annotated[Path, typer.Option(help="Folder of the phi_zpd heatmap PNG.")] = Path(
        "results/zpd"
    ),
) -> None:
    """One stored estimator: its provenance and quality report, and its heatmap."""
    with _needs_packages():
        from server import commands

        commands.zpd_show(task=task, ref=version, out=out)


@zpd_app.command("export-default")
def zpd_export_default(
    task: Annotated[str, typer.Option(help="racing | parking")],
    version: Annotated[str, typer.Option(help="Version or hash prefix of a stored estimator.")],
) -> None:
    """Maintainers: write a stored estimator as the file shipped with the code
    (server/assist/data/zpd_TASK.json). A database imports that file once, as version 0, when
    it has none; no existing study or database changes."""
    with _needs_packages():
        from server import commands

        commands.zpd_export_default(task=task, ref=version)


@app.command()
def report(
    study: Annotated[int, typer.Option(help="Study id.")],
    out: Annotated[Path | None, typer.Option(help="Output folder.")] = None,
    exclude_trials_if: Annotated[
        str | None,
        typer.Option(
            help="Criteria on the trials' client conditions, e.g. 'fps_p5_below=20,"
            "latency_ms_above=200', in place of the protocol's exclude_trials_if."
        ),
    ] = None,
) -> None:
    """Write a self-contained HTML report and its tables as CSV."""
    crit = None
    if exclude_trials_if is not None:
        from analysis.client import parse_option

        try:
            crit = parse_option(exclude_trials_if)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--exclude-trials-if") from None
    with _needs_packages():
        from analysis.report import main

        main(study_id=study, out=out, exclude_trials_if=crit)


@reminders_app.command("send")
def reminders_send(
    study: Annotated[int | None, typer.Option(help="Study id (default: every study).")] = None,
    tz: Annotated[str, typer.Option(help="Time zone of the times in the messages.")] = "UTC",
    dry_run: Annotated[bool, typer.Option(help="Count what would be sent; send nothing.")] = False,
) -> None:
    """E-mail the reminder of every open session window not reminded yet, to the participants
    who left an address (SMTP from PSNLAB_SMTP_*); run it from cron every few minutes."""
    with _needs_packages():
        from server import commands

        commands.reminders_send(study_id=study, tz=tz, dry_run=dry_run)


@app.command()
def simulate(
    protocol: Annotated[Path, typer.Option(help="Protocol YAML file.")],
    participants: Annotated[int, typer.Option(help="Simulated participants.")] = 60,
    workers: Annotated[int, typer.Option(help="Bots driving at once.")] = 2,
    seed: int = 0,
    cluster: Annotated[
        str | None,
        typer.Option(
            help="A Dask scheduler's address: every bot is a task there, driving against "
            "this server (or PSNLAB_SIMULATE_URL). Default: --workers bots in this process."
        ),
    ] = None,
) -> None:
    """Run a whole study with simulated, learning participants through the real server."""
    with _needs_packages():
        from server.learners.simulate import main

        main(
            protocol=protocol,
            participants=participants,
            workers=workers,
            seed=seed,
            cluster=cluster,
        )


@app.command()
def power(study: Annotated[int, typer.Option(help="Study id.")]) -> None:
    """Participants per condition for 80 % power per learning metric (resampling, Welch)."""
    with _needs_packages():
        from analysis.power import main

        main(study_id=study)


@app.command("matched-alpha")
def matched_alpha(
    study: Annotated[int, typer.Option(help="Study id: a pilot or calibration with PSN trials.")],
    quantiles: Annotated[
        int, typer.Option(min=2, max=1001, help="Quantiles of alpha', from 0 to 1 inclusive.")
    ] = 21,
) -> None:
    """PSN's applied alpha' in a study, as a blended_matched arm's alpha_samples (YAML)."""
    with _needs_packages():
        from server import commands

        commands.matched_alpha(study_id=study, quantiles=quantiles)


@app.command()
def lunar(
    seeds: int = 10,
    episodes: int = 300,
    workers: int = 2,
    out: Path = Path("results/lunar"),
    methods: Annotated[
        str, typer.Option(help="Comma-separated methods (default: the five and the ablations).")
    ] = "",
    matched_alpha: Annotated[
        float | None,
        typer.Option(help="blended_matched's alpha for every seed (default: its seed's PSN)."),
    ] = None,
    cluster: Annotated[
        str | None,
        typer.Option(
            help="A Dask scheduler's address (tcp://HOST:PORT): run the students there "
            "(pip install 'psnlab[cluster]'). Default: local processes."
        ),
    ] = None,
) -> None:
    """The LunarLander simulated-student study: PSN, Bragg, Reddy, blended, none, and the
    ablations psn_w1_0, psn_phi_shuffled, blended_matched."""
    with _needs_packages():
        from server.learners.lunar.methods import METHODS
        from server.learners.lunar.study import main

        chosen = tuple(m.strip() for m in methods.split(",") if m.strip()) or METHODS
        main(
            seeds=seeds,
            episodes=episodes,
            workers=workers,
            out=out,
            methods=chosen,
            matched=matched_alpha,
            cluster=cluster,
        )


@app.command()
def sweep(
    grid: Annotated[Path, typer.Option(help="The sweep file: seeds, episodes, grid or points.")],
    out: Path = Path("results/sweep"),
    workers: int = 2,
    cluster: Annotated[
        str | None,
        typer.Option(help="A Dask scheduler's address: run the tasks there. Default: local."),
    ] = None,
) -> None:
    """LunarLander students over a grid of parameter sets and seeds: OUT/sweep.csv (a row per
    parameter set and seed) and OUT/summary.csv (mean and SE per parameter set)."""
    with _needs_packages():
        from server.learners.lunar.sweep import main

        main(grid=grid, out=out, workers=workers, cluster=cluster)


if __name__ == "__main__":
    app()
