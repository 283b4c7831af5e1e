"""What the `psnlab` commands do (server/cli.py declares them). Errors people can act on are
printed as one line on stderr with exit status 2; nothing is written when input is invalid."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TypedDict

import typer
from sqlalchemy import select

from server.config import ROOT, get_settings
from server.storage import db, repo
from server.storage.models import Experimenter, Participant, Study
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
# the app's CPU was within the noise: docs/performance.md, "Sixth session").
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
    with db.session_scope() as s:
        study = repo.create_study(s, model, text, name=name, actor="cli")
        parts = repo.create_participants(s, study, links, actor="cli") if links else []
        typer.echo(
            f"study {study.id}: {study.name} ({study.task}, "
            f"conditions {', '.join(model.conditions)})"
        )
        for p in parts:
            typer.echo(f"  {p.condition:8s} {participant_link(p.code)}")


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
            study = repo.create_study(s, model, text, actor="demo")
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
