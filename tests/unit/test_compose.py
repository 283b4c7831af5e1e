"""docker-compose.yml cannot be started here (no Docker engine): check it by other means."""

from __future__ import annotations

from pathlib import Path

import yaml
from sqlalchemy import make_url

from server.bench import nginx

ROOT = Path(__file__).resolve().parents[2]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_services_ports_and_environment() -> None:
    c = _compose()
    assert set(c["services"]) == {"db", "migrate", "app", "proxy"}
    db, mig, app = (c["services"][k] for k in ("db", "migrate", "app"))
    assert db["image"].startswith("postgres:")
    assert {"POSTGRES_USER", "POSTGRES_DB", "POSTGRES_PASSWORD"} <= set(db["environment"])
    for svc in (mig, app):
        url = make_url(
            svc["environment"]["DATABASE_URL"].replace("${POSTGRES_PASSWORD:-psnlab}", "pw")
        )
        assert url.get_backend_name() == "postgresql" and url.host == "db"
        assert url.username == db["environment"]["POSTGRES_USER"]
        assert url.database == db["environment"]["POSTGRES_DB"]
    # Migrations and the demo run once; app hosts start after, and scale (no fixed port).
    assert mig["command"] == ["psnlab", "db", "upgrade", "--demo"]
    assert mig["depends_on"]["db"]["condition"] == "service_healthy"
    assert app["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert app["command"][:2] == ["psnlab", "serve"] and "--demo" not in app["command"]
    assert "ports" not in app and "container_name" not in app
    assert app["expose"] == ["8000"] and "--port" in app["command"]
    assert app["command"][app["command"].index("--port") + 1] == "8000"
    assert "pgdata" in c["volumes"]


def test_proxy_runs_the_shipped_nginx_configuration(tmp_path: Path) -> None:
    """The proxy mounts the template where the nginx image fills it in, and its upstreams
    where the template includes them; rendered with the compose file's values (the `app`
    name only resolves inside compose: a loopback address stands in), `nginx -t` passes."""
    proxy = _compose()["services"]["proxy"]
    assert proxy["image"].startswith("nginx:")
    mounts = dict(v.removesuffix(":ro").split(":", 1) for v in proxy["volumes"])
    env = proxy["environment"]
    assert (
        mounts["./deploy/nginx/psnlab.conf.template"] == "/etc/nginx/templates/psnlab.conf.template"
    )
    assert mounts["./deploy/nginx/upstreams.compose.conf"] == env["PSNLAB_UPSTREAMS"]
    for local in mounts:
        assert (ROOT / local).is_file()
    upstreams = (ROOT / "deploy/nginx/upstreams.compose.conf").read_text()
    assert "server app:8000 " in upstreams  # the app service's port, every replica
    host_port, container_port = proxy["ports"][0].removeprefix("127.0.0.1:").split(":")
    assert host_port == "8000" and container_port == env["PSNLAB_LISTEN"]
    conf = nginx.render(env["PSNLAB_LISTEN"], tmp_path / "upstreams.conf")
    assert "${" not in conf
    ngx = nginx.Nginx(["127.0.0.1:9"])
    try:
        (ngx.root / "psnlab.conf").write_text(
            conf.replace(f"listen {env['PSNLAB_LISTEN']};", f"listen 127.0.0.1:{ngx.port};")
        )
        (tmp_path / "upstreams.conf").write_text(upstreams.replace("app:8000", "127.0.0.1:8000"))
        assert "successful" in ngx.check()
    finally:
        ngx.stop()


def test_against_the_compose_schema_subset() -> None:
    """Every key is one the Compose specification defines for its level."""
    top = {"name", "services", "volumes", "networks", "configs", "secrets", "version"}
    service = {
        "image",
        "build",
        "command",
        "environment",
        "volumes",
        "ports",
        "depends_on",
        "healthcheck",
        "restart",
        "networks",
        "entrypoint",
        "env_file",
        "expose",
    }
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
