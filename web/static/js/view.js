// The live 3D view (viser, proxied through our origin at /view/{token}/) inside our page.
//
//   const view = PsnView.mount(document.getElementById("view"), "/view/TOKEN/", {
//     onPose: (pose) => {...},      // every tagged pose: {x, y, yaw, seq, tick, serverT, receivedAt}
//     onStatus: (s) => {...},       // {connected: bool, reloads: n}
//     dpr: 0.5,                     // optional: fixed render resolution (slow machines, tests)
//   });
//   view.latestPose();  view.setLive(true);  view.reload();  view.destroy();
//
// Our page keeps the keyboard: the iframe can never take focus or pointer input (tabindex -1,
// pointer-events none), and the script the proxy injects into viser's page stops every key
// event there and re-dispatches it on this document. viser reconnects by itself (the injected
// script makes it believe it has focus); if it still does not come back, or the page never
// connected, or (while `live`) poses stop arriving for `stallMs`, the iframe is reloaded.
// `receivedAt` is performance.timeOrigin + performance.now() (epoch ms) in the view's document,
// on the same clock as `PsnView.now()` here; `serverT` is the server's time.time() (epoch s)
// when it published the pose; `seq` the newest control the server had applied. Input-to-pose
// latency = receivedAt of the first pose with seq >= s, minus PsnView.now() when control s was
// sent. The pose is drawn on the view's next animation frame after receipt (<= 1 frame later).
(function () {
  "use strict";

  function now() { return performance.timeOrigin + performance.now(); }

  function mount(container, src, options) {
    var opts = Object.assign({ reconnectMs: 8000, loadTimeoutMs: 15000, stallMs: 5000, dpr: null },
                             options || {});
    // `dpr`: render at a fixed device-pixel ratio (viser's `fixedDpr`), e.g. 0.5 for a slow
    // machine or a software-rendering (headless) browser: a quarter of the pixels to shade.
    if (opts.dpr) src += (src.indexOf("?") < 0 ? "?" : "&") + "fixedDpr=" + Number(opts.dpr);
    var iframe = document.createElement("iframe");
    iframe.className = "psn-view";
    iframe.title = "3D view";
    iframe.setAttribute("tabindex", "-1");
    iframe.setAttribute("aria-hidden", "true");
    iframe.setAttribute("allow", "");
    iframe.style.cssText = "border:0;width:100%;height:100%;display:block;pointer-events:none;";
    var state = { latest: null, connected: false, live: false, liveTick: null, flowing: false,
                  reloads: 0, loadedAt: now(), lostAt: null, destroyed: false };

    function status() {
      if (opts.onStatus) opts.onStatus({ connected: state.connected, reloads: state.reloads });
    }
    iframe.addEventListener("psn-pose", function (ev) {
      state.latest = ev.detail;
      // Poses are flowing once, while live, the tick has moved on (a replayed last pose or a
      // held pose during a countdown do not count).
      if (state.live && !state.flowing) {
        if (state.liveTick === null) state.liveTick = ev.detail.tick;
        else if (ev.detail.tick !== state.liveTick) state.flowing = true;
      }
      if (opts.onPose) opts.onPose(ev.detail);
    });
    iframe.addEventListener("psn-view-status", function (ev) {
      state.connected = !!ev.detail.connected;
      state.lostAt = state.connected ? null : now();
      status();
    });
    // Our page keeps focus even if something hands it to the view.
    iframe.addEventListener("focus", function () { iframe.blur(); window.focus(); });

    function reload() {
      if (state.destroyed) return;
      state.reloads += 1;
      state.connected = false;
      state.latest = null;
      state.liveTick = null;
      state.flowing = false;
      state.loadedAt = now();
      state.lostAt = null;
      iframe.src = src;  // a fresh page: a fresh socket and a full scene replay
      status();
    }

    var timer = setInterval(function () {
      if (state.destroyed || document.hidden) return;
      var t = now();
      // Back off: a slow machine must not be caught reloading a page it cannot load in time.
      var backoff = Math.pow(2, Math.min(state.reloads, 3));
      var neverConnected = !state.connected && state.lostAt === null &&
        t - state.loadedAt > opts.loadTimeoutMs * backoff;
      var lost = !state.connected && state.lostAt !== null &&
        t - state.lostAt > opts.reconnectMs * backoff;
      // Stalled: live, connected, poses were flowing since we went live, and then stopped.
      var stalled = state.live && state.connected && state.flowing &&
        t - state.latest.receivedAt > opts.stallMs * backoff;
      if (neverConnected || lost || stalled) reload();
    }, 500);

    iframe.src = src;
    container.appendChild(iframe);

    return {
      iframe: iframe,
      latestPose: function () { return state.latest; },
      isConnected: function () { return state.connected; },
      reloads: function () { return state.reloads; },
      // Tell the view whether the server is ticking (a trial is running): only then can it
      // notice a view that stopped receiving poses.
      setLive: function (live) {
        if (!!live !== state.live) { state.liveTick = null; state.flowing = false; }
        state.live = !!live;
      },
      reload: reload,
      destroy: function () {
        state.destroyed = true;
        clearInterval(timer);
        iframe.remove();
      },
    };
  }

  window.PsnView = { mount: mount, now: now };
})();
