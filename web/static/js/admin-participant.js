// The participant page: details and trials, the live monitor (the participant's own 3D view
// through PsnView, and traces of raw input, applied control, alpha and phi_zpd polled from the
// running trial, with its latest PSN decision), and the interventions.
(function () {
  "use strict";
  var A = window.Admin;
  var root = document.getElementById("participant");
  var pid = root.dataset.pid, sid = root.dataset.studyId;
  // Every call about this participant carries their routing key: behind a proxy with several
  // app hosts it reaches the host running their trial (deploy/nginx/, docs/scaling.md).
  var route = "?route=" + encodeURIComponent(root.dataset.route || "");
  var detail = null, view = null, viewUrl = null;
  var canRun = Admin.role === "admin" || Admin.role === "experimenter";

  // The recruitment panel's identifiers (staff only) and when the participant withdrew.
  function panelHtml(p) {
    if (!p) return "";
    var ids = Object.keys(p.params || {}).sort().map(function (k) {
      return A.esc(k) + " <code>" + A.esc(p.params[k]) + "</code>";
    }).join(", ");
    return '<br><span id="p-panel">' + (p.name ? "Panel <strong>" + A.esc(p.name) + "</strong>" +
      (ids ? ": " + ids : "") : "No panel") + (p.withdrawn_at ? " · withdrew " +
      A.esc(new Date(p.withdrawn_at).toLocaleString()) : "") + "</span>";
  }

  function renderDetail(d) {
    detail = d;
    var live = d.live.running ? (d.live.paused ? "trial paused" : "trial running") : "no trial running";
    document.getElementById("summary").innerHTML =
      "Status <strong id=\"p-status\">" + A.esc(d.status) + "</strong> · condition <strong id=\"p-condition\">" +
      A.esc(d.condition) + "</strong> · step <strong id=\"p-step\">" + A.esc(d.step) + "</strong> (" +
      Math.min(d.step_index + 1, d.n_steps) + "/" + d.n_steps + ") · <span id=\"p-live\">" + live + "</span>" +
      (d.excluded ? " · <strong class=\"error\">excluded</strong>: " + A.esc(d.exclusion_reason) : "") +
      " · last seen " + A.esc(A.lastSeen(d)) +
      ((d.live.host || d.host) ? " · host <span id=\"p-host\">" + A.esc(d.live.host || d.host) + "</span>" : "") +
      panelHtml(d.panel) + systemCheck(d.system_check);
    var sel = document.getElementById("condition");
    if (sel) { sel.value = d.condition; document.getElementById("btn-condition").disabled = !d.can_change_condition; }
    var tb = document.querySelector("#trials tbody");
    tb.innerHTML = d.trials.length ? d.trials.map(function (t) {
      var acts = "";
      if (t.status !== "running") acts += '<a class="replay" href="/admin/trials/' + t.id + '/replay">Replay</a> ';
      if (canRun && !t.excluded) acts += '<button class="exclude-trial" data-id="' + t.id + '">Exclude</button>';
      return '<tr id="t-' + t.id + '"><td>' + (t.seq + 1) + '</td><td>' + A.esc(t.phase) + '</td><td>' + t.attempt +
        '</td><td>' + A.esc(t.assistance) + '</td><td class="tstatus">' + A.esc(t.status) +
        (t.end_reason ? ' <span class="note">(' + A.esc(t.end_reason.replace(/_/g, " ")) + ')</span>' : "") +
        (t.excluded ? ' <strong>excluded</strong>' : "") + '</td><td>' + A.esc(A.trialResult(t)) + '</td>' +
        clientCell(t.client) + '<td>' + acts + '</td></tr>';
    }).join("") : '<tr><td colspan="8" class="note">No trial yet.</td></tr>';
    if (d.view_url && d.view_url !== viewUrl && window.PsnView) {
      if (view) view.destroy();
      viewUrl = d.view_url;
      view = PsnView.mount(document.getElementById("view"), d.view_url, {});
    }
  }

  // The page's client conditions of a trial (server/study/client_conditions.py): frame rate,
  // input-to-pose latency, controls not delivered, focus / visibility losses, window.
  function num(v, digits) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits || 0); }
  function clientCell(c) {
    if (!c) return '<td class="client note">not reported</td>';
    var parts = ["fps " + num(c.fps_median) + " (p5 " + num(c.fps_p5) + ")",
                 "latency " + num(c.latency_ms_median) + " ms",
                 "dropped " + ((c.controls_unsent || 0) + (c.controls_dropped || 0)),
                 "focus lost " + c.focus_losses, "hidden " + c.visibility_losses,
                 c.window_w + "×" + c.window_h];
    return '<td class="client" title="' + A.esc(c.user_agent || "") + '">' + A.esc(parts.join(" · ")) +
      (c.complete ? "" : ' <span class="note">(partial)</span>') + '</td>';
  }
  // The system check before consent: its outcome and what it measured.
  function systemCheck(sc) {
    if (!sc) return "";
    var r = sc.report || {};
    return '<br>System check <strong id="p-syscheck" class="' + (sc.passed ? "" : "error") + '">' + A.esc(sc.action) +
      "</strong> (" + A.esc("fps " + num(r.fps_median) + ", RTT " + num(r.rtt_ms) + " ms, window " + r.window_w + "×" + r.window_h) +
      (sc.failures && sc.failures.length ? "; below: " + A.esc(sc.failures.map(function (f) { return f.check; }).join(", ")) : "") + ")";
  }

  function load() {
    return A.call("GET", "/api/admin/participants/" + pid + route).then(renderDetail, function (e) {
      document.getElementById("summary").textContent = e.status === 404 ? "This participant's data was deleted." : e.message;
    });
  }

  // -- traces ---------------------------------------------------------------------------------
  var canvas = document.getElementById("traces"), ctx = canvas.getContext("2d");
  var hist = [], WINDOW = 10;  // seconds shown
  var series = [
    { key: function (s) { return s.raw[0]; }, color: "#8a94a6", lo: -1, hi: 1 },
    { key: function (s) { return s.applied[0]; }, color: "#1f6feb", lo: -1, hi: 1 },
    { key: function (s) { return s.raw[1] - s.raw[2]; }, color: "#9a6700", lo: -1, hi: 1 },
    { key: function (s) { return s.alpha; }, color: "#cf222e", lo: 0, hi: 1 },
    { key: function (s) { return s.phi_zpd; }, color: "#1a7f37", lo: 0, hi: 1 },
  ];
  function draw() {
    var w = canvas.width, h = canvas.height;
    ctx.clearRect(0, 0, w, h);
    ctx.strokeStyle = "#e3e6ea"; ctx.lineWidth = 1;
    [0.25, 0.5, 0.75].forEach(function (f) { ctx.beginPath(); ctx.moveTo(0, h * f); ctx.lineTo(w, h * f); ctx.stroke(); });
    if (!hist.length) return;
    var tEnd = hist[hist.length - 1].t, tStart = tEnd - WINDOW;
    series.forEach(function (s) {
      ctx.strokeStyle = s.color; ctx.lineWidth = 2; ctx.beginPath();
      var started = false;
      hist.forEach(function (p) {
        var v = s.key(p);
        if (v === null || v === undefined) { started = false; return; }
        var x = (p.t - tStart) / WINDOW * w, y = h - (v - s.lo) / (s.hi - s.lo) * (h - 8) - 4;
        if (started) ctx.lineTo(x, y); else { ctx.moveTo(x, y); started = true; }
      });
      ctx.stroke();
    });
  }
  // The latest PSN decision (a new one every replan): redrawn only when it changes.
  var beamEl = document.getElementById("psn-decision"), beamKey = null;
  function showBeam(b) {
    var key = b ? lastTrial + ":" + b.tick : null;
    if (key === beamKey) return;
    beamKey = key;
    beamEl.hidden = !b;
    beamEl.innerHTML = A.beamTable(b);
  }
  var lastTrial = null, wasRunning = false;
  function poll() {
    A.call("GET", "/api/admin/participants/" + pid + "/live" + route).then(function (s) {
      var phase = document.getElementById("live-phase");
      var workers = s.max_workers ? " · workers " + s.workers + " of " + s.max_workers : "";
      if (!s.running) {
        phase.textContent = "No trial running." + workers;
        phase.dataset.phase = "none";
        if (wasRunning) load();
        wasRunning = false;
        showBeam(null);
        return;
      }
      if (!wasRunning || s.trial_id !== lastTrial) { hist = []; lastTrial = s.trial_id; load(); }
      wasRunning = true;
      phase.dataset.phase = s.phase;
      phase.textContent = "Trial " + s.trial_id + ": " + s.phase +
        (s.holds && s.holds.length ? " (" + s.holds.join(", ").replace(/_/g, " ") + ")" : "") +
        " · t = " + s.t.toFixed(1) + " s" + workers;
      if (s.phase === "driving" || s.phase === "paused") {
        if (!hist.length || s.t > hist[hist.length - 1].t) hist.push(s);
        while (hist.length && hist[0].t < s.t - WINDOW) hist.shift();
      }
      document.getElementById("readout").innerHTML =
        "<dt>raw</dt><dd>steer " + A.fmt(s.raw[0]) + ", throttle " + A.fmt(s.raw[1]) + ", brake " + A.fmt(s.raw[2]) + "</dd>" +
        "<dt>applied</dt><dd>steer " + A.fmt(s.applied[0]) + ", throttle " + A.fmt(s.applied[1]) + ", brake " + A.fmt(s.applied[2]) + "</dd>" +
        "<dt>α</dt><dd id=\"ro-alpha\">" + A.fmt(s.alpha, 3) + "</dd><dt>φ<sub>zpd</sub></dt><dd>" + A.fmt(s.phi_zpd, 3) + "</dd>" +
        "<dt>speed</dt><dd>" + A.fmt(s.speed, 1) + " m/s</dd><dt>collisions</dt><dd>" + s.collisions + "</dd>";
      showBeam(s.beam);
      draw();
    }).catch(function () {}).then(function () { setTimeout(poll, 100); });
  }

  // -- interventions ----------------------------------------------------------------------------
  function result(text, bad) {
    var el = document.getElementById("int-result");
    el.textContent = text; el.className = bad ? "error" : "ok";
  }
  var intervene = document.getElementById("intervene");  // its buttons act; Enter sends nothing
  if (intervene) intervene.addEventListener("submit", function (ev) { ev.preventDefault(); });
  document.querySelectorAll("#intervene button[data-action]").forEach(function (b) {
    b.addEventListener("click", function () {
      var reason = document.getElementById("reason").value.trim();
      var action = b.dataset.action;
      if (!reason) { result("Give a reason first.", true); document.getElementById("reason").focus(); return; }
      var url = "/api/admin/participants/" + pid + "/" + action + route, body = { reason: reason };
      if (action === "condition") body.condition = document.getElementById("condition").value;
      if (action === "delete") body.confirm = document.getElementById("confirm-code").value;
      if (action === "exclude" && !confirm("Exclude this participant?")) return;
      b.disabled = true;
      A.call("POST", url, body).then(function (r) {
        var msg = { pause: "Trial paused.", resume: "Trial resumed.", exclude: "Participant excluded.",
                    condition: "Condition changed.", delete: "Data deleted." }[action];
        if (action === "abort") msg = r.aborted ? "Trial aborted: the participant will redo it." : "Not aborted: " + r.outcome;
        result(msg, false);
        if (action === "delete") { location.href = "/admin/studies/" + sid; return; }
        load();
      }, function (e) { result(e.message, true); }).then(function () { b.disabled = false; });
    });
  });
  document.querySelector("#trials").addEventListener("click", function (ev) {
    var b = ev.target.closest("button.exclude-trial");
    if (!b) return;
    var reason = (document.getElementById("reason") || {}).value;
    if (!reason || !reason.trim()) { result("Give a reason first (above).", true); return; }
    A.call("POST", "/api/admin/trials/" + b.dataset.id + "/exclude" + route, { reason: reason.trim() })
      .then(function () { result("Trial excluded.", false); load(); }, function (e) { result(e.message, true); });
  });

  // Changes made elsewhere (the participant, another experimenter) arrive over the study stream.
  var es = new EventSource("/api/admin/studies/" + sid + "/stream");
  es.addEventListener("row", function (ev) {
    if (JSON.parse(ev.data).id !== +pid) return;
    load();
    root.dispatchEvent(new CustomEvent("psn:row"));  // admin-estimators.js: refits and failures
  });
  load().then(poll);
})();
