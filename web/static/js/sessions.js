// The participant page's return step of a study over days (server/study/sessions.py): before
// the next session's window it says when to come back, in the participant's own time zone,
// with a calendar file and (where the protocol asks) an optional reminder address; inside the
// window it starts the session; after it, it says the window was missed. The server decides
// the state on its clock (`opens_in_s`, `closes_in_s`), never the browser's.
window.PsnSessions = (function () {
  "use strict";
  const $ = (id) => document.getElementById(id);
  let hooks = null, timer = null, shown = null;

  const when = (iso) => new Intl.DateTimeFormat(undefined, {
    weekday: "long", day: "numeric", month: "long", year: "numeric",
    hour: "2-digit", minute: "2-digit" }).format(new Date(iso));
  const zone = () => Intl.DateTimeFormat().resolvedOptions().timeZone || "local time";

  function span(seconds) {  // "2 days 3 hours", "5 hours 10 minutes", "12 minutes"
    const m = Math.max(0, Math.round(seconds / 60)), d = Math.floor(m / 1440);
    const h = Math.floor((m % 1440) / 60), mm = m % 60;
    const part = (n, w) => `${n} ${w}${n === 1 ? "" : "s"}`;
    if (d) return part(d, "day") + (h ? " " + part(h, "hour") : "");
    if (h) return part(h, "hour") + (mm ? " " + part(mm, "minute") : "");
    return part(mm, "minute");
  }

  function init(h) {
    hooks = h;
    $("session-start").addEventListener("click", start);
    $("reminder-form").addEventListener("submit", saveAddress);
    $("reminder-forget").addEventListener("click", forgetAddress);
  }

  async function start() {
    const s = shown;
    $("session-start").disabled = true;
    try { hooks.render(await hooks.call(`/steps/${s.step}`, { payload: {} })); }
    finally { $("session-start").disabled = false; }
  }

  function reminderNote(text) { $("reminder-note").textContent = text; }

  async function addressCall(method, body) {
    const r = await fetch(`${hooks.api}/reminder-address`, {
      method, headers: { "Content-Type": "application/json" },
      body: body === undefined ? undefined : JSON.stringify(body) });
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(typeof data.detail === "string" ? data.detail : `error ${r.status}`);
    return data;
  }

  async function saveAddress(e) {
    e.preventDefault();
    try {
      await addressCall("POST", { address: $("reminder-email").value });
      $("reminder-email").value = "";
      reminderNote("Thank you: we will e-mail you when the session opens. Your address is " +
                   "kept apart from your study data and deleted after your last session.");
      $("reminder-forget").hidden = false;
    } catch (err) { reminderNote(err.message); }
  }

  async function forgetAddress() {
    try { await addressCall("DELETE"); reminderNote("Your address is deleted."); }
    catch (err) { reminderNote(err.message); }
    $("reminder-forget").hidden = true;
  }

  function render(s) {
    shown = s;
    const info = s.session || {};
    const name = info.name || "The next session";
    clearTimeout(timer);
    $("h-session").textContent = `${name} · session ${info.number} of ${info.of}`;
    const prev = info.previous;
    const done = $("session-done");
    done.hidden = !prev || (prev.status !== "completed" && prev.status !== "missed");
    if (prev && prev.status === "completed") {
      done.textContent = `${prev.name} is done — thank you!` +
        (prev.completion_code ? ` Your code for ${prev.name}: ${prev.completion_code}` : "");
    } else if (prev && prev.status === "missed") {
      done.textContent = `The time for ${prev.name} has passed; the study goes on with ${name}.`;
    }
    for (const id of ["session-waiting", "session-open", "session-missed"]) $(id).hidden = true;
    if (info.state === "waiting") {
      $("session-waiting").hidden = false;
      $("session-opens").textContent = when(info.opens_at);
      $("session-closes").textContent = when(info.closes_at);
      $("session-zone").textContent = zone();
      $("session-countdown").textContent = `It opens in ${span(info.opens_in_s)}.`;
      $("session-ics").href = info.calendar_url || "#";
      $("session-ics").hidden = !info.calendar_url;
      const rem = s.reminders;
      $("reminder-form").hidden = !(rem && rem.ask_email);
      $("reminder-forget").hidden = !(rem && rem.given);
      if (rem && rem.given && !$("reminder-note").textContent) {
        reminderNote("We have your address for a reminder.");
      }
      const link = s.session_completion_url;
      $("session-completion").hidden = !link;
      if (link) {
        $("session-completion-link").href = link;
        $("session-completion-link").textContent = `Record ${prev ? prev.name : "this session"} ` +
          `with ${s.panel || "the panel"}`;
      }
      // the page turns itself into the start page once the window opens (if left open)
      const ms = Math.min(Math.max(info.opens_in_s * 1000 + 1500, 1000), 2147483000);
      timer = setTimeout(async () => hooks.render(await hooks.call("")), ms);
    } else if (info.state === "open") {
      $("session-open").hidden = false;
      const text = info.text || "Welcome back.";
      PsnMarkdown.into($("session-text"), text + (s.text ? "\n\n" + s.text : ""));
      $("session-open-until").textContent = `Open until ${when(info.closes_at)} ` +
        `(${zone()}), ${span(info.closes_in_s)} from now.`;
      $("session-start").textContent = `Start ${name}`;
    } else {  // missed (the server has recorded it)
      $("session-missed").hidden = false;
      $("session-missed-text").textContent = `The time for ${name} ended on ` +
        `${when(info.closes_at)}, so it can no longer be done. Thank you for the ` +
        `session${info.number > 2 ? "s" : ""} you took part in: there is nothing more to do.`;
    }
  }

  return { init, render };
})();
