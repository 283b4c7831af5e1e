// The study page's "Sessions today" (a protocol with sessions over days): per later session,
// who is due today, overdue, missed, in the session now or upcoming, in the experimenter's
// time zone (the browser's), with a reminder to copy and, where a sender is configured and the
// participant left an address, to e-mail (server/api/admin_sessions.py).
(function () {
  "use strict";
  var A = window.Admin;
  var root = document.getElementById("study");
  var panel = document.getElementById("sessions-panel");
  if (!root || !panel) return;
  var sid = root.dataset.studyId;
  var tz = (Intl.DateTimeFormat().resolvedOptions().timeZone) || "UTC";
  var canRun = A.role === "admin" || A.role === "experimenter";
  var ORDER = { overdue: 0, due: 1, missed: 2, in_session: 3, upcoming: 4 };
  var LABEL = { overdue: "overdue", due: "due today", missed: "missed", in_session: "in the session",
                upcoming: "upcoming" };
  var last = null;

  function when(iso) {
    if (!iso) return "–";
    return new Intl.DateTimeFormat(undefined, { weekday: "short", day: "numeric", month: "short",
      hour: "2-digit", minute: "2-digit", timeZone: tz }).format(new Date(iso));
  }

  function reminderCell(r, i) {
    if (!r.message) return r.category === "missed" ? '<span class="note">–</span>' : "";
    var out = '<details><summary>Reminder</summary><textarea readonly rows="5" cols="44" id="msg-' + i +
      '" aria-label="Reminder for participant ' + r.participant_id + '">' + A.esc(r.message) +
      '</textarea></details> <button type="button" class="copy" data-i="' + i + '">Copy</button>';
    if (r.address) {
      out += ' <span class="note">' + A.esc(r.address) + "</span>";
      if (last.sender && canRun && r.category !== "upcoming") {
        out += ' <button type="button" class="send" data-i="' + i + '">E-mail</button>';
      }
    }
    if (r.reminders_sent) out += ' <span class="note">sent ' + r.reminders_sent + "× · " + A.esc(when(r.reminded_at)) + "</span>";
    return out;
  }

  function render(day) {
    last = day;
    document.getElementById("day-zone").textContent = tz;
    var counts = Object.keys(day.counts).sort().map(function (k) {
      var c = day.counts[k];
      return "<li>Session " + A.esc(k) + ": " + ["due", "overdue", "missed", "in_session", "upcoming"].map(function (cat) {
        return '<span class="pill ' + cat + '" data-cat="' + cat + '">' + (c[cat] || 0) + " " + LABEL[cat] + "</span>";
      }).join(" ") + "</li>";
    });
    document.getElementById("day-counts").innerHTML = counts.length ? "<ul class=\"day-counts\">" + counts.join("") + "</ul>"
      : '<p class="note">No participant has finished a session yet.</p>';
    var rows = day.rows.slice().sort(function (a, b) {
      return (ORDER[a.category] - ORDER[b.category]) || (a.session - b.session) || (a.participant_id - b.participant_id);
    });
    day.sorted = rows;
    var tbody = document.querySelector("#sessions-day tbody");
    tbody.innerHTML = rows.map(function (r, i) {
      var who = '<a href="/admin/participants/' + r.participant_id + '">#' + r.participant_id +
        (r.code ? " <code>" + A.esc(r.code.slice(0, 10)) + "…</code>" : "") + "</a>";
      var win = when(r.opens_at) + " – " + when(r.closes_at);
      if (r.category === "missed") win += ' <span class="note">(missed)</span>';
      return '<tr data-category="' + A.esc(r.category) + '" data-pid="' + r.participant_id + '"><td>' +
        A.esc(r.session_name) + " (" + r.session + ")</td><td>" + who + "</td><td>" + A.esc(r.condition) +
        '</td><td><span class="pill ' + A.esc(r.category) + '">' + A.esc(LABEL[r.category] || r.category) +
        "</span></td><td>" + win + "</td><td>" + reminderCell(r, i) + "</td></tr>";
    }).join("");
    var due = rows.some(function (r) { return r.address && !r.reminders_sent && (r.category === "due" || r.category === "overdue"); });
    var all = document.getElementById("remind-due");
    if (all) all.hidden = !(day.sender && due);
    document.getElementById("day-state").textContent = "updated " + when(day.now);
  }

  function load() {
    return A.call("GET", "/api/admin/studies/" + sid + "/sessions?tz=" + encodeURIComponent(tz))
      .then(render, function (e) { document.getElementById("day-state").textContent = e.message; });
  }

  panel.addEventListener("click", function (e) {
    var b = e.target.closest("button");
    if (!b || !last) return;
    var r = last.sorted[Number(b.dataset.i)];
    if (b.classList.contains("copy")) {
      var box = document.getElementById("msg-" + b.dataset.i);
      var done = function () { A.toast("Reminder copied"); };
      if (navigator.clipboard && window.isSecureContext) navigator.clipboard.writeText(r.message).then(done);
      else { box.closest("details").open = true; box.select(); document.execCommand("copy"); done(); }
    } else if (b.classList.contains("send")) {
      A.busy(b, function () {
        return A.call("POST", "/api/admin/studies/" + sid + "/sessions/" + r.participant_id + "/" + r.session +
          "/remind?tz=" + encodeURIComponent(tz), {}).then(function (x) {
          A.toast("Reminder sent to " + x.sent_to); return load();
        }, function (err) { A.toast(err.message); });
      });
    } else if (b.id === "remind-due") {
      A.busy(b, function () {
        return A.call("POST", "/api/admin/studies/" + sid + "/sessions/remind-due?tz=" + encodeURIComponent(tz), {})
          .then(function (x) { A.toast(x.sent + " sent, " + x.failed + " failed"); return load(); },
                function (err) { A.toast(err.message); });
      });
    }
  });

  load();
  setInterval(load, 60000);
  root.addEventListener("psn:row", function () { clearTimeout(root._dayTimer); root._dayTimer = setTimeout(load, 1500); });
})();
