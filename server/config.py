"""Settings in one place: environment variables `PSNLAB_*` and `DATABASE_URL`."""

from __future__ import annotations

import socket
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

ROOT = Path(__file__).resolve().parent.parent


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PSNLAB_", extra="ignore")

    database_url: str = Field(
        default=f"sqlite:///{ROOT / 'data' / 'psnlab.sqlite'}",
        validation_alias=AliasChoices("DATABASE_URL", "PSNLAB_DATABASE_URL"),
        description="SQLAlchemy URL; the embedded default is a SQLite file under data/.",
    )
    host: str = "127.0.0.1"
    port: int = 8000
    public_url: str = Field(default="", description="Base URL of links (default: host:port)")
    secure_cookies: bool = Field(default=False, description="Set behind HTTPS.")
    trusted_proxies: str = Field(
        default="",
        description="Comma list of IPs/CIDRs of reverse proxies whose "
        "X-Forwarded-For is believed (the right-most untrusted address is the client); "
        "empty: the header is ignored, whoever sends it.",
    )
    tick_hz: float = 60.0
    flush_interval_s: float = 0.5
    watchdog_s: float = 0.25
    sample_buffer_max: int = Field(
        default=60 * 60 * 5, description="Samples held in memory while the database is away."
    )
    views: bool = Field(
        default=True,
        description="Serve each participant's 3D view (viser); off for headless bot studies.",
    )
    view_direct: bool = Field(
        default=False,
        description="Tell nginx on this machine (deploy/nginx) where each participant's view "
        "server listens, so that the view's WebSocket goes straight to the worker, off the "
        "app's event loop; off: the app relays it (nginx elsewhere, or no nginx).",
    )
    process_per_participant: bool = Field(
        default=True,
        description="Run each participant's simulation, view and trial in a "
        "process of its own (False: threads of the app's process).",
    )
    worker_start: Literal["forkserver", "spawn"] = Field(
        default="forkserver",
        description="How participants' workers start: forked from a server that has loaded "
        "their libraries once (their pages shared: about half the memory per worker), or "
        "each a fresh interpreter (docs/performance.md, 'Worker memory').",
    )
    max_workers: int = Field(
        default=8,
        ge=0,
        description="Participants' workers (about 110 MB each, 200 MB resident) alive at "
        "once; at the bound a start answers 503 with Retry-After (0: no bound).",
    )
    worker_idle_s: float = Field(
        default=300.0,
        ge=0,
        description="A worker with no trial for this long ends "
        "(0: never); the participant's next start makes a new one.",
    )
    heartbeat_timeout_s: float = Field(
        default=0.8,
        gt=0,
        description="A page that sent heartbeats and then none for this "
        "long (a frozen tab) has its trial held.",
    )
    host_name: str = Field(
        default="",
        description="This app host's name among several sharing a database "
        "(recorded on its trials; default: the machine's host name and the port).",
    )
    host_lease_s: float = Field(
        default=15.0,
        gt=0,
        description="A host silent this long is taken for dead by the "
        "others, which interrupt its running trials (renewed every third of it).",
    )
    log_json: bool = True
    allow_bot_time_scale: bool = Field(
        default=True, description="Bot sessions may run faster than real time."
    )

    def app_host_name(self) -> str:
        return self.host_name or f"{socket.gethostname()}:{self.port}"

    def base_url(self) -> str:
        return self.public_url.rstrip("/") or f"http://{self.host}:{self.port}"


@lru_cache
def get_settings() -> Settings:
    return Settings()
