// Shared helpers of the dashboard pages: JSON calls with the session's CSRF token (and, for the
// actions that create things, a request key: server/api/idempotency.py), buttons disabled while
// their request runs, a status toast for screen readers, and HTML escaping.
(function () {
  "use strict";
  var meta = document.querySelector('meta[name="csrf-token"]');
  var csrf = meta ? meta.content : "";

  // `key` (optional): the Idempotency-Key of a creating action; a repeat with the same key gets
  // the first answer and creates nothing.
  function call(method, url, body, key) {
    var init = { method: method, headers: { "X-CSRF-Token": csrf }, credentials: "same-origin" };
    if (key) init.headers["Idempotency-Key"] = key;
    if (body !== undefined) {
      init.headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    return fetch(url, init).then(function (r) {
      return r.text().then(function (text) {
        var data = null;
        try { data = text ? JSON.parse(text) : null; } catch (e) { data = { detail: text }; }
        if (!r.ok) {
          var d = data && data.detail;
          if (Array.isArray(d)) d = d.map(function (x) { return (x.loc || []).slice(1).join(".") + ": " + x.msg; }).join("; ");
          var err = new Error(d || ("HTTP " + r.status));
          err.status = r.status;
          throw err;
        }
        return data;
      });
    });
  }

  // A key for one intended action (crypto.getRandomValues also works on plain http).
  function newKey() {
    var b = new Uint8Array(16);
    crypto.getRandomValues(b);
    return Array.from(b, function (x) { return ("0" + x.toString(16)).slice(-2); }).join("");
  }

  // Run `start()` (a promise) with `button` disabled until it settles; a click meanwhile does
  // nothing. Returns the promise.
  function busy(button, start) {
    if (button) { button.disabled = true; button.setAttribute("aria-busy", "true"); }
    var done = function () {
      if (button) { button.disabled = false; button.removeAttribute("aria-busy"); }
    };
    var p = start();
    p.then(done, done);
    return p;
  }

  // Server-submitted forms marked data-submit-once: their buttons stay disabled until the next
  // page arrives (and come back if the browser shows this page again from its cache).
  document.querySelectorAll("form[data-submit-once]").forEach(function (f) {
    f.addEventListener("submit", function () {
      f.querySelectorAll("button[type=submit]").forEach(function (b) {
        b.disabled = true;
        b.setAttribute("aria-busy", "true");
      });
    });
  });
  window.addEventListener("pageshow", function () {
    document.querySelectorAll("form[data-submit-once] button[type=submit]").forEach(function (b) {
      b.disabled = false;
      b.removeAttribute("aria-busy");
    });
  });

  function toast(text, bad) {
    var el = document.getElementById("toast");
    if (!el) return;
    el.textContent = text;
    el.className = "toast" + (bad ? " bad" : "");
    el.hidden = false;
    clearTimeout(toast._t);
    toast._t = setTimeout(function () { el.hidden = true; }, 6000);
  }

  function esc(s) {
    return String(s == null ? "" : s).replace(/[&<>"']/g, function (c) {
      return { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c];
    });
  }

  function ago(iso) {
    if (!iso) return "never";
    var s = (Date.now() - Date.parse(iso)) / 1000;
    if (s < 5) return "just now";
    if (s < 90) return Math.round(s) + " s ago";
    if (s < 5400) return Math.round(s / 60) + " min ago";
    return iso.slice(0, 16).replace("T", " ");
  }

  // "Last seen" of a participant row: the stored last_seen_at is written at steps and trial
  // starts and ends, not while a trial runs, so a participant whose live trial is running is
  // "driving now" (paused by the experimenter: still in the trial); else how long ago.
  function lastSeen(r) {
    var live = r.live || {};
    if (live.running && !live.paused) return "driving now";
    if (live.running && live.paused_by_experimenter) return "in a trial (paused)";
    return ago(r.last_seen_at);
  }

  function fmt(v, digits) {
    if (v === null || v === undefined) return "–";
    if (typeof v === "boolean") return v ? "yes" : "no";
    if (typeof v === "number") return v.toFixed(digits === undefined ? 2 : digits);
    return String(v);
  }

  // One line per trial: the main metrics of its task.
  function trialResult(t) {
    var m = t.metrics || {}, out = [];
    // A lap or park time is NA when the task was not done (time limit, cut short): say so.
    if (m.lap_time_s !== undefined) out.push(m.lap_time_s === null ? "no lap" : "lap " + fmt(m.lap_time_s, 1) + " s");
    if (m.parking_time_s !== undefined && m.parking_time_s !== null) out.push("park " + fmt(m.parking_time_s, 1) + " s");
    if (m.success !== undefined) out.push(m.success ? "parked" : "not parked");
    if (m.dtw !== undefined) out.push("DTW " + fmt(m.dtw, 1));
    if (m.collisions !== undefined) out.push(m.collisions + " coll.");
    return out.join(", ");
  }

  // One PSN decision (Eq. 2) as a small table: per candidate mean phi_zpd, R and J, the chosen
  // row marked; the caption says when it was made and the alpha' in effect. Candidates are
  // numbered from 0, as in the exports' `candidate` columns.
  function beamTable(d) {
    if (!d) return "";
    var rows = d.j.map(function (j, i) {
      var chosen = i === d.chosen;
      var id = d.ids && d.ids[i] !== i ? " (id " + d.ids[i] + ")" : "";  // parking: approach cell
      return "<tr" + (chosen ? ' class="chosen"' : "") + "><th scope=\"row\">" + i + id + "</th><td>" +
        fmt(d.phi_mean[i], 3) + "</td><td>" + fmt(d.reward[i], 3) + "</td><td>" + fmt(j, 3) +
        "</td><td>" + (chosen ? "✓ chosen" : "") + "</td></tr>";
    }).join("");
    return '<table class="grid beam"><caption>PSN decision at t = ' + fmt(d.t, 1) + " s (tick " + d.tick +
      ") · α′ = " + fmt(d.alpha, 3) + "</caption><thead><tr><th scope=\"col\">cand.</th>" +
      "<th scope=\"col\">mean φ<sub>zpd</sub></th><th scope=\"col\">R</th><th scope=\"col\">J</th>" +
      "<th scope=\"col\"><span class=\"sr-only\">chosen</span></th></tr></thead><tbody>" + rows + "</tbody></table>";
  }

  window.Admin = { call: call, toast: toast, esc: esc, ago: ago, fmt: fmt, trialResult: trialResult,
                   beamTable: beamTable, newKey: newKey, busy: busy, lastSeen: lastSeen,
                   role: (document.querySelector('meta[name="staff-role"]') || {}).content };
})();
