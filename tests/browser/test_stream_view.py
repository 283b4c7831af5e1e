"""The streamed 3D view in Debian's chromium: our test page embeds the proxied viser view of a
racing scene whose car is driven by the real simulation, as the participant page will.

Screenshots go to tests/artifacts/ (look at them)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.responses import FileResponse, HTMLResponse, Response
from fastapi.staticfiles import StaticFiles
from PIL import Image
from playwright.sync_api import Browser, BrowserContext, Page

from server.control.pure_pursuit import pure_pursuit_steer
from server.sim import Simulation, make_task
from server.stream.proxy import INJECT_JS, make_view_router
from server.stream.replay import Replay
from server.stream.scene import ParticipantScene
from server.stream.viser_host import ViserHost
from server.testing.probe import LiveApp

pytestmark = pytest.mark.browser

WEB = Path(__file__).resolve().parents[2] / "web"
CAMERA_KEYS = [
    "ArrowUp",
    "ArrowLeft",
    "ArrowDown",
    "ArrowRight",
    "KeyW",
    "KeyA",
    "KeyS",
    "KeyD",
    "KeyQ",
    "KeyE",
]
# Page sizes the road test's frames cycle through. Whether the grass covered the road depended
# on the canvas size (viser's adaptive resolution changes it during a session), so frames at
# one size could all miss it.
ROAD_SIZES = [(960 - 16 * k, 540 - 9 * k) for k in range(15)]


class Driver:
    """One participant's live loop, reduced to what the view needs: a real simulation stepped
    at 60 Hz, steered along the centreline by pure pursuit at a gentle throttle, each tick
    published to the scene with its seq and a nudge target 25 m ahead. With `cruise` (m/s) the
    throttle and brake hold that speed (the car stays near the centreline; at a fixed throttle
    it speeds up until it leaves the road, about a minute in)."""

    def __init__(self, cruise: float | None = None) -> None:
        self.cruise = cruise
        self.task = make_task("racing")
        self.geometry = self.task.geometry()
        self.host = ViserHost()
        self.scene = ParticipantScene(self.host.server, self.geometry)
        self.ports = {"tok": self.host.port}
        self.lock = threading.Lock()
        self.paused = threading.Event()  # set: the car stands still and nothing is sent
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sim = Simulation(self.task, seed=0)
        info = sim.reset()
        with self.lock:
            self.scene.place(info.state)
        track = self.task.track
        seq, next_t = 0, time.perf_counter()
        while not self._stop.is_set():
            next_t += 1 / 60
            time.sleep(max(0.0, next_t - time.perf_counter()))
            if self.paused.is_set():
                continue
            seq += 1
            i, _ = track.project(info.state[:2])
            ahead = track.centerline[(int(i) + 8) % track.n]
            goal = track.centerline[(int(i) + 13) % track.n]
            info = sim.step(_controls(info.state, ahead, self.cruise))
            with self.lock:
                self.scene.update(info.state, goal=goal, seq=seq, tick=info.tick)

    def restart_viser(self) -> None:
        """The runner's viser server goes away and comes back on another port."""
        with self.lock:
            self.host.stop()
            self.host = ViserHost()
            self.scene = ParticipantScene(self.host.server, self.geometry)
            self.ports["tok"] = self.host.port

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.host.stop()


def _controls(state: np.ndarray, ahead: np.ndarray, cruise: float | None) -> np.ndarray:
    """(steer, throttle, brake): pure pursuit of `ahead`; a fixed throttle, or one holding
    `cruise` m/s."""
    steer = float(np.clip(pure_pursuit_steer(state, ahead), -1.0, 1.0))
    if cruise is None:
        return np.array([steer, 0.35, 0.0])
    error = 0.2 * (cruise - float(state[3]))
    return np.array([steer, float(np.clip(error, 0.0, 1.0)), float(np.clip(-error, 0.0, 1.0))])


@pytest.fixture(scope="module")
def stack() -> Iterator[tuple[Driver, LiveApp]]:
    driver = Driver()
    app = FastAPI()
    app.include_router(make_view_router(lambda token: driver.ports.get(token)))
    app.mount("/static", StaticFiles(directory=WEB / "static"), name="static")

    @app.get("/view-test")
    def view_test() -> FileResponse:
        return FileResponse(WEB / "participant" / "view-test.html")

    @app.get("/worker-test")
    def worker_test() -> HTMLResponse:  # a page with only the script the proxy injects
        return HTMLResponse(
            f"<!doctype html><html><head><script>{INJECT_JS}</script></head><body></body></html>"
        )

    @app.get("/echo-worker.js")
    def echo_worker() -> Response:  # answers each message with a batch, as viser's worker does
        return Response(
            "self.onmessage = (e) => self.postMessage("
            "{type: 'message_batch', messages: [], echo: e.data});",
            media_type="text/javascript",
        )

    with LiveApp(app) as live:
        yield driver, live
    driver.stop()


@pytest.fixture(scope="module")
def context(browser: Browser) -> Iterator[BrowserContext]:
    """A fresh context of the session's chromium (tests/browser/conftest.py)."""
    ctx = browser.new_context(viewport={"width": 960, "height": 540})
    yield ctx
    ctx.close()


def _open_view(context: BrowserContext, live: LiveApp, query: str = "", token: str = "tok") -> Page:
    page = context.new_page()
    page.goto(f"{live.url}/view-test?token={token}{query}")
    page.wait_for_function("window.psnPoses && window.psnPoses.length > 30", timeout=60_000)
    assert page.evaluate("window.psnView.reloads()") == 0  # it connected the first time
    return page


def _still_frames(page: Page, path: Path) -> np.ndarray:
    """A screenshot once the view stopped changing (the driver is paused)."""
    previous = None
    for _ in range(20):
        page.screenshot(path=str(path))
        now = np.asarray(Image.open(path).convert("RGB"), dtype=np.int16)
        if previous is not None and np.array_equal(now, previous):
            return now
        previous = now
        time.sleep(0.3)
    raise AssertionError("the view never came to rest")


def _changed_pixels(a: np.ndarray, b: np.ndarray) -> float:
    return float((np.abs(a - b).max(axis=2) > 8).mean())


def test_view_renders_the_moving_car(
    stack: tuple[Driver, LiveApp], context: BrowserContext, artifacts: Path
) -> None:
    driver, live = stack
    page = _open_view(context, live)
    try:
        first = page.evaluate("window.psnView.latestPose()")
        time.sleep(1.5)
        page.screenshot(path=str(artifacts / "stream_view_racing.png"))
        later = page.evaluate("window.psnView.latestPose()")
        assert later["seq"] > first["seq"]  # tagged poses keep arriving
        assert later["x"] != first["x"]  # ... of a car that moves
        assert later["receivedAt"] > first["receivedAt"]
        # The WebGL canvas drew a scene: sky, grass, road and car colours, not one flat fill.
        pixels = np.asarray(
            Image.open(artifacts / "stream_view_racing.png").convert("RGB"), dtype=np.float64
        )
        assert pixels.std() > 20.0
        quantised = {tuple(p) for p in (pixels[::8, ::8].reshape(-1, 3) // 32).astype(int)}
        assert len(quantised) > 12
        sky, road = pixels[20:60, 400:560], pixels[470:530, 380:580]
        assert sky[..., 2].mean() > sky[..., 0].mean() + 30  # blue above
        assert abs(road[..., 0].mean() - road[..., 2].mean()) < 25  # grey asphalt below
    finally:
        page.close()


def test_keys_stay_with_our_page(
    stack: tuple[Driver, LiveApp], context: BrowserContext, artifacts: Path
) -> None:
    """With the car standing still, holding every viser camera key in our page (after a click
    on the view) leaves the rendered view exactly as it was, and our page gets every key."""
    driver, live = stack
    page = _open_view(context, live)
    driver.paused.set()
    try:
        page.mouse.click(480, 270)  # a click on the view must not hand it the keyboard
        before = _still_frames(page, artifacts / "stream_keys_before.png")
        for key in CAMERA_KEYS:
            page.keyboard.down(key)
            time.sleep(0.2)
            page.keyboard.up(key)
        after = _still_frames(page, artifacts / "stream_keys_after.png")
        # Below our HUD (whose text lists the keys): not one pixel moved.
        assert _changed_pixels(before[100:], after[100:]) == 0.0
        received = page.evaluate("window.psnKeys.down")
        assert [k for k in received if k in CAMERA_KEYS] == CAMERA_KEYS  # our page got them
        assert page.evaluate("document.activeElement.tagName") != "IFRAME"
    finally:
        driver.paused.clear()
        page.close()


def test_same_keys_do_move_a_bare_viser_page(
    stack: tuple[Driver, LiveApp], context: BrowserContext, artifacts: Path
) -> None:
    """The control for the test above: viser's own page, focused, moves its camera on W."""
    driver, _live = stack
    page = context.new_page()
    driver.paused.set()
    try:
        page.goto(f"http://127.0.0.1:{driver.host.port}/")
        page.wait_for_timeout(3000)
        page.mouse.click(480, 270)
        before = _still_frames(page, artifacts / "stream_bare_before.png")
        page.keyboard.down("KeyW")
        time.sleep(0.8)
        page.keyboard.up("KeyW")
        after = _still_frames(page, artifacts / "stream_bare_after.png")
        assert _changed_pixels(before, after) > 0.05
    finally:
        driver.paused.clear()
        page.close()


def test_view_comes_back_after_viser_restarts(
    stack: tuple[Driver, LiveApp], context: BrowserContext, artifacts: Path
) -> None:
    """The runner's viser server is replaced (new port): the unfocused view reconnects through
    the proxy by itself, or at worst our page reloads it; either way new poses flow."""
    driver, live = stack
    page = _open_view(context, live)
    log: list[str] = []
    page.on("console", lambda m: log.append(m.text[:160]))
    try:
        reloads_before = page.evaluate("window.psnView.reloads()")
        driver.restart_viser()
        restarted = time.time()
        page.wait_for_function(  # a pose published by the new server
            f"() => {{ const p = window.psnView.latestPose();"
            f" return p !== null && p.serverT > {restarted}; }}",
            timeout=30_000,
        )
        n = page.evaluate("window.psnPoses.length")
        page.wait_for_function(f"window.psnPoses.length > {n + 30}", timeout=30_000)
        connects = page.evaluate(
            "document.querySelector('iframe').contentWindow.__psnView.connects"
        )
        reloads = page.evaluate("window.psnView.reloads()")
        # Came back on its own (a second connection of the same page), without a reload.
        assert (connects, reloads) == (2, reloads_before), log
        page.screenshot(path=str(artifacts / "stream_view_reconnected.png"))
    finally:
        page.close()


def test_a_stalled_live_view_is_reloaded(
    stack: tuple[Driver, LiveApp], context: BrowserContext
) -> None:
    """Live with no pose yet (a countdown) is no stall; poses that stop while live are."""
    driver, live = stack
    driver.paused.set()
    page = context.new_page()
    try:
        page.goto(f"{live.url}/view-test?token=tok&stallMs=1500")
        page.wait_for_function("window.psnView && window.psnView.isConnected()", timeout=60_000)
        page.evaluate("window.psnView.setLive(true)")
        page.wait_for_timeout(3000)  # live, connected, no tick yet: leave it alone
        assert page.evaluate("window.psnView.reloads()") == 0
        driver.paused.clear()
        page.wait_for_function("window.psnPoses.length > 20", timeout=30_000)
        driver.paused.set()  # the poses stop while the trial is live
        page.wait_for_function("window.psnView.reloads() === 1", timeout=20_000)
        page.evaluate("window.psnView.setLive(false)")
    finally:
        driver.paused.clear()
        page.close()


def test_parking_scene_renders(
    stack: tuple[Driver, LiveApp], context: BrowserContext, artifacts: Path
) -> None:
    """The parking street: parked cars, the spot outline and the nudge target on it."""
    driver, live = stack
    task = make_task("parking")
    host = ViserHost()
    try:
        geometry = task.geometry()
        scene = ParticipantScene(host.server, geometry)
        sim = Simulation(task, seed=0)
        scene.place(sim.reset().state)
        driver.ports["park"] = host.port
        page = context.new_page()
        page.goto(f"{live.url}/view-test?token=park&dpr=0.5")  # half resolution: still a view
        page.wait_for_function("window.psnView && window.psnView.isConnected()", timeout=60_000)
        spot = geometry.target
        for k in range(60):
            info = sim.step(np.array([0.0, 0.3, 0.0]))
            scene.update(info.state, goal=(spot.x, spot.y), seq=k, tick=info.tick)
            time.sleep(1 / 60)
        page.wait_for_function("(window.psnView.latestPose() || {}).seq === 59", timeout=30_000)
        frame = _still_frames(page, artifacts / "stream_view_parking.png")
        assert frame.std() > 20.0
        assert page.evaluate("document.querySelector('iframe').src").endswith("fixedDpr=0.5")
        page.close()
    finally:
        driver.ports.pop("park", None)
        host.stop()


@pytest.mark.parametrize("kind", ["module", "classic"])
def test_the_hooked_worker_gets_its_first_message(
    stack: tuple[Driver, LiveApp], context: BrowserContext, kind: str
) -> None:
    """viser's page posts to its worker the moment it creates it. Our hook loads viser's worker
    script from a small one of its own; a message sent before viser's handler is set would be
    lost, and the view would never connect (it was, about one load in ten). And each batch the
    worker posts carries the worker's receipt time."""
    _driver, live = stack
    page = context.new_page()
    try:
        page.goto(f"{live.url}/worker-test")
        reply = page.evaluate(
            """(kind) => new Promise((resolve) => {
            const w = new Worker("/echo-worker.js", kind === "module" ? {type: "module"} : {});
            w.onmessage = (e) => resolve(e.data);
            w.postMessage("hello");
            setTimeout(() => resolve(null), 5000);
        })""",
            kind,
        )
        assert reply is not None, "the worker's first message was lost"
        assert reply["echo"] == "hello"
        assert reply["psnAt"] > page.evaluate("performance.timeOrigin")  # stamped in the worker
    finally:
        page.close()


def _road_share(frame: np.ndarray) -> float:
    """The share of asphalt pixels (dark grey; grass is green, kerbs red and white) in the
    patch just below the car: x 430..530, y 445..535 of a 960 x 540 frame (the car's box is
    410..550, 295..430), scaled to the frame's size."""
    h, w = frame.shape[:2]
    patch = frame[int(445 * h / 540) : int(535 * h / 540), int(430 * w / 960) : int(530 * w / 960)]
    patch = patch.astype(np.int16)
    grey = (patch.max(axis=2) - patch.min(axis=2) < 20) & (patch.max(axis=2) < 110)
    return float(grey.mean())


def _frames_without_road(
    page: Page, artifacts: Path, name: str, count: int = 30
) -> list[tuple[int, float]]:
    """`count` consecutive screenshots, each at the next of ROAD_SIZES: (index, road share) of
    those without road below the car. Kept in artifacts: the first and every one without road."""
    for old in artifacts.glob(f"{name}_*.png"):
        old.unlink()
    missing = []
    for i in range(count):
        w, h = ROAD_SIZES[i % len(ROAD_SIZES)]
        page.set_viewport_size({"width": w, "height": h})
        page.wait_for_timeout(250)  # a frame drawn at the new size
        path = artifacts / f"{name}_{i:02d}.png"
        page.screenshot(path=str(path))
        share = _road_share(np.asarray(Image.open(path).convert("RGB")))
        if share < 0.8:
            missing.append((i, round(share, 2)))
        elif i > 0:
            path.unlink()
    return missing


def _drive(seconds: float) -> dict[str, np.ndarray]:
    """A logged racing trial: the Driver's pure pursuit at 12 m/s for `seconds`, as replay
    samples."""
    task = make_task("racing")
    sim = Simulation(task, seed=0)
    info = sim.reset()
    rows = [(0.0, *info.state[:3])]
    for k in range(1, int(seconds * 60) + 1):
        i, _ = task.track.project(info.state[:2])
        ahead = task.track.centerline[(int(i) + 8) % task.track.n]
        info = sim.step(_controls(info.state, ahead, cruise=12.0))
        rows.append((k / 60, *info.state[:3]))
    t, x, y, yaw = np.asarray(rows).T
    return {"t": t, "x": x, "y": y, "yaw": yaw}


def test_road_stays_under_the_live_car(
    stack: tuple[Driver, LiveApp], context: BrowserContext, artifacts: Path
) -> None:
    """The road (not the grass under it) shows below the car in every one of 30 consecutive
    frames of a live view, from the moment a freshly opened view has its first poses: a trial
    of its own, the car held at 12 m/s on the centreline."""
    driver, live = stack
    trial = Driver(cruise=12.0)
    driver.ports["road"] = trial.host.port
    try:
        page = _open_view(context, live, token="road")
        missing = _frames_without_road(page, artifacts, "road_live")
        page.close()
        assert missing == [], f"frames without road below the car (index, share): {missing}"
    finally:
        driver.ports.pop("road", None)
        trial.stop()


def test_road_stays_under_the_car_after_a_replay_seek(
    stack: tuple[Driver, LiveApp], context: BrowserContext, artifacts: Path
) -> None:
    """A paused replay, seeked to 0 s and then to 5 s: 30 consecutive frames after each seek
    all show the road below the car."""
    driver, live = stack
    host = ViserHost()
    try:
        scene = ParticipantScene(host.server, make_task("racing").geometry())
        replay = Replay(scene, _drive(8.0))
        driver.ports["replay"] = host.port
        page = context.new_page()
        page.goto(f"{live.url}/view-test?token=replay")
        page.wait_for_function("window.psnView && window.psnView.isConnected()", timeout=60_000)
        missing = {}
        for t in (0.0, 5.0):
            replay.seek(t)
            x = float(replay.pose_at(t)[0][0])
            # The view has the car's new pose. (Not latestPose(): a replay's tag, seq and tick
            # -1, is not re-sent; viser skips a value within 1e-5 of the last one.)
            page.wait_for_function(
                "Math.abs(document.querySelector('iframe').contentWindow.__psnView.pose.x"
                f" - {x}) < 1e-3",
                timeout=30_000,
            )
            missing[t] = _frames_without_road(page, artifacts, f"road_replay_{t:.0f}s")
        page.close()
        assert missing == {0.0: [], 5.0: []}, f"frames without road (index, share): {missing}"
    finally:
        driver.ports.pop("replay", None)
        host.stop()
