"""A real `psnlab serve` process on 127.0.0.1, for benchmarks and the end-to-end tests."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from server.testing.tempserver import free_port

ROOT = Path(__file__).resolve().parents[2]  # the checkout: protocols, migrations


def bot_study(url: str, protocol: Path, n: int, name: str) -> list[str]:
    """Migrate `url`, create a study from `protocol` and `n` participants marked as bots (only
    they may run faster than real time); their link codes."""
    from server.storage import db, repo
    from server.study import estimators
    from server.study.protocol import load_protocol

    model, text = load_protocol(protocol)
    db.upgrade(url)
    with db.session_scope(url) as s:
        study = estimators.create_study(s, model, text, name=name, seed=0, actor="bench")
        return [p.code for p in repo.create_participants(s, study, n, is_bot=True, actor="bench")]


def run_psnlab(
    *args: str, env: dict[str, str], timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    """`psnlab ARGS` in a child process from the checkout, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "server.cli", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def psnlab(*args: str, env: dict[str, str]) -> str:
    """`psnlab ARGS`'s standard output; its standard error raised if it fails."""
    res = run_psnlab(*args, env=env)
    if res.returncode != 0:
        raise RuntimeError(res.stderr)
    return res.stdout


class LiveServer:
    def __init__(self, db_url: str, log_path: Path, extra_env: dict[str, str] | None = None):
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "DATABASE_URL": db_url,
            "PSNLAB_PORT": str(self.port),
            "PSNLAB_LOG_JSON": "true",
            **(extra_env or {}),
        }
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None

    def create_study(self, protocol: str, links: int) -> list[str]:
        out = psnlab("study", "create", "--protocol", protocol, "--links", str(links), env=self.env)
        return re.findall(r"/p/([A-Za-z0-9_-]+)", out)

    def start(self) -> LiveServer:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server.cli",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
            ],
            cwd=ROOT,
            env=self.env,
            stdout=open(self.log_path, "ab"),
            stderr=subprocess.STDOUT,
        )
        # generous: on a loaded 2-core machine the app's imports alone have taken over a minute
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.base + "/health", timeout=5).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError("server exited: " + self.log_path.read_text()[-3000:])
            time.sleep(0.2)
        raise RuntimeError("server did not become healthy: " + self.log_path.read_text()[-3000:])

    def kill(self) -> None:
        """kill -9: no shutdown handlers run."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()


# Debian chromium, headless with WebGL (swiftshader), no network chatter; Playwright gives each
# launch a fresh profile. Never `playwright install`: /usr/bin/chromium is the browser.
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def launch_chromium(playwright, nice: int = 0):  # playwright types
    """`nice` > 0 runs the browser at a lower CPU priority than the server: in a study they are
    on different machines, and here software WebGL would otherwise take the server's cores."""
    exe = CHROMIUM
    if nice:
        wrapper = Path(tempfile.mkdtemp(prefix="psnlab-chromium-")) / "chromium"
        wrapper.write_text(f'#!/bin/sh\nexec nice -n {int(nice)} {CHROMIUM} "$@"\n')
        wrapper.chmod(0o755)
        exe = str(wrapper)
    return playwright.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
