"""What the `psnlab` commands do (server/cli.py declares them). Errors people can act on are
printed as one line on stderr with exit status 2; nothing is written when input is invalid."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import TypedDict

import typer
from sqlalchemy import select

from server.config import ROOT, get_settings
from server.storage import db, repo
from server.storage.models import Experimenter, Participant, Study, ZpdArtifact
from server.study.protocol import ProtocolError, load_protocol

DEMO_PROTOCOL = ROOT / "study_protocols" / "demo.yaml"


class UvicornOptions(TypedDict):
    """Keyword arguments of uvicorn.run / uvicorn.Config that `psnlab serve` sets."""

    log_level: str
    ws_max_size: int
    ws_per_message_deflate: bool
    proxy_headers: bool


# proxy_headers=False: uvicorn would otherwise believe X-Forwarded-For from any loopback peer
# (its default); the app decides whom to believe (server/security.py: PSNLAB_TRUSTED_PROXIES).
# ws_per_message_deflate=False: the view's frames are zstd-compressed by viser already and the
# controls are a hundred bytes, so deflating them again gains nothing (its measured share of
# the app's CPU was within the noise: docs/performance.md, "The app's CPU").
UVICORN_OPTIONS: UvicornOptions = {
    "log_level": "warning",
    "ws_max_size": 1 << 16,
    "ws_per_message_deflate": False,
    "proxy_headers": False,
}


def fail(message: str, code: int = 2) -> None:
    typer.echo(f"psnlab: {message}", err=True)
    raise typer.Exit(code)


def _database_ready() -> None:
    try:
        db.upgrade()
    except db.DatabaseUnavailable as exc:
        fail(str(exc))


def db_upgrade(revision: str = "head", demo: bool = False) -> None:
    try:
        db.upgrade(revision=revision)
    except db.DatabaseUnavailable as exc:
        fail(str(exc))
    typer.echo(
        f"database {db.describe(get_settings().database_url)} at revision {db.current_revision()}"
    )
    if demo:  # once, before several hosts start (docker-compose.yml's `migrate`)
        for line in ensure_demo():
            typer.echo(line)


def db_downgrade(revision: str = "base") -> None:
    try:
        db.downgrade(revision=revision)
    except db.DatabaseUnavailable as exc:
        fail(str(exc))
    typer.echo(f"database downgraded to {db.current_revision() or 'base'}")


def participant_link(code: str) -> str:
    return f"{get_settings().base_url()}/p/{code}"


def study_create(protocol: Path, name: str | None = None, links: int = 0) -> None:
    try:
        model, text = load_protocol(protocol)
    except ProtocolError as exc:
        fail(f"invalid protocol\n{exc}")
    _database_ready()
    from server.study import estimators

    try:
        with db.session_scope() as s:
            study = estimators.create_study(s, model, text, name=name, actor="cli")
            parts = repo.create_participants(s, study, links, actor="cli") if links else []
            lines = [
                f"study {study.id}: {study.name} ({study.task}, conditions "
                f"{', '.join(model.conditions)}; phi_zpd {_frozen(study.estimators)})",
                *(f"  {p.condition:8s} {participant_link(p.code)}" for p in parts),
            ]
    except estimators.EstimatorError as exc:  # rolled back: nothing is written
        fail(f"invalid protocol\n{protocol}: {exc}")
    for line in lines:
        typer.echo(line)


def _frozen(frozen: dict[str, dict[str, object]] | None) -> str:
    items = (frozen or {}).items()
    return ", ".join(f"{m} v{ref['version']} {str(ref['sha256'])[:12]}" for m, ref in items)


def study_list() -> None:
    _database_ready()
    with db.session_scope() as s:
        for st in s.scalars(select(Study).order_by(Study.id)):
            n = len(st.participants)
            typer.echo(f"{st.id:4d}  {st.status:6s}  {st.task:8s}  {n:4d} participants  {st.name}")


def admin_create(username: str, role: str = "admin", password: str | None = None) -> None:
    from server.security import hash_password, new_password

    if role not in ("admin", "experimenter", "analyst"):
        fail(f"role must be admin, experimenter or analyst, not {role!r}")
    _database_ready()
    generated = password is None
    password = password or new_password()
    with db.session_scope() as s:
        if s.scalar(select(Experimenter).where(Experimenter.username == username)):
            fail(f"an account named {username!r} exists already")
        repo.create_experimenter(s, username, hash_password(password), role)
    typer.echo(
        f"account {username} ({role}) created"
        + (f"; one-time password: {password}" if generated else "")
    )


def ensure_demo() -> list[str]:
    """Create the demo study and an admin account when none exists; return lines to print."""
    from server.security import hash_password, new_password

    lines: list[str] = []
    base = get_settings().base_url()
    with db.session_scope() as s:
        if s.scalar(select(Experimenter).limit(1)) is None:
            pw = new_password()
            repo.create_experimenter(s, "admin", hash_password(pw), "admin")
            lines.append(f"admin account: admin / {pw}  (one-time password: change it)")
        study = s.scalar(select(Study).where(Study.name == "Demo (racing)"))
        if study is None:
            model, text = load_protocol(DEMO_PROTOCOL)
            from server.study import estimators

            study = estimators.create_study(s, model, text, actor="demo")
        fresh = s.scalar(
            select(Participant)
            .where(Participant.study_id == study.id, Participant.status == "invited")
            .limit(1)
        )
        if fresh is None:
            fresh = repo.create_participants(s, study, 1, actor="demo")[0]
        lines.append(f"participant demo link: {base}/p/{fresh.code}")
    lines.append(f"admin dashboard:       {base}/admin")
    return lines


def serve(host: str = "127.0.0.1", port: int = 8000, demo: bool = False) -> None:
    import os

    import uvicorn

    os.environ["PSNLAB_HOST"] = host
    os.environ["PSNLAB_PORT"] = str(port)
    get_settings.cache_clear()
    _database_ready()
    if demo:
        for line in ensure_demo():
            typer.echo(line)
    from server.app import create_app

    typer.echo(
        f"serving PSN Lab on http://{host}:{port}  (database "
        f"{db.describe(get_settings().database_url)})"
    )
    sys.stdout.flush()
    uvicorn.run(create_app(), host=host, port=port, **UVICORN_OPTIONS)


# -- phi_zpd estimators (server/study/estimators.py) ------------------------------------------


def _report_lines(art: ZpdArtifact) -> list[str]:
    from server.study import estimators

    d = estimators.describe(art)
    prov, rep = d["provenance"] or {}, d["report"] or {}
    lines = [
        f"{d['task']} version {d['version']}  sha256 {d['sha256']}",
        f"  {d['kind']} on {d['features']}; source {d['source']}"
        + (f", study {d['study_id']}" if d["study_id"] else "")
        + (f", participant {d['participant_id']}" if d["participant_id"] else "")
        + f"; code {prov.get('code_version', '?')}",
    ]
    for name in ("rho_sa", "rho_ua"):
        m = rep.get(name)
        if m:
            r2 = "n/a" if m.get("r2") is None else f"{m['r2']:.3f}"
            rmse = "n/a" if m.get("rmse") is None else f"{m['rmse']:.3g}"
            lines.append(
                f"  {name}: {m['states']} states from {m['participants']} participants; "
                f"held-out RMSE {rmse}, R^2 {r2} ({rep.get('folds')} folds by participant)"
            )
    if "phi_positive_share" in rep:
        q = rep.get("phi_quantiles", {})
        lines.append(
            f"  phi > 0 on {100 * rep['phi_positive_share']:.1f} % of the training states; "
            f"median {q.get('50', math.nan):.3f}, 95th percentile {q.get('95', math.nan):.3f}"
        )
    if not rep:
        lines.append("  no quality report (" + str(d["source"]) + ")")
    return lines


def _heatmap(art: ZpdArtifact, out: Path) -> Path:
    from server.assist import zpd
    from server.assist.plot import plot_zpd

    out.mkdir(parents=True, exist_ok=True)
    path = out / f"zpd_{art.task}_v{art.version}.png"
    return plot_zpd(art.task, path, zpd.from_dict(art.params))


def zpd_train(study_id: int, task: str, include_psn: bool, out: Path, norm: str = "affine") -> None:
    from server.assist.train import TooLittleData
    from server.study import estimators

    _database_ready()
    try:
        with db.session_scope() as s:
            art = estimators.train_from_study(s, study_id, task, include_psn=include_psn, norm=norm)
            lines = _report_lines(art)
            png = _heatmap(art, out)
    except TooLittleData as exc:
        fail(f"not trained, nothing stored: {exc}")
    except ValueError as exc:
        fail(str(exc))
    typer.echo("stored phi_zpd estimator " + lines[0])
    for line in lines[1:]:
        typer.echo(line)
    typer.echo(f"  heatmap: {png}")


def zpd_list(task: str | None) -> None:
    from server.study import estimators

    _database_ready()
    with db.session_scope() as s:
        estimators.ensure_shipped(s)
        for art in repo.zpd_artifacts(s, task):
            r2 = ((art.report or {}).get("rho_sa") or {}).get("r2")
            src = (art.provenance or {}).get("source", "trained")
            typer.echo(
                f"{art.task:8s} v{art.version:<4d} {art.sha256[:12]}  {art.features:18s} "
                f"{src:8s} rho_sa R^2 {'n/a' if r2 is None else f'{r2:.2f}'}"
            )


def zpd_show(task: str, ref: str, out: Path) -> None:
    from server.study import estimators

    _database_ready()
    try:
        with db.session_scope() as s:
            art = estimators.resolve(s, task, ref, None)
            lines = _report_lines(art)
            png = _heatmap(art, out)
    except estimators.EstimatorError as exc:
        fail(str(exc))
    for line in lines:
        typer.echo(line)
    typer.echo(f"  heatmap: {png}")


def zpd_export_default(task: str, ref: str) -> None:
    import json

    from server.assist import zpd
    from server.study import estimators

    _database_ready()
    try:
        with db.session_scope() as s:
            art = estimators.resolve(s, task, ref, None)
            payload = {
                "estimator": art.params,
                "provenance": {**art.provenance, "version": art.version, "sha256": art.sha256},
            }
    except estimators.EstimatorError as exc:
        fail(str(exc))
    path = zpd.default_path(task)
    path.write_text(json.dumps(payload, default=str))
    typer.echo(
        f"wrote {path} from {task} version {art.version} ({art.sha256[:12]}); databases that "
        "already hold a version 0 keep theirs"
    )


def matched_alpha(study_id: int, quantiles: int) -> None:
    """Print the blended_matched arm's alpha_samples measured on a study's PSN trials."""
    from server.study import matched_alpha

    _database_ready()
    try:
        with db.session_scope() as s:
            m = matched_alpha.measure(s, study_id, quantiles)
    except matched_alpha.NoPsnAlpha as exc:
        fail(str(exc))
    typer.echo(m.snippet(), nl=False)


# -- reminders of studies over days (server/study/reminders.py) -------------------------------


def reminders_send(study_id: int | None, tz: str, dry_run: bool) -> None:
    from server.study import reminders

    _database_ready()
    if not dry_run and not reminders.configured():
        fail("no reminder sender is configured: set PSNLAB_SMTP_HOST and PSNLAB_SMTP_FROM")
    res = reminders.send_due(db.session_scope, study_id, participant_link, tz, dry_run=dry_run)
    verb = "would send" if dry_run else "sent"
    typer.echo(
        f"reminders: {verb} {res.skipped if dry_run else res.sent}, failed {res.failed}"
        + ("" if dry_run else f", skipped {res.skipped}")
    )
    for err in res.errors or []:
        typer.echo(f"  {err}", err=True)
    if res.failed:
        raise typer.Exit(1)
