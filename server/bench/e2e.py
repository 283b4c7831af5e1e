"""`psnlab bench e2e`: input-to-pose latency, without and with a renderer, and the server's part.

One server (started with PSNLAB_SERVER_PATH_TIMING=1), one racing study, two participants:

1. A non-rendering client (`server/bench/headless_client.py`) drives the first participant's
   trial over the page's two WebSockets (controls; viser's view protocol through the app's
   proxy) with key presses at random phases of the 60 Hz beat: key event -> the first pose of
   that control's seq or later off its view socket (`headless_client_ms`). No WebGL, so this is
   what the server and the stream take.
2. The server's part of it (`server_path_ms`): the app's control WebSocket stamps each control
   as it arrives and the view proxy stamps the first pose frame reflecting it as written to
   the participant's socket (server/stream/proxy.py, `SERVER_PATH`): socket -> simulation host
   -> next tick -> scene batch -> viser -> proxy. Taken for the presses' controls.
3. A real browser (Debian chromium, headless, Playwright) drives the second participant's trial
   on the participant page, as before: for each key press the time of the key event in the
   page, the first control message the page sent after it (its seq), and the first car pose
   from the viser stream that the server computed after applying a control of that seq or
   later. The pose's receipt is stamped in viser's WebSocket worker as it hands the decoded
   batch to the page (`receivedAt`, server/stream/inject.js; viser's worker may hold a batch
   a few ms to even out the frame rate); it reaches the page's main thread, where it is drawn,
   later (`deliveredAt`), once the renderer is free. All these times are on the browser's clock
   (performance.timeOrigin + now); the server's publication time (`serverT`) is on the same
   machine's clock. `browser_server_path_ms` is the server's part while the browser renders.

The browser runs at nice 10 by default (`--browser-nice`): in a study it is on the participant's
machine, and here its software WebGL would otherwise take the server's two cores. Without
Playwright (a test-only package) the browser part is skipped with one line saying what to
install, and its keys are null."""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from server.bench import headless_client
from server.bench.report import emit
from server.stream.proxy import SERVER_PATH_ENV
from server.testing.harness import CHROMIUM, LiveServer, launch_chromium

PROTOCOL = """name: e2e benchmark
task: racing
conditions: [none]
texts: {consent: c, instructions: i}
phases: [{name: baseline, trials: 1, assistance: none}]
trial: {time_limit_s: 120, countdown_s: 1}
"""
INSTALL_BROWSER = "make venv-test system-deps (Playwright and Debian chromium)"

JS_LATENCIES = """() => {
  const keys = PsnInput.keyLog, sent = window.psn.sent, poses = window.psn.poses;
  const out = [];
  for (const [code, tk] of keys) {
    const s = sent.find((m) => m[1] >= tk);
    if (!s) continue;
    const p = poses.find((q) => q.seq >= s[0]);
    if (!p) continue;
    out.push([tk, s[1] - tk, p.receivedAt - tk, p.serverT * 1000 - s[1],
              p.deliveredAt - tk, s[0]]);
  }
  return out;
}"""


def _stats(name: str, client: str, a: np.ndarray) -> dict[str, Any]:
    ok = len(a) > 0
    return {
        "measure": name,
        "client": client,
        "n": len(a),
        "p50_ms": round(float(np.percentile(a, 50)), 2) if ok else None,
        "p95_ms": round(float(np.percentile(a, 95)), 2) if ok else None,
        "max_ms": round(float(a.max()), 2) if ok else None,
    }


def _pct(a: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(a, q)), 2) if len(a) else None


def _server_path(samples: list[tuple[int, int, int]], seqs: list[int] | None) -> np.ndarray:
    """ms from the control's arrival to its pose written, for `seqs` (None: every control)."""
    by_seq = {s: (w - r) / 1e6 for s, r, w in samples}
    if seqs is None:
        return np.array(list(by_seq.values()))
    return np.array([by_seq[s] for s in seqs if s in by_seq])


def _view_url(base: str, code: str) -> str:
    r = httpx.get(f"{base}/api/p/{code}", timeout=30)
    r.raise_for_status()
    return str(r.json()["view_url"])


def _wait_until(page: Any, expression: str, timeout_s: float) -> None:
    """Poll `expression` with page.evaluate (which runs through DevTools): Playwright's own
    wait_for_function evaluates a string with `eval`, which the page's CSP refuses."""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise TimeoutError(f"not true within {timeout_s:.0f} s: {expression}")
        time.sleep(0.1)


def _browser(
    server: LiveServer, code: str, presses: int, dpr: float | None, browser_nice: int
) -> np.ndarray | None:
    """The rendering browser's presses (rows of JS_LATENCIES), or None without Playwright."""
    try:
        from playwright.sync_api import sync_playwright
    except ModuleNotFoundError:
        print(
            "psnlab bench e2e: browser part skipped: it needs playwright, a test-only package; "
            f"install it with: {INSTALL_BROWSER}",
            file=sys.stderr,
        )
        return None
    if not Path(CHROMIUM).exists():
        print(
            f"psnlab bench e2e: browser part skipped: no {CHROMIUM}; install it with: "
            f"{INSTALL_BROWSER}",
            file=sys.stderr,
        )
        return None
    c = httpx.Client(base_url=server.base, timeout=30)
    for step, payload in (("consent", {"agree": True}), ("instructions", {}), ("controls", {})):
        c.post(f"/api/p/{code}/steps/{step}", json={"payload": payload})
    with sync_playwright() as pw:
        browser = launch_chromium(pw, nice=browser_nice)
        page = browser.new_page(viewport={"width": 640, "height": 400})
        page.goto(f"{server.base}/p/{code}" + (f"?dpr={dpr}" if dpr else ""))
        page.locator("#trial-start").click()
        _wait_until(
            page,
            "window.psn.status && window.psn.status.phase === 'driving' && "
            "window.psn.poses.length > 10",
            60.0,
        )
        page.keyboard.down("ArrowUp")
        keys = ["ArrowLeft", "ArrowRight"]
        for k in range(presses):
            page.keyboard.down(keys[k % 2])
            time.sleep(0.12)
            page.keyboard.up(keys[k % 2])
            time.sleep(0.08)
        time.sleep(0.5)
        lat = np.array(page.evaluate(JS_LATENCIES))
        browser.close()
    return lat[1:]  # the throttle press came before the first steering press


def main(
    json_out: bool = False,
    presses: int = 80,
    dpr: float | None = None,
    browser_nice: int = 10,
    headless_presses: int = 200,
) -> dict:
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        proto = Path(tmp) / "e2e.yaml"
        proto.write_text(PROTOCOL)
        server = LiveServer(
            f"sqlite:///{Path(tmp) / 'e2e.sqlite'}",
            Path(tmp) / "server.log",
            {SERVER_PATH_ENV: "1"},
        )
        headless_code, browser_code = server.create_study(str(proto), 2)[:2]
        server.start()
        try:
            client = headless_client.run(server.base, headless_code, headless_presses)
            headless_samples = headless_client.server_path_samples(server.base, client.view_url)
            lat = _browser(server, browser_code, presses, dpr, browser_nice)
            browser_samples = (
                headless_client.server_path_samples(
                    server.base, _view_url(server.base, browser_code)
                )
                if lat is not None
                else []
            )
        finally:
            server.stop()

    # the non-rendering client: its steering presses (the throttle came first)
    steering = [p for p in client.presses if p.down and p.key in ("left", "right")]
    posed = [p for p in steering if p.pose is not None]
    h_pose = np.array([(p.pose.received_ns - p.at_ns) / 1e6 for p in posed if p.pose])
    h_publish = np.array([(p.pose.server_t - p.at_wall) * 1000 for p in posed if p.pose])
    h_server = _server_path(headless_samples, [p.seq for p in steering])
    rows = [
        _stats("key -> pose received", "headless", h_pose),
        _stats("key -> pose published", "headless", h_publish),
        _stats("pose published -> received", "headless", h_pose - h_publish),
        _stats("server path: control in -> pose written", "headless", h_server),
        _stats("server path, every control", "headless", _server_path(headless_samples, None)),
    ]
    summary: dict[str, Any] = {
        "headless_presses": len(steering),
        "headless_client_ms_p50": _pct(h_pose, 50),
        "headless_client_ms_p95": _pct(h_pose, 95),
        "server_path_ms_p50": _pct(h_server, 50),
        "server_path_ms_p95": _pct(h_server, 95),
        "server_path_n": len(h_server),
    }

    # the rendering browser
    summary.update(
        dict.fromkeys(
            (
                "inputs",
                "input_to_pose_ms_p50",
                "input_to_pose_ms_p95",
                "input_to_send_ms_p50",
                "input_to_page_ms_p50",
                "input_to_page_ms_p95",
                "browser_server_path_ms_p50",
                "browser_server_path_ms_p95",
            )
        )
    )
    if lat is not None and len(lat):
        to_send, to_pose = lat[:, 1], lat[:, 2]
        # where the time goes: sent -> the server published the pose (socket, tick, scene
        # update), then published -> received in the view's page (viser's stream, its worker)
        to_publish = lat[:, 3]
        to_receive = to_pose - to_send - to_publish
        to_page = lat[:, 4]
        b_server = _server_path(browser_samples, [int(s) for s in lat[:, 5]])
        rows += [
            _stats("key -> control sent", "browser", to_send),
            _stats("control sent -> pose published", "browser", to_publish),
            _stats("pose published -> received", "browser", to_receive),
            _stats("key -> pose received", "browser", to_pose),
            _stats("key -> pose on the page's main thread", "browser", to_page),
            _stats("server path: control in -> pose written", "browser", b_server),
        ]
        summary.update(
            {
                "inputs": len(to_pose),
                "input_to_pose_ms_p50": _pct(to_pose, 50),
                "input_to_pose_ms_p95": _pct(to_pose, 95),
                "input_to_send_ms_p50": _pct(to_send, 50),
                "input_to_page_ms_p50": _pct(to_page, 50),
                "input_to_page_ms_p95": _pct(to_page, 95),
                "browser_server_path_ms_p50": _pct(b_server, 50),
                "browser_server_path_ms_p95": _pct(b_server, 95),
            }
        )
    summary.update(
        {
            "browser": lat is not None,
            "browser_nice": browser_nice,
            "dpr": dpr,
            "load_avg_1min": round(load, 2),
        }
    )
    return emit("e2e", rows, summary, json_out)
