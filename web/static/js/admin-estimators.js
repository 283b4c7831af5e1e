// The phi_zpd estimators on the study and participant pages (server/api/admin_estimators.py):
// the estimators trained from the study, training one (the study page), each participant's
// refitted estimator (the participant table's φ column, the participant page's line), and the
// notices of refits, failed refits and failed trial starts. These are read again from the
// audit log whenever the page's event stream brings a change of one of the study's participants
// (admin-study.js and admin-participant.js fire "psn:row" on the page's root): a refit, a failed
// refit and a failed trial start each bring one. The card of an estimator is drawn like the
// Estimators page's (web/admin/_zpd.html).
(function () {
  "use strict";
  var A = window.Admin;

  function short(sha) { return sha ? String(sha).slice(0, 12) : ""; }
  function num(v, digits) {
    if (v === null || v === undefined) return "n/a";
    return digits === undefined ? String(parseFloat(Number(v).toPrecision(3))) : Number(v).toFixed(digits);
  }
  function link(sha) {
    return '<a href="/admin/estimators#zpd-' + A.esc(sha) + '"><code>' + A.esc(short(sha)) + "</code></a>";
  }

  function reportHtml(d) {
    var rep = d.report || {}, out = "";
    if (rep.rho_sa || rep.rho_ua) {
      out += '<table class="grid report"><caption>Held-out error, ' + A.esc(rep.folds) + " folds by " +
        A.esc(rep.grouped_by || "participant") + '</caption><thead><tr><th scope="col">Model</th>' +
        '<th scope="col">States</th><th scope="col">Participants</th><th scope="col">RMSE</th>' +
        '<th scope="col">R²</th></tr></thead><tbody>' +
        [["rho_sa", "ρ_sa (assisted)"], ["rho_ua", "ρ_ua (unassisted)"]].map(function (p) {
          var m = rep[p[0]] || {};
          return '<tr class="' + p[0] + '"><th scope="row">' + p[1] + "</th><td>" + A.esc(m.states) + "</td><td>" +
            A.esc(m.participants) + "</td><td>" + num(m.rmse) + "</td><td>" + num(m.r2, 3) + "</td></tr>";
        }).join("") + "</tbody></table>";
    }
    if (rep.phi_positive_share !== undefined) {
      var q = rep.phi_quantiles || {};
      out += '<p class="phi-share">φ &gt; 0 on <strong>' + (100 * rep.phi_positive_share).toFixed(1) +
        " %</strong> of the training states · median " + num(q["50"], 3) + " · 95th percentile " + num(q["95"], 3) +
        (rep.scale !== undefined ? " · scale " + num(rep.scale) : "") + "</p>";
    }
    if (!Object.keys(rep).length) out += '<p class="note no-report">No quality report.</p>';
    return out;
  }

  function sourceHtml(d) {
    if (d.participant_id) return 'refit of <a href="/admin/participants/' + d.participant_id + '">participant ' + d.participant_id + "</a>";
    if (d.study_id) return 'trained from <a href="/admin/studies/' + d.study_id + '">study ' + d.study_id + "</a>";
    return A.esc(d.source);
  }

  // One estimator as the Estimators page shows it.
  function cardHtml(d) {
    var prov = d.provenance || {}, opts = prov.options || {};
    var dl = "<dt>Model</dt><dd>" + A.esc(d.kind) + " on <code>" + A.esc(d.features) + "</code></dd>" +
      "<dt>Source</dt><dd>" + sourceHtml(d) + "</dd>" +
      "<dt>Created</dt><dd>" + A.esc((d.created_at || "").slice(0, 16).replace("T", " ")) + "</dd>" +
      (Array.isArray(prov.trials) ? "<dt>Trials</dt><dd>" + prov.trials.length + "</dd>" : "") +
      (prov.n_assisted_states !== undefined ? "<dt>States</dt><dd>" + A.esc(prov.n_assisted_states) + " assisted, " +
        A.esc(prov.n_unassisted_states) + " unassisted</dd>" : "") +
      (prov.options ? "<dt>Options</dt><dd>PSN trials in ρ_sa: " + (opts.include_psn ? "yes" : "no") +
        (opts.failure_penalty_s !== undefined ? " · failure penalty " + A.esc(opts.failure_penalty_s) + " s" : "") + "</dd>" : "") +
      (prov.labels ? "<dt>Labels</dt><dd>" + A.esc(prov.labels) + "</dd>" : "") +
      (prov.code_version ? "<dt>Code</dt><dd><code>" + A.esc(prov.code_version) + "</code></dd>" : "") +
      '<dt>sha256</dt><dd><code class="hash">' + A.esc(d.sha256) + "</code></dd>";
    return '<article class="panel zpd" id="new-zpd-' + A.esc(d.sha256) + '"><h3>' + A.esc(d.task) + " · version " +
      A.esc(d.version) + " <code>" + A.esc(short(d.sha256)) + '</code> <span class="pill src-' + A.esc(d.source) + '">' +
      A.esc(d.source) + '</span></h3><div class="zpd-body"><div><dl class="readout">' + dl + "</dl>" + reportHtml(d) +
      '</div><figure class="heatmap"><img class="heatmap" src="/api/admin/estimators/' + A.esc(d.sha256) +
      '/heatmap.png" alt="Heatmap of φ_zpd of ' + A.esc(d.task) + " version " + A.esc(d.version) + '">' +
      '<figcaption class="note">φ<sub>zpd</sub>: green = learnable with help, red = not</figcaption></figure></div></article>';
  }

  function noticeText(n) {
    var who = n.participant_id ? 'Participant <a href="/admin/participants/' + n.participant_id + '">' + n.participant_id + "</a>: " : "";
    if (n.type === "zpd_refit") {
      return who + "φ_zpd refitted → version " + A.esc(n.version) + " (" + link(n.sha256) + ")" +
        (n.trials ? " from " + A.esc(n.trials) + " trials" : "") + ".";
    }
    if (n.type === "zpd_refit_failed") return who + "φ_zpd refit failed; the previous estimator is kept: " + A.esc(n.reason);
    return who + "a trial could not start: " + A.esc(n.reason);
  }

  var Z = window.AdminZpd = { short: short, cardHtml: cardHtml, reportHtml: reportHtml, refits: new Map(),
    // The participant table's φ cell of participant `pid`.
    cell: function (pid) {
      var r = Z.refits.get(pid);
      if (!r) return '<span class="note">study\'s</span>';
      return "refit v" + A.esc(r.version === null ? "?" : r.version) + " · " + link(r.sha256);
    } };

  var study = document.getElementById("study"), part = document.getElementById("participant");
  var root = study || part;
  if (!root) return;
  var sid = root.dataset.studyId, pid = part ? +part.dataset.pid : null;
  var newest = null;  // the newest notice at the first look (0: none): later ones are new

  function showNotices(list) {
    var box = document.getElementById("zpd-notices");
    if (!box) return;
    var fresh = newest === null ? [] : list.filter(function (n) { return n.id > newest; });
    newest = Math.max(newest || 0, list.length ? list[0].id : 0);
    box.innerHTML = list.slice(0, study ? 5 : 3).map(function (n) {
      var bad = n.type !== "zpd_refit", isNew = fresh.indexOf(n) >= 0;
      return '<li class="notice ' + (bad ? "bad" : "good") + (isNew ? " new" : "") + '" data-type="' + A.esc(n.type) +
        '" data-id="' + n.id + '"><span class="note">' + A.esc(A.ago(n.at)) + "</span> " + noticeText(n) + "</li>";
    }).join("");
    fresh.filter(function (n) { return n.type !== "zpd_refit"; }).slice(0, 1).forEach(function (n) {
      var el = document.createElement("span");
      el.innerHTML = noticeText(n);
      A.toast(el.textContent, true);
    });
  }

  function showTrained(list) {
    var box = document.getElementById("zpd-trained");
    if (!box) return;
    box.innerHTML = list.length ? "<p>Trained from this study:</p><ul>" + list.map(function (d) {
      var rep = d.report || {};
      return '<li data-sha="' + A.esc(d.sha256) + '">' + A.esc(d.task) + " version " + A.esc(d.version) + " · " + link(d.sha256) +
        ' <span class="note">ρ_sa R² ' + num((rep.rho_sa || {}).r2, 2) + ", ρ_ua R² " + num((rep.rho_ua || {}).r2, 2) +
        (d.provenance && d.provenance.options && d.provenance.options.include_psn ? ", PSN trials included" : "") + "</span></li>";
    }).join("") + "</ul>" : '<p class="note">No estimator trained from this study yet.</p>';
  }

  function showParticipant(s) {
    var el = document.getElementById("p-zpd");
    if (!el) return;
    var r = Z.refits.get(pid), f = (s.frozen || {}).psn;
    el.innerHTML = "φ<sub>zpd</sub> estimator: " + (r ? "refitted for this participant, version " + A.esc(r.version) + " · " + link(r.sha256)
      : f ? "the study's (psn version " + A.esc(f.version) + " · " + link(f.sha256) + ")" : "the study's (frozen at the first trial)");
  }

  function show(s) {
    Z.refits = new Map(s.refits.map(function (r) { return [r.participant_id, r]; }));
    document.querySelectorAll("#participants td.zpd").forEach(function (td) {
      td.innerHTML = Z.cell(parseInt(td.parentElement.id.slice(2), 10));
    });
    showTrained(s.trained);
    showNotices(s.notices);
    showParticipant(s);
  }

  function refresh() {
    return A.call("GET", "/api/admin/studies/" + sid + "/estimators" + (pid ? "?participant_id=" + pid : "")).then(show);
  }
  var timer = null;
  root.addEventListener("psn:row", function () {  // a change of one of the study's participants
    if (timer) return;
    timer = setTimeout(function () { timer = null; refresh().catch(function () {}); }, 300);
  });
  setInterval(function () {  // other hosts' refits and failures, and "… ago"
    if (!document.hidden) refresh().catch(function () {});
  }, 15000);
  refresh().catch(function (e) { A.toast(e.message, true); });

  // Train from this study: one key per intent (a double click trains once), renewed once stored.
  var form = document.getElementById("zpd-train");
  if (!form) return;
  var key = A.newKey();
  form.addEventListener("submit", function (ev) {
    ev.preventDefault();
    var button = form.querySelector("button[type=submit]");
    if (button.disabled) return;
    var out = document.getElementById("zpd-train-result");
    var body = { task: document.getElementById("zpd-task").value,
                 include_psn: document.getElementById("zpd-include-psn").checked };
    out.innerHTML = '<p class="note">Training… (cross-validation by participant)</p>';
    A.busy(button, function () {
      return A.call("POST", "/api/admin/studies/" + sid + "/estimators", body, key);
    }).then(function (d) {
      key = A.newKey();
      out.innerHTML = '<p class="ok" id="zpd-stored">Stored ' + A.esc(d.task) + " version " + A.esc(d.version) +
        " (" + link(d.sha256) + "). Choose it when you create a study.</p>" + cardHtml(d);
      A.toast("φ_zpd " + d.task + " version " + d.version + " stored");
      refresh();
    }, function (e) {
      var msg = e.message.charAt(0).toUpperCase() + e.message.slice(1);
      out.innerHTML = '<div class="errors" role="alert" id="zpd-refused"><p>' + A.esc(msg) + "</p></div>";
    });
  });
})();
