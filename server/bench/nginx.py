"""Debian's nginx with the shipped configuration (deploy/nginx/psnlab.conf.template) in front
of app hosts on loopback ports, as an unprivileged process of its own prefix directory: for
`psnlab bench cluster` and the several-hosts tests."""

from __future__ import annotations

import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from string import Template

import httpx

from server.testing.tempserver import free_port

ROOT = Path(__file__).resolve().parents[2]
TEMPLATE = ROOT / "deploy" / "nginx" / "psnlab.conf.template"

# The http context's paths, all under the prefix, so nothing of /etc or /var is touched.
MAIN = """worker_processes 1;
pid {root}/nginx.pid;
error_log {root}/error.log warn;
events {{ worker_connections 4096; }}
http {{
    access_log off;
    client_body_temp_path {root}/body;
    proxy_temp_path {root}/proxy;
    fastcgi_temp_path {root}/fastcgi;
    uwsgi_temp_path {root}/uwsgi;
    scgi_temp_path {root}/scgi;
    include {root}/psnlab.conf;
}}
"""


def nginx_binary() -> str:
    path = shutil.which("nginx") or "/usr/sbin/nginx"
    if not Path(path).exists():
        raise RuntimeError(
            "nginx is not installed: sudo apt-get install -y nginx "
            "(scripts/system-deps.sh does it as root)"
        )
    return path


def version() -> str:
    """'nginx/1.22.1' (nginx prints it on stderr)."""
    out = subprocess.run([nginx_binary(), "-v"], capture_output=True, text=True, timeout=10)
    return (out.stderr or out.stdout).strip().split(": ", 1)[-1]


def render(listen: str, upstreams: Path) -> str:
    """The shipped template with its two names filled in, as envsubst would."""
    return Template(TEMPLATE.read_text()).safe_substitute(
        PSNLAB_LISTEN=listen, PSNLAB_UPSTREAMS=str(upstreams)
    )


class Nginx:
    """nginx on 127.0.0.1:`port` routing to the app hosts at `backends` (host:port)."""

    def __init__(self, backends: list[str], port: int | None = None) -> None:
        self.port = port or free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.root = Path(tempfile.mkdtemp(prefix="psnlab-nginx-"))
        (self.root / "upstreams.conf").write_text(
            "".join(f"server {b} max_fails=1 fail_timeout=5s;\n" for b in backends)
        )
        (self.root / "psnlab.conf").write_text(
            render(f"127.0.0.1:{self.port}", self.root / "upstreams.conf")
        )
        (self.root / "nginx.conf").write_text(MAIN.format(root=self.root))
        self.proc: subprocess.Popen[bytes] | None = None

    def _args(self, *extra: str) -> list[str]:
        return [nginx_binary(), "-p", str(self.root), "-c", str(self.root / "nginx.conf"), *extra]

    def check(self) -> str:
        """`nginx -t` of the rendered configuration: its output (raises if invalid)."""
        res = subprocess.run(self._args("-t"), capture_output=True, text=True, timeout=20)
        if res.returncode != 0:
            raise RuntimeError(res.stderr)
        return res.stderr

    def start(self) -> Nginx:
        self.check()
        self.proc = subprocess.Popen(
            self._args("-g", "daemon off;"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                assert self.proc.stderr is not None  # stderr=PIPE
                raise RuntimeError("nginx exited: " + (self.proc.stderr.read() or b"").decode())
            try:
                httpx.get(self.base + "/", timeout=1)  # any answer: it listens
                return self
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("nginx did not start listening")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # fast: open sockets would hold a graceful stop
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> Nginx:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
