"""`psnlab bench e2e`: input-to-pose latency in a real browser.

Debian chromium (headless, Playwright) drives a racing trial on the participant page of a
running server with key presses. For each key press we take the time of the key event in the
page, the first control message the page sent after it (its seq), and the first car pose from
the viser stream that the server computed after applying a control of that seq or later (poses
are tagged with the seq of the control in effect). The pose's receipt is stamped in viser's
WebSocket worker as it decodes the message (`receivedAt`, server/stream/inject.js); it reaches
the page's main thread, where it is drawn, later (`deliveredAt`), once the renderer is free. All
times are on the browser's clock (performance.timeOrigin + now), so no clock sync is needed; the
server's publication time (`serverT`) is on the same machine's clock.

The browser runs at nice 10 by default (`--browser-nice`): in a study it is on the participant's
machine, and here its software WebGL would otherwise take the server's two cores."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from server.bench.harness import LiveServer, launch_chromium
from server.bench.report import emit

PROTOCOL = """name: e2e benchmark
task: racing
conditions: [none]
texts: {consent: c, instructions: i}
phases: [{name: baseline, trials: 1, assistance: none}]
trial: {time_limit_s: 120, countdown_s: 1}
"""

JS_LATENCIES = """() => {
  const keys = PsnInput.keyLog, sent = window.psn.sent, poses = window.psn.poses;
  const out = [];
  for (const [code, tk] of keys) {
    const s = sent.find((m) => m[1] >= tk);
    if (!s) continue;
    const p = poses.find((q) => q.seq >= s[0]);
    if (!p) continue;
    out.push([tk, s[1] - tk, p.receivedAt - tk, p.serverT * 1000 - s[1],
              p.deliveredAt - tk]);
  }
  return out;
}"""


def main(
    json_out: bool = False, presses: int = 80, dpr: float | None = None, browser_nice: int = 10
) -> dict:
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        proto = Path(tmp) / "e2e.yaml"
        proto.write_text(PROTOCOL)
        server = LiveServer(f"sqlite:///{Path(tmp) / 'e2e.sqlite'}", Path(tmp) / "server.log")
        code = server.create_study(str(proto), 1)[0]
        server.start()
        try:
            c = httpx.Client(base_url=server.base, timeout=30)
            for step, payload in (
                ("consent", {"agree": True}),
                ("instructions", {}),
                ("controls", {}),
            ):
                c.post(f"/api/p/{code}/steps/{step}", json={"payload": payload})
            with sync_playwright() as pw:
                browser = launch_chromium(pw, nice=browser_nice)
                page = browser.new_page(viewport={"width": 640, "height": 400})
                page.goto(f"{server.base}/p/{code}" + (f"?dpr={dpr}" if dpr else ""))
                page.locator("#trial-start").click()
                page.wait_for_function(
                    "window.psn.status && window.psn.status.phase === 'driving' && "
                    "window.psn.poses.length > 10",
                    timeout=60000,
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
        finally:
            server.stop()
    lat = lat[1:]  # the throttle press came before the first steering press
    to_send, to_pose = lat[:, 1], lat[:, 2]
    # where the time goes: sent -> the server published the pose (socket, tick, scene update),
    # then published -> received in the view's page (viser's stream, the page's main thread)
    to_publish = lat[:, 3]
    to_receive = to_pose - to_send - to_publish
    to_page = lat[:, 4]
    rows = [
        {
            "measure": name,
            "n": len(a),
            "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2),
            "max_ms": round(float(a.max()), 2),
        }
        for name, a in (
            ("key -> control sent", to_send),
            ("control sent -> pose published", to_publish),
            ("pose published -> received", to_receive),
            ("key -> pose received", to_pose),
            ("key -> pose on the page's main thread", to_page),
        )
    ]
    summary = {
        "inputs": len(to_pose),
        "input_to_pose_ms_p50": round(float(np.percentile(to_pose, 50)), 2),
        "input_to_pose_ms_p95": round(float(np.percentile(to_pose, 95)), 2),
        "input_to_send_ms_p50": round(float(np.percentile(to_send, 50)), 2),
        "input_to_page_ms_p50": round(float(np.percentile(to_page, 50)), 2),
        "input_to_page_ms_p95": round(float(np.percentile(to_page, 95)), 2),
        "browser_nice": browser_nice,
        "dpr": dpr,
    }
    return emit("e2e", rows, summary, json_out)
