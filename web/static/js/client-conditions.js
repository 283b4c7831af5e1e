// Client conditions of each trial, measured in the participant's page and sent at the trial's
// end (server: POST /api/p/{code}/trials/{id}/client, schema ClientReport in
// server/study/client_conditions.py; meanings in server/storage/client_columns.py CLIENT_CODEBOOK).
//
//   PsnConditions.begin(trialId, frameWindow)  // a trial is shown (again, after a reload)
//   .sent(seq, t, c) .pose(seq, receivedAt, source) .phase(phase) .dropped(n) .unsent(n)
//   .report(complete) -> body   .end() -> {trialId, body} | null   .leftover(runningId)
//
// - fps: animation frames of the view's document (same origin: the proxied viser page), whose
//   main thread draws the 3D view, so its frame intervals are the view's; the page's own when
//   the view's document cannot be reached. A histogram of intervals in 1 ms bins (up to 1 s;
//   longer gaps, a hidden tab, are left out), so medians survive a reload by merging.
// - input-to-pose latency: from sending a changed control (seq s, epoch ms on the worker's
//   clock, as the view stamps poses) to receiving the first pose (or, without a view, status)
//   with seq >= s; one measurement at a time, only while driving (a held trial answers no
//   control: that would time the hold, not the machine).
// - what was measured so far lives in sessionStorage (saved every second and as the page
//   leaves), so a reload carries on counting into the same record; a record of a trial that
//   is no longer shown is sent as it is (complete: false) on the next load.
(function () {
  "use strict";
  var KEY = "psn-client-conditions", MAX_MS = 1000, MAX_LAT = 2000;
  var rec = null, win = null, raf = null, lastFrame = null, pending = null, lastControl = null;
  var driving = false, saver = null;

  function now() { return performance.timeOrigin + performance.now(); }
  function fresh(trialId) {
    return { trial_id: trialId, hist: {}, frames: 0, lat: [], latency_source: null,
             fps_source: null, sent: 0, unsent: 0, dropped: 0, focus_losses: 0,
             visibility_losses: 0, page_loads: 1, shown_ms: 0 };
  }
  function load() {
    try { return JSON.parse(sessionStorage.getItem(KEY) || "null"); } catch (e) { return null; }
  }
  function save() {
    if (!rec) return;
    try { sessionStorage.setItem(KEY, JSON.stringify(rec)); } catch (e) { /* full: keep going */ }
  }

  function onFrame(t) {
    if (!rec) return;
    if (lastFrame !== null) {
      var d = t - lastFrame;
      if (d > 0 && d <= MAX_MS) {
        var bin = Math.max(1, Math.round(d));
        rec.hist[bin] = (rec.hist[bin] || 0) + 1; rec.frames += 1; rec.shown_ms += d;
      }
    }
    lastFrame = t;
    raf = win.requestAnimationFrame(onFrame);
  }
  function frames(w) {  // count the animation frames of window `w`
    if (raf !== null && win) { try { win.cancelAnimationFrame(raf); } catch (e) {} }
    lastFrame = null; raf = null;
    try { w.requestAnimationFrame; win = w; } catch (e) { win = window; }  // cross-origin: ours
    if (!win || !win.requestAnimationFrame) win = window;
    rec.fps_source = win === window ? "page" : "view";
    raf = win.requestAnimationFrame(onFrame);
  }

  function begin(trialId, frameWindow) {
    if (!rec || rec.trial_id !== trialId) {
      var stored = load();
      rec = stored && stored.trial_id === trialId ? stored : fresh(trialId);
      if (stored && stored.trial_id === trialId && !rec._loaded) rec.page_loads += 1;
      rec._loaded = true;  // counted once per page: begin() is called on every render
    }
    frames(frameWindow || window);
    if (!saver) saver = setInterval(save, 1000);
  }

  function sent(seq, t, c) {
    if (!rec) return;
    rec.sent += 1;
    var sig = [c.steer.toFixed(2), c.throttle.toFixed(2), c.brake.toFixed(2)].join(" ");
    if (lastControl !== null && sig !== lastControl && driving && pending === null) {
      pending = { seq: seq, t: t };
    }
    lastControl = sig;
  }
  function pose(seq, receivedAt, source) {
    if (!rec || pending === null || seq < pending.seq) return;
    // a view is the better source: once it answered, status messages do not count
    if (source === "status" && rec.latency_source === "pose") return;
    var ms = receivedAt - pending.t;
    pending = null;
    if (!(ms >= 0 && ms < 600000)) return;
    rec.latency_source = source;
    rec.lat.push(Math.round(ms * 10) / 10);
    if (rec.lat.length > MAX_LAT) rec.lat.splice(0, rec.lat.length - MAX_LAT);
  }
  function phase(p) {
    driving = p === "driving";
    if (!driving) pending = null;
  }

  function quantiles() {  // fps median and 5th percentile from the interval histogram
    var bins = Object.keys(rec.hist).map(Number).sort(function (a, b) { return a - b; });
    var n = rec.frames;
    if (!n) return [null, null];
    function interval(q) {  // the q-quantile interval, counted from the short end
      var want = q * (n - 1), seen = 0;
      for (var i = 0; i < bins.length; i++) {
        seen += rec.hist[bins[i]];
        if (seen > want) return bins[i];
      }
      return bins[bins.length - 1];
    }
    // fps = 1000 / interval: its 5th percentile is the 95th percentile of the intervals
    return [Math.round(10000 / interval(0.5)) / 10, Math.round(10000 / interval(0.95)) / 10];
  }
  function q(sorted, p) {
    if (!sorted.length) return null;
    return sorted[Math.min(sorted.length - 1, Math.floor(p * sorted.length))];
  }

  function report(complete) {
    var fps = quantiles(), lat = rec.lat.slice().sort(function (a, b) { return a - b; });
    return {
      complete: !!complete, page_loads: rec.page_loads,
      duration_s: Math.round(rec.shown_ms) / 1000, frames: rec.frames,
      fps_median: fps[0], fps_p5: fps[1], fps_source: rec.frames ? rec.fps_source : null,
      latency_ms_median: q(lat, 0.5), latency_ms_p95: q(lat, 0.95), latency_n: lat.length,
      latency_source: lat.length ? rec.latency_source : null,
      controls_sent: rec.sent, controls_unsent: rec.unsent, controls_dropped: rec.dropped,
      focus_losses: rec.focus_losses, visibility_losses: rec.visibility_losses,
      window_w: Math.round(innerWidth), window_h: Math.round(innerHeight),
      dpr: Math.round((window.devicePixelRatio || 1) * 100) / 100,
      user_agent: navigator.userAgent.slice(0, 512),
    };
  }

  function stop() {
    if (raf !== null && win) { try { win.cancelAnimationFrame(raf); } catch (e) {} }
    raf = null; lastFrame = null; pending = null; driving = false;
  }
  function end(trialId) {  // the trial ended: its record, complete, and forget it
    if (!rec || (trialId !== undefined && rec.trial_id !== trialId)) return null;
    var out = { trialId: rec.trial_id, body: report(true) };
    stop(); rec = null;
    try { sessionStorage.removeItem(KEY); } catch (e) {}
    return out;
  }
  function leftover(runningId) {  // a record of a trial no longer shown (the page left it)
    var stored = rec ? null : load();
    if (!stored || stored.trial_id === runningId) return null;
    rec = stored;
    var out = { trialId: stored.trial_id, body: report(false) };
    rec = null;
    try { sessionStorage.removeItem(KEY); } catch (e) {}
    return out;
  }

  // after the focus has moved: into the view's iframe is not a loss (view.js hands it back)
  addEventListener("blur", function () {
    setTimeout(function () { if (rec && !document.hasFocus()) rec.focus_losses += 1; }, 0);
  });
  document.addEventListener("visibilitychange", function () {
    if (rec && document.visibilityState === "hidden") rec.visibility_losses += 1;
    lastFrame = null;  // the gap while hidden is not a frame
  });
  addEventListener("pagehide", save);

  window.PsnConditions = {
    begin: begin, sent: sent, pose: pose, phase: phase, report: function (c) { return rec && report(c); },
    end: end, leftover: leftover, save: save, stop: stop,
    dropped: function (n) { if (rec) rec.dropped += n; },
    unsent: function (n) { if (rec) rec.unsent += n; },
    get active() { return rec ? rec.trial_id : null; },
  };
})();
