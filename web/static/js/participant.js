// The participant page: asks the server where the participant is and shows that step. The
// server owns the participant's place; this page only says which step it completes.
(function () {
  "use strict";
  const code = location.pathname.split("/").filter(Boolean).pop();
  const api = `/api/p/${code}`;
  const $ = (id) => document.getElementById(id);
  let state = null, view = null, driving = false, lastStatus = null, current = null;
  let lost = false;  // the last attempt ended because the simulation's process died
  const worker = new Worker("/static/js/control-worker.js");
  PsnInput.attach(worker);
  window.psn = { sent: [], poses: [], phases: [],  // phases: each change of the trial's phase
                  get state() { return state; }, get status() { return lastStatus; } };

  const SAVING = "Saving… reconnecting to the study server";
  function saving(on, text) {  // the server cannot save (or is busy): say so, never an error
    if (driving) { $("banner").hidden = !on; $("banner").textContent = text || SAVING; return; }
    $("loading").textContent = on ? text || SAVING : "Loading…";
    if (on) show("loading");
  }

  async function call(path, body) {
    for (let waited = false; ; waited = true) {
      const r = await fetch(api + path, body === undefined ? {} : {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
      const data = await r.json().catch(() => ({}));
      const retry = r.status === 503 && Number(r.headers.get("Retry-After"));
      if (retry) {  // wait and ask again; a start only while the state has not moved on
        // busy: every worker runs a trial (the server's max_workers); the place is kept
        for (let left = Math.min(retry, 30); left > 0; left--) {
          saving(true, data.busy ? `The study is busy; your place is kept — retrying in ${left} s`
                                 : SAVING);
          await new Promise((ok) => setTimeout(ok, 1000));
        }
        if (path === "/trial") {
          const was = state && state.trial ? `${state.step}/${state.trial.attempt}` : "";
          const s = await call("");
          if (!s.trial || s.trial.running || `${s.step}/${s.trial.attempt}` !== was) return s;
        }
        continue;
      }
      if (waited) saving(false);
      if (r.status === 409 && data.state) return data.state;   // another tab moved on: follow it
      if (!r.ok) throw new Error(typeof data.detail === "string" ? data.detail : `error ${r.status}`);
      return data;
    }
  }

  function show(id) {
    document.querySelectorAll("main > section, #loading").forEach((s) => { s.hidden = true; });
    $(id).hidden = false;
    const h = $(id).querySelector("h1");
    if (h) { h.tabIndex = -1; h.focus({ preventScroll: true }); }
  }

  function fmtTime(s) {
    if (s === null || s === undefined || !Number.isFinite(s)) return "–";
    const m = Math.floor(s / 60), r = s - 60 * m;
    return `${m}:${r.toFixed(1).padStart(4, "0")}`;
  }

  function feedbackText(last) {
    if (!last) return "";
    const m = last.metrics || {};
    const parts = [];
    if (state.task === "racing") {
      parts.push(m.lap_time_s ? `Lap time ${fmtTime(m.lap_time_s)}` :
                 "The lap was not completed in time");
    } else {
      parts.push(m.success ? `Parked in ${fmtTime(m.parking_time_s)}` : "Not parked in time");
    }
    parts.push(`${m.collisions || 0} collision${m.collisions === 1 ? "" : "s"}`);
    return `Last trial: ${parts.join(" · ")}`;
  }

  function render(s) {
    state = s;
    if (PsnEnd.render(s)) return;  // withdrawn: the final message (withdraw.js); panel redirects
    $("study-name").textContent = s.study;
    $("progress").textContent = `Step ${Math.min(s.step_index + 1, s.n_steps)} of ${s.n_steps}` +
      (s.session ? ` · ${s.session.name} (session ${s.session.number} of ${s.session.of})` : "");
    const check = s.system_check_result;
    if (check && check.action === "excluded") { showScreenOut(check); return; }
    if (s.excluded) { showMessage("Your participation has been ended by the researcher. Thank you."); return; }
    const step = s.step.startsWith("trial:") ? "trial"
      : s.step.startsWith("session:") ? "session" : s.step;  // a later session's return step
    conditionsShown(s);
    if (step === "consent") { PsnMarkdown.into($("consent-text"), s.text); systemCheck(s); }
    if (step === "instructions") { PsnMarkdown.into($("instructions-text"), s.text);
      $("nudge-note").hidden = !s.show_nudge_target; }
    if (step === "controls") { $("controls-text").textContent = s.text; startControlsCheck(); }
    if (step === "trial") renderTrial(s);
    if (step === "session") PsnSessions.render(s);  // sessions.js: when to come back, or start
    if (step === "questionnaire") renderQuestionnaire(s);
    if (step === "debrief") { PsnMarkdown.into($("debrief-text"), s.text);
      $("completion-code").textContent = s.completion_code || ""; }
    if (step !== "trial" || !s.trial.running) { stopDriving(); show(`step-${step}`); }
  }

  function showMessage(text, heading) {
    stopDriving(); show("step-debrief"); $("h-debrief").textContent = heading || "Study ended";
    $("debrief-text").textContent = text; $("completion-code").parentElement.hidden = true;
  }

  // Screened out by the system check (the protocol's system_check.below: exclude): kindly,
  // with what fell short and the screen-out code a recruitment panel asks for.
  function showScreenOut(check) {
    stopDriving(); show("step-screenout");
    const ul = $("screenout-reasons"); ul.replaceChildren();
    for (const f of check.failures || []) {
      const li = document.createElement("li"); li.textContent = f; ul.appendChild(li);
    }
    $("screenout-code").textContent = check.screen_out_code || "";
  }

  // -- system check (web/static/js/system-check.js), while the consent is read ----------------
  let checkDone = false, checkRunning = false, socketOpen = false, pingId = 0;
  const pongs = new Map(), openWaiters = [];
  function updateConsent() {
    $("consent-next").disabled = !($("consent-agree").checked && checkDone);
  }
  function checkResultText(r) {
    if (!r) return "";
    if (r.action === "passed") return "Your computer is ready for this study.";
    return "Your computer is a little below what this study recommends (" +
      r.failures.join("; ") + "). You can still take part; the study may feel less smooth.";
  }
  function whenOpen(ms) {  // the control socket (owned by the worker) is open, or `ms` passed
    if (socketOpen) return Promise.resolve(true);
    return new Promise((ok) => { openWaiters.push(ok); setTimeout(() => ok(socketOpen), ms); });
  }
  async function wsPing() {  // one WebSocket round trip, ms (null: no answer within 3 s)
    if (!(await whenOpen(10000))) return null;
    const id = ++pingId, t0 = performance.now();
    return new Promise((ok) => {
      const timer = setTimeout(() => { pongs.delete(id); ok(null); }, 3000);
      pongs.set(id, () => { clearTimeout(timer); ok(performance.now() - t0); });
      worker.postMessage({ type: "send", data: JSON.stringify({ type: "ping", id }) });
    });
  }
  async function systemCheck(s) {
    const cfg = s.system_check;
    if (!cfg || s.system_check_result) {  // none in this study, or done (before a reload)
      checkDone = true; checkRunning = false; $("check-overlay").hidden = true;
      $("check-status").textContent = checkResultText(s.system_check_result);
      $("check-status").className = s.system_check_result &&
        s.system_check_result.action !== "passed" ? "note warn" : "note";
      updateConsent(); return;
    }
    if (checkRunning) return;
    checkRunning = true; updateConsent();
    $("check-status").textContent = "Checking that your computer can show the study…";
    $("check-overlay").hidden = false;
    const dpr = Number(new URLSearchParams(location.search).get("dpr")) || null;
    const report = await PsnSystemCheck.run({ renderS: cfg.render_s, dpr, ping: wsPing });
    $("check-overlay").hidden = true;
    window.psn.systemCheck = report;
    try { render(await call("/system-check", report)); }
    catch (e) {  // not recorded: say so, and let the participant go on (the server decides)
      checkRunning = false; checkDone = true; updateConsent();
      $("check-status").textContent = `The system check could not be saved (${e.message}).`;
    }
  }

  // -- client conditions of each trial (web/static/js/client-conditions.js) -------------------
  function sendConditions(r, tries) {
    if (!r) return;
    fetch(`${api}/trials/${r.trialId}/client`, {
      method: "POST", keepalive: true, headers: { "Content-Type": "application/json" },
      body: JSON.stringify(r.body) }).then((resp) => {
      if (!resp.ok && resp.status >= 500 && (tries || 0) < 3) {
        setTimeout(() => sendConditions(r, (tries || 0) + 1), 2000);
      }
    }, () => { if ((tries || 0) < 3) setTimeout(() => sendConditions(r, (tries || 0) + 1), 2000); });
  }
  function conditionsShown(s) {  // a trial no longer shown: send what was measured of it
    const running = s.trial && s.trial.running ? s.trial.id : null;
    const active = PsnConditions.active;
    if (active !== null && active !== running) {
      const r = { trialId: active, body: PsnConditions.report(false) };
      PsnConditions.end(active); sendConditions(r);
    }
    sendConditions(PsnConditions.leftover(running));
  }
  window.addEventListener("pagehide", () => {  // leaving mid-trial: what was measured so far
    if (PsnConditions.active === null) return;
    PsnConditions.save();
    sendConditions({ trialId: PsnConditions.active, body: PsnConditions.report(false) }, 3);
  });

  // -- consent, instructions ------------------------------------------------------------------
  $("consent-agree").addEventListener("change", updateConsent);
  $("consent-next").addEventListener("click", async () =>
    render(await call("/steps/consent", { payload: { agree: true } })));
  $("instructions-next").addEventListener("click", async () =>
    render(await call("/steps/instructions", { payload: {} })));

  // -- controls check ---------------------------------------------------------------------------
  let checking = false, device = "keyboard";
  const seen = { left: false, right: false, throttle: false, brake: false };
  function startControlsCheck() { checking = true; }
  function onControl(c) {  // every control the worker computed (preview or sent)
    current = c;
    if (!checking) return;
    device = c.device;
    $("device-name").textContent = c.device;
    $("calibration").hidden = !PsnInput.hasPad();
    $("m-steer-l").value = Math.max(c.steer, 0); $("m-steer-r").value = Math.max(-c.steer, 0);
    $("m-throttle").value = c.throttle; $("m-brake").value = c.brake;
    if (c.steer > 0.5) seen.left = true;
    if (c.steer < -0.5) seen.right = true;
    if (c.throttle > 0.5) seen.throttle = true;
    if (c.brake > 0.5) seen.brake = true;
    for (const k of Object.keys(seen)) $(`c-${k}`).classList.toggle("done", seen[k]);
    $("controls-next").disabled = !Object.values(seen).every(Boolean);
    const ranges = PsnInput.calibrationRanges();
    $("axes").textContent = ranges
      ? ranges.map((r) => `axis ${r.axis}: ${r.min.toFixed(2)} … ${r.max.toFixed(2)}`).join("\n")
      : PsnInput.rawAxes().join("  ");
  }
  $("calibrate").addEventListener("click", () => PsnInput.startCalibration());
  $("calibrate-done").addEventListener("click", () => PsnInput.finishCalibration());
  $("controls-next").addEventListener("click", async () => {
    checking = false;
    render(await call("/steps/controls", { payload: { device } }));
  });

  // -- trials -------------------------------------------------------------------------------------
  const limitText = (s) => s < 120 ? `${Math.round(s)} seconds` : `${Math.round(s / 60)} minutes`;

  function renderTrial(s) {
    const t = s.trial;
    const phase = { baseline: "Baseline", practice: "Practice", evaluation: "Evaluation",
                    evaluation_ood: "Evaluation", calibration: "Calibration",
                    familiarisation: "Warm-up" }[t.phase] || t.phase;
    $("h-trial").textContent = `Trial ${t.k} of ${t.n} — ${phase} ${t.phase_k} of ${t.phase_n}`;
    $("trial-text").textContent = t.phase === "familiarisation"
      ? "A warm-up to get used to the car again: it does not count. Drive as you like."
      : state.task === "racing"
      ? `Drive one lap as fast as you can (at most ${limitText(t.time_limit_s)}).`
      : "Park in the marked spot as quickly as you can without touching anything.";
    const fb = feedbackText(s.last_trial);
    $("feedback").hidden = !fb; $("feedback").textContent = fb;
    $("trial-note").hidden = !t.interrupted_before;
    $("trial-note").textContent = lost
      ? "Sorry — the simulation stopped unexpectedly. Your driving so far is saved. " +
        "Press Continue to drive this trial again."
      : "The last attempt at this trial was interrupted; it starts again.";
    $("trial-start").textContent = lost ? "Continue" : "Start";
    $("hud-trial").textContent = `Trial ${t.k} of ${t.n} · ${phase}`;
    $("hud-assist").hidden = !t.assistance || t.assistance === "none";
    // the pole's legend; where the assistance is not shown, in every trial (no hint of it)
    $("hud-target").hidden = !s.show_nudge_target || t.assistance === "none";
    $("hud-sector-row").hidden = state.task !== "racing";
    if (t.running) startDriving();
  }

  $("trial-start").addEventListener("click", async () => {
    $("trial-start").disabled = true;
    $("trial-note").textContent = "Starting…"; $("trial-note").hidden = false;
    try { render(await call("/trial", {})); }
    catch (e) { $("trial-note").textContent = e.message; $("trial-note").hidden = false; }
    finally { $("trial-start").disabled = false; }
  });

  function startDriving() {
    if (driving) return;
    driving = true;
    $("drive").hidden = false;
    document.querySelector("main").hidden = true;
    if (!view && state.view_url) {
      // ?dpr=0.5 renders the view at a fixed, lower resolution: for slow machines (and headless
      // software rendering), where a full-resolution frame delays the stream it shows.
      const dpr = Number(new URLSearchParams(location.search).get("dpr")) || null;
      view = PsnView.mount($("view"), state.view_url, { dpr, onPose: (p) => {
        const poses = window.psn.poses;  // tagged with the control seq that produced them
        poses.push(p); if (poses.length > 4000) poses.splice(0, 1000);
        PsnConditions.pose(p.seq, p.receivedAt, "pose");
      } });
      window.psn.view = view;
      // a (re)loaded view document: count its animation frames (client conditions)
      view.iframe.addEventListener("load", () => {
        if (driving && state.trial) PsnConditions.begin(state.trial.id, view.iframe.contentWindow);
      });
    }
    PsnConditions.begin(state.trial.id, view ? view.iframe.contentWindow : window);
    if (view) view.setLive(true);
    window.focus();
    worker.postMessage({ type: "drive", on: true });
  }

  function stopDriving() {
    if (!driving) return;
    driving = false;
    worker.postMessage({ type: "drive", on: false });
    if (view) view.setLive(false);
    $("drive").hidden = true;
    document.querySelector("main").hidden = false;
  }

  // Why a trial is held (server/study/live.py HOLDS), as the participant reads it.
  function pausedText(holds) {
    if (holds.includes("experimenter")) return "Paused by the experimenter";
    if (holds.includes("hidden") || holds.includes("unresponsive") || holds.includes("silent"))
      return "Paused";
    if (holds.includes("view")) return "Loading the view…";
    return "Paused";
  }

  function onStatus(m) {
    lastStatus = m;
    PsnConditions.phase(m.phase);
    if (!state.view_url) PsnConditions.pose(m.seq, PsnView.now(), "status");  // no view
    const ph = window.psn.phases, prev = ph[ph.length - 1];
    if (!prev || prev.phase !== m.phase || prev.trial_id !== m.trial_id) {
      ph.push({ trial_id: m.trial_id, phase: m.phase, tick: m.tick, t: m.t, holds: m.holds || [],
                at: Date.now() });
      if (ph.length > 200) ph.splice(0, 100);
    }
    const cd = $("countdown");
    if (m.phase === "countdown") cd.textContent = Math.ceil(m.countdown);
    else if (m.phase === "paused") cd.textContent = pausedText(m.holds || []);
    else cd.textContent = m.t < 1 ? "Go!" : "";
    $("hud-speed").textContent = Math.round(m.speed * 3.6);
    $("hud-time").textContent = fmtTime(m.t);
    $("hud-collisions").textContent = m.collisions;
    const o = m.outcome || {};
    if (o.sector !== undefined) $("hud-sector").textContent = o.sectors ? `${o.sector + 1} of ${o.sectors}` : `${o.sector + 1}`;
  }

  function banner(text, ms) {
    const b = $("banner"); b.textContent = text; b.hidden = false;
    if (ms) setTimeout(() => { b.hidden = true; }, ms);
  }

  // -- questionnaire ------------------------------------------------------------------------------
  function renderQuestionnaire(s) {
    const fb = feedbackText(s.last_trial);
    $("last-feedback").hidden = !fb; $("last-feedback").textContent = fb;
    const form = $("questionnaire");
    if (form.dataset.built) return;
    form.dataset.built = "1";
    for (const item of s.items) {
      if (item.type === "nasa_tlx") { form.appendChild(PsnTlx.build(item)); continue; }  // tlx.js
      const fs = document.createElement("fieldset");
      const lg = document.createElement("legend");
      lg.textContent = item.prompt + (item.required ? "" : " (optional)");
      lg.id = `q-${item.id}-label`;
      fs.appendChild(lg);
      if (item.type === "likert") {
        const row = document.createElement("div"); row.className = "likert";
        row.setAttribute("role", "radiogroup"); row.setAttribute("aria-labelledby", lg.id);
        const lo = document.createElement("span"); lo.className = "end"; lo.textContent = item.labels[0];
        row.appendChild(lo);
        for (let v = 1; v <= item.scale; v++) {
          const l = document.createElement("label");
          const r = document.createElement("input");
          r.type = "radio"; r.name = item.id; r.value = v;
          l.appendChild(r); l.appendChild(document.createTextNode(v)); row.appendChild(l);
        }
        const hi = document.createElement("span"); hi.className = "end"; hi.textContent = item.labels[1];
        row.appendChild(hi);
        fs.appendChild(row);
      } else {
        const ta = document.createElement("textarea"); ta.name = item.id; ta.maxLength = 5000;
        ta.setAttribute("aria-labelledby", lg.id);
        fs.appendChild(ta);
      }
      form.appendChild(fs);
    }
  }

  $("q-submit").addEventListener("click", async () => {
    const answers = {};
    for (const item of state.items) {
      if (item.type === "nasa_tlx") { Object.assign(answers, PsnTlx.answers(item)); continue; }
      const el = $("questionnaire").elements[item.id];
      if (item.type === "likert") { const v = [...document.getElementsByName(item.id)].find((r) => r.checked);
        if (v) answers[item.id] = Number(v.value); }
      else if (el && el.value.trim()) answers[item.id] = el.value.trim();
    }
    try { $("q-error").hidden = true; render(await call("/steps/questionnaire", { payload: { answers } })); }
    catch (e) { $("q-error").textContent = e.message; $("q-error").hidden = false; }
  });

  // -- the control WebSocket (owned by the worker) ---------------------------------------------
  async function onSocketMessage(m) {
    if (m.type === "status") {
      if (state.trial && m.trial_id === state.trial.id) onStatus(m);
      else if (driving) render(await call(""));  // another trial is live: catch up
    }
    else if (m.type === "trial_end") {  // the server says what is next
      sendConditions(PsnConditions.end(m.trial_id));
      lost = m.end_reason === "worker_lost" || m.end_reason === "worker_hung";
      render(await call(""));
    }
    else if (m.type === "taken_over") {
      PsnConditions.stop();  // the other tab measures from here on
      showMessage("You opened this study in another tab or window, and it goes on there: " +
                  "nothing is lost. You can close this tab.", "The study continues in your other tab");
    }
    else if (m.type === "pong") { const done = pongs.get(m.id); if (done) { pongs.delete(m.id); done(); } }
    else if (m.type === "paused") banner(m.message);
    else if (m.type === "resumed") $("banner").hidden = true;
    else if (m.type === "error") {
      console.warn(m.message);
      const n = /(\d+) dropped/.exec(m.message);  // the server refused controls
      if (n) PsnConditions.dropped(Number(n[1]));
      else if (m.message.startsWith("control rejected")) PsnConditions.dropped(1);
    }
  }
  worker.onmessage = (e) => {
    const m = e.data;
    if (m.type === "sent") {
      onControl(m.c);
      PsnConditions.sent(m.seq, m.t, m.c);
      const sent = window.psn.sent;
      sent.push([m.seq, m.t, m.c.steer, m.c.throttle, m.c.brake]);
      if (sent.length > 4000) sent.splice(0, 1000);
    } else if (m.type === "preview") onControl(m.c);
    else if (m.type === "unsent") PsnConditions.unsent(1);
    else if (m.type === "message") onSocketMessage(JSON.parse(m.data));
    else if (m.type === "open") {
      $("banner").hidden = true;
      socketOpen = true; openWaiters.splice(0).forEach((ok) => ok(true));
    }
    else if (m.type === "close") {
      socketOpen = false;
      if (m.code === 4404) showMessage("This link is not valid.");
      else if (driving && m.code !== 4409) banner("Connection lost — reconnecting…");
    }
  };
  // Leaving the page (reload, close, navigate) closes the control socket at once, so the server
  // pauses the trial now rather than when the browser gets round to ending the worker.
  window.addEventListener("pagehide", () => worker.postMessage({ type: "close" }));

  // The page's state for the heartbeat (sent by the control worker every 250 ms): a hidden or
  // unfocused tab holds the trial at once, a frozen one within a second (no heartbeat).
  // `view`: the 3D view shows poses (every resume waits for it). Posted every 250 ms and at
  // once when the tab's visibility or focus changes.
  function viewLive() {
    if (!state || !state.view_url) return null;
    const p = view && view.isConnected() ? view.latestPose() : null;
    return !!p && PsnView.now() - p.receivedAt < 2000;
  }
  function pageState() {
    worker.postMessage({ type: "page", visible: document.visibilityState === "visible",
                         // the withdrawal's confirmation holds the trial like a lost focus
                         focused: document.hasFocus() && !PsnEnd.end.open, view: viewLive() });
  }
  setInterval(pageState, 250);
  document.addEventListener("visibilitychange", pageState);
  // after the focus has moved (into the view's iframe counts as focused)
  for (const ev of ["blur", "focus"]) window.addEventListener(ev, () => setTimeout(pageState, 0));

  function connect() {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const q = state && state.view_url ? "?view=1" : "";
    worker.postMessage({ type: "connect", url: `${proto}://${location.host}/ws/p/${code}${q}` });
  }

  PsnSessions.init({ call, render, api });
  PsnEnd.init({ call, render, stopDriving, show, pageState, state: () => state,
                disconnect: () => worker.postMessage({ type: "close" }) });
  async function boot() {
    try { render(await call("")); } catch (e) { showMessage(e.message); return; }
    if (!state.withdrawn) connect();
  }
  boot();
})();
