"""docker-compose.yml cannot be started here (no Docker engine): check it by other means."""

from __future__ import annotations

from pathlib import Path

import yaml
from sqlalchemy import make_url

ROOT = Path(__file__).resolve().parents[2]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_services_ports_and_environment() -> None:
    c = _compose()
    assert set(c["services"]) == {"db", "app"}
    db, app = c["services"]["db"], c["services"]["app"]
    assert db["image"].startswith("postgres:")
    assert {"POSTGRES_USER", "POSTGRES_DB", "POSTGRES_PASSWORD"} <= set(db["environment"])
    assert app["depends_on"]["db"]["condition"] == "service_healthy"
    assert "8000:8000" in app["ports"][0] and app["ports"][0].startswith("127.0.0.1:")
    url = make_url(app["environment"]["DATABASE_URL"].replace("${POSTGRES_PASSWORD:-psnlab}",
                                                              "pw"))
    assert url.get_backend_name() == "postgresql" and url.host == "db"
    assert url.username == db["environment"]["POSTGRES_USER"]
    assert url.database == db["environment"]["POSTGRES_DB"]
    assert app["command"][:2] == ["psnlab", "serve"]
    assert "pgdata" in c["volumes"]


def test_against_the_compose_schema_subset() -> None:
    """Every key is one the Compose specification defines for its level."""
    top = {"name", "services", "volumes", "networks", "configs", "secrets", "version"}
    service = {"image", "build", "command", "environment", "volumes", "ports", "depends_on",
               "healthcheck", "restart", "networks", "entrypoint", "env_file", "expose"}
    health = {"test", "interval", "timeout", "retries", "start_period"}
    c = _compose()
    assert set(c) <= top
    for s in c["services"].values():
        assert set(s) <= service
        assert "image" in s or "build" in s
        assert set(s.get("healthcheck", {})) <= health
    dockerfile = (ROOT / "Dockerfile").read_text()
    for folder in ("server", "web", "migrations", "study_protocols"):
        assert f"COPY {folder}" in dockerfile
