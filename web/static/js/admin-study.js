// The study page: the participant table (filter, sort, live rows over server-sent events),
// link generation and opening/closing recruitment. Each row change is also told to the page's
// other scripts ("psn:row" on #study; admin-estimators.js fills the φ column).
(function () {
  "use strict";
  var A = window.Admin;
  var root = document.getElementById("study");
  var sid = root.dataset.studyId;
  var rows = new Map();
  var sortKey = "id", sortDir = 1;
  var tbody = document.querySelector("#participants tbody");

  function trialsCell(r) {
    if (!r.trials.length) return '<span class="note">–</span>';
    var bySeq = new Map();
    r.trials.forEach(function (t) { bySeq.set(t.seq, t); });  // the last attempt of each trial
    return Array.from(bySeq.values()).map(function (t) {
      var label = "T" + (t.seq + 1) + (t.attempt > 1 ? " (try " + t.attempt + ")" : "");
      return '<span class="trial ' + A.esc(t.status) + (t.excluded ? " excluded" : "") + '">' +
        A.esc(label) + ": " + A.esc(t.status) + (A.trialResult(t) ? " · " + A.esc(A.trialResult(t)) : "") + "</span>";
    }).join(" ");
  }

  function status(r) {
    var s = r.status;
    if (r.live.running) s += r.live.paused ? " · paused" : " · driving";
    return s;
  }

  // With several app hosts (docs/scaling.md) each row says which host serves the participant.
  var manyHosts = false;
  function hostNote(r) {
    var h = r.live.host || r.host;
    return manyHosts && h ? ' <span class="note host">on ' + A.esc(h) + "</span>" : "";
  }

  function rowHtml(r) {
    return '<td>' + r.id + '</td><td><a href="/admin/participants/' + r.id + '">' +
      (r.code ? "<code>" + A.esc(r.code.slice(0, 10)) + "…</code>" : "participant " + r.id) + '</a></td><td>' + A.esc(r.condition) + '</td><td class="st"><span class="pill ' + A.esc(r.status) + '">' +
      A.esc(status(r)) + '</span>' + hostNote(r) + '</td><td class="step">' + A.esc(r.step) + ' <span class="note">(' +
      (Math.min(r.step_index + 1, r.n_steps)) + "/" + r.n_steps + ')</span></td><td class="trials">' + trialsCell(r) +
      '</td><td class="seen" data-iso="' + A.esc(r.last_seen_at || "") + '">' + A.esc(A.lastSeen(r)) + "</td>" +
      '<td class="zpd">' + (window.AdminZpd ? AdminZpd.cell(r.id) : "") + "</td>";
  }

  function visible(r) {
    var t = document.getElementById("f-text").value.trim();
    var st = document.getElementById("f-status").value;
    var c = document.getElementById("f-condition").value;
    return (!t || (r.code || String(r.id)).indexOf(t) >= 0) && (!st || r.status === st) && (!c || r.condition === c);
  }

  function render() {
    manyHosts = new Set(Array.from(rows.values()).map(function (r) { return r.host; })
      .filter(Boolean)).size > 1;
    var list = Array.from(rows.values()).filter(visible);
    list.sort(function (a, b) {
      var x = a[sortKey], y = b[sortKey];
      if (x === y) return a.id - b.id;
      if (x === null || x === undefined) return 1;
      if (y === null || y === undefined) return -1;
      return (x < y ? -1 : 1) * sortDir;
    });
    var frag = document.createDocumentFragment();
    list.forEach(function (r) {
      var tr = document.createElement("tr");
      tr.id = "p-" + r.id;
      tr.dataset.status = r.status;
      tr.innerHTML = rowHtml(r);
      frag.appendChild(tr);
    });
    tbody.replaceChildren(frag);
    document.getElementById("row-count").textContent = list.length + " of " + rows.size + " shown";
  }

  function load() {
    return A.call("GET", "/api/admin/studies/" + sid + "/participants").then(function (list) {
      rows.clear();
      list.forEach(function (r) { rows.set(r.id, r); });
      render();
    });
  }

  document.querySelectorAll("button.sort").forEach(function (b) {
    b.addEventListener("click", function () {
      var k = b.dataset.key;
      sortDir = sortKey === k ? -sortDir : 1;
      sortKey = k;
      document.querySelectorAll("#participants th").forEach(function (th) { th.removeAttribute("aria-sort"); });
      b.parentElement.setAttribute("aria-sort", sortDir > 0 ? "ascending" : "descending");
      render();
    });
  });
  ["f-text", "f-status", "f-condition"].forEach(function (id) {
    document.getElementById(id).addEventListener("input", render);
  });
  setInterval(function () {  // keep "last seen" honest without a reload
    document.querySelectorAll("#participants td.seen").forEach(function (td) {
      var r = rows.get(parseInt(td.parentElement.id.slice(2), 10));
      if (r) td.textContent = A.lastSeen(r);
    });
    // The event stream carries the changes seen by the host it is connected to; those of
    // the other hosts' participants arrive with a reload of the table.
    if (manyHosts) load();
  }, 5000);

  // Live rows: the server sends a participant's row whenever it changes.
  function connect() {
    var es = new EventSource("/api/admin/studies/" + sid + "/stream");
    var state = document.getElementById("live-state");
    es.addEventListener("hello", function () { state.textContent = "live"; state.dataset.live = "1"; load(); });
    es.addEventListener("row", function (ev) {
      var r = JSON.parse(ev.data);
      rows.set(r.id, r);
      render();
      root.dispatchEvent(new CustomEvent("psn:row", { detail: r }));
    });
    es.addEventListener("deleted", function (ev) { rows.delete(JSON.parse(ev.data).id); render(); });
    es.onerror = function () { state.textContent = "reconnecting…"; state.dataset.live = ""; };
  }
  load().then(connect, function (e) { A.toast(e.message, true); });

  // One key per batch: a double click (or a retry of a lost answer) makes one batch; the key is
  // renewed once the batch has arrived.
  var form = document.getElementById("links-form");
  var linksKey = A.newKey();
  if (form) form.addEventListener("submit", function (ev) {
    ev.preventDefault();
    var button = form.querySelector("button[type=submit]");
    if (button.disabled) return;
    var n = parseInt(document.getElementById("links-n").value, 10);
    A.busy(button, function () {
      return A.call("POST", "/api/admin/studies/" + sid + "/links", { n: n }, linksKey);
    }).then(function (links) {
      linksKey = A.newKey();
      var box = document.getElementById("new-links");
      box.innerHTML = "<p>" + links.length + " new links:</p><ul class=\"links\">" + links.map(function (l) {
        return "<li><code>" + A.esc(l.link) + "</code> <span class=\"note\">" + A.esc(l.condition) + "</span></li>";
      }).join("") + "</ul>";
      A.toast(links.length + " links generated");
      load();
    }, function (e) { A.toast(e.message, true); });
  });

  var toggle = document.getElementById("toggle-status");
  if (toggle) toggle.addEventListener("click", function () {
    var next = toggle.dataset.status === "open" ? "closed" : "open";
    A.call("POST", "/api/admin/studies/" + sid + "/status", { status: next }).then(function (st) {
      toggle.dataset.status = st.status;
      toggle.textContent = st.status === "open" ? "Close recruitment" : "Open recruitment";
      var pill = document.getElementById("study-status");
      pill.textContent = st.status;
      pill.className = "pill " + st.status;
      A.toast("Recruitment " + st.status);
    }, function (e) { A.toast(e.message, true); });
  });
})();
