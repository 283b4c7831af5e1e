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
    silence_timeout_s: float = Field(
        default=2.0,
        gt=0,
        description="A connected page that sends nothing at all (no control, no heartbeat) "
        "for this long has its running trial held until it sends again.",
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
    # -- bounded input (server/api/limits.py; docs/reliability.md, "Limits") ------------------
    max_body_participant: int = Field(
        default=256 * 1024,
        ge=1024,
        description="Bytes of a request body to the participant's routes (/api/p, /p, /s) and "
        "to anything not named below; a larger one is answered 413 before it is read.",
    )
    max_body_admin: int = Field(
        default=64 * 1024,
        ge=1024,
        description="Bytes of a request body to the staff's routes (/admin, /api/admin).",
    )
    max_body_upload: int = Field(
        default=320 * 1024,
        ge=1024,
        description="Bytes of a protocol upload (a 256 KiB protocol and its form); read only "
        "after the sender's staff session is checked.",
    )
    event_payload_max: int = Field(
        default=16 * 1024,
        ge=512,
        description="Bytes of one audit-log payload as JSON; a larger one is stored as a "
        "summary (its keys and size), never whole.",
    )
    participant_writes_per_min: int = Field(
        default=60,
        ge=1,
        description="Requests that change something (POST) per participant link and minute, "
        "after a burst of participant_writes_burst; more answer 429 with Retry-After.",
    )
    participant_writes_burst: int = Field(default=30, ge=1)
    system_checks_max: int = Field(
        default=10,
        ge=1,
        description="System checks one participant may store (a re-run replaces the last); "
        "more answer 429.",
    )
    open_link_new_per_address: int = Field(
        default=10,
        ge=1,
        description="New places the open link /s/{token} makes for one client address per "
        "open_link_address_window_s (a returning panel id is not new); more answer 429.",
    )
    open_link_address_window_s: float = Field(default=600.0, gt=0)
    open_link_new_per_token: int = Field(
        default=120,
        ge=1,
        description="New places one study's open link makes per open_link_token_window_s, "
        "whatever the addresses; more answer 429.",
    )
    open_link_token_window_s: float = Field(default=60.0, gt=0)
    open_link_arrivals_per_address: int = Field(
        default=60,
        ge=1,
        description="Open-link requests (new or returning) per client address and minute.",
    )
    open_link_place_margin: float = Field(
        default=0.25,
        ge=0,
        le=10,
        description="The cap of an open link's places: the protocol's recruitment.target_n "
        "plus this share of it (at least open_link_place_margin_min); see docs/protocols.md.",
    )
    open_link_place_margin_min: int = Field(default=10, ge=0)
    open_link_max_places: int = Field(
        default=1000,
        ge=1,
        description="The cap of an open link's places when its protocol gives no target_n.",
    )
    log_json: bool = True
    allow_bot_time_scale: bool = Field(
        default=True, description="Bot sessions may run faster than real time."
    )
    clock_offset_s: float = Field(
        default=0.0,
        description="Seconds added to the real time wherever the platform asks what time it "
        "is for a participant's schedule (server/study/clock.py): a rehearsal of a study "
        "over days, or a test.",
    )
    clock_file: str = Field(
        default="",
        description="A file holding more seconds to add (one number), re-read when it "
        "changes: how a test moves a running server's clock.",
    )
    smtp_host: str = Field(
        default="", description="SMTP server of the reminder sender (empty: off)."
    )
    smtp_port: int = 587
    smtp_username: str = ""
    smtp_password: str = ""
    smtp_from: str = Field(default="", description="The reminders' From address.")
    smtp_security: Literal["starttls", "ssl", "none"] = Field(
        default="starttls",
        description="starttls (port 587), ssl (implicit TLS, port 465) or none (a relay on "
        "this machine or a test server only).",
    )
    smtp_timeout_s: float = 20.0

    def app_host_name(self) -> str:
        return self.host_name or f"{socket.gethostname()}:{self.port}"

    def base_url(self) -> str:
        return self.public_url.rstrip("/") or f"http://{self.host}:{self.port}"


@lru_cache
def get_settings() -> Settings:
    return Settings()
