// The replay page: a viser replay of a finished trial (server/stream/replay.py) with play,
// pause, scrub and speed, and the PSN decision in effect at the shown time.
(function () {
  "use strict";
  var A = window.Admin;
  var root = document.getElementById("replay"), tid = root.dataset.trialId;
  var token = null, scrubbing = false, statusEl = document.getElementById("replay-status");
  var scrub = document.getElementById("rp-scrub"), out = document.getElementById("rp-time");
  var decisionEl = document.getElementById("rp-decision"), decisionKey = null;

  function show(s) {
    scrub.max = s.duration.toFixed(2);
    if (!scrubbing) scrub.value = s.t.toFixed(2);
    out.textContent = s.t.toFixed(1) + " / " + s.duration.toFixed(1) + " s";
    statusEl.textContent = (s.playing ? "Playing" : "Paused") + " at " + s.speed + "×" +
      (s.expert_index !== null ? " · expert trajectory " + (s.expert_index + 1) + " (nearest by DTW)" : "");
    statusEl.dataset.playing = s.playing ? "1" : "0";
    var key = s.decision ? s.decision.tick : null;  // the PSN decision in effect at s.t
    if (key !== decisionKey) {
      decisionKey = key;
      decisionEl.hidden = !s.decision;
      decisionEl.innerHTML = A.beamTable(s.decision);
    }
  }
  function cmd(action, value) {
    if (!token) return Promise.resolve();
    return A.call("POST", "/api/admin/replays/" + token, { action: action, value: value }).then(show, function (e) {
      A.toast(e.message, true);
    });
  }
  function poll() {
    if (!token) return;
    A.call("GET", "/api/admin/replays/" + token).then(show).catch(function () {}).then(function () { setTimeout(poll, 250); });
  }
  A.call("POST", "/api/admin/trials/" + tid + "/replay?route=" + encodeURIComponent(root.dataset.route || "")).then(function (s) {
    token = s.token;
    PsnView.mount(document.getElementById("view"), s.url, {});
    show(s);
    poll();
  }, function (e) { statusEl.textContent = "The replay could not start: " + e.message; });

  document.getElementById("rp-play").addEventListener("click", function () { cmd("play"); });
  document.getElementById("rp-pause").addEventListener("click", function () { cmd("pause"); });
  scrub.addEventListener("input", function () { scrubbing = true; out.textContent = (+scrub.value).toFixed(1) + " s"; });
  scrub.addEventListener("change", function () { scrubbing = false; cmd("seek", +scrub.value); });
  document.getElementById("rp-speed").addEventListener("change", function (ev) { cmd("speed", +ev.target.value); });
  window.addEventListener("pagehide", function () {
    if (token) fetch("/api/admin/replays/" + token, { method: "POST", keepalive: true,
      headers: { "Content-Type": "application/json", "X-CSRF-Token": document.querySelector('meta[name="csrf-token"]').content },
      body: JSON.stringify({ action: "close" }) });
  });
})();
