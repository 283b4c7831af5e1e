// Accounts (admin only): create one with a one-time password; activate / deactivate. The table
// is redrawn from the API after each change, so a new account shows at once.
(function () {
  "use strict";
  var A = window.Admin;
  var table = document.getElementById("accounts");
  var self = parseInt(table.dataset.self, 10);
  var form = document.getElementById("new-account");
  var result = document.getElementById("acct-result");
  var key = A.newKey();  // one per account to create: a double submit makes one account

  function rowHtml(a) {
    var button = a.id === self ? "" : '<button class="acct-active" data-id="' + a.id + '" data-active="' +
      (a.active ? "false" : "true") + '">' + (a.active ? "Deactivate" : "Activate") + "</button>";
    return "<td>" + A.esc(a.username) + "</td><td>" + A.esc(a.role) + "</td><td>" + (a.active ? "yes" : "no") +
      "</td><td>" + button + "</td>";
  }

  function load() {
    return A.call("GET", "/api/admin/accounts").then(function (list) {
      var frag = document.createDocumentFragment();
      list.forEach(function (a) {
        var tr = document.createElement("tr");
        tr.id = "acct-" + a.id;
        tr.innerHTML = rowHtml(a);
        frag.appendChild(tr);
      });
      table.tBodies[0].replaceChildren(frag);
    }, function (e) { A.toast(e.message, true); });
  }

  form.addEventListener("submit", function (ev) {
    ev.preventDefault();
    var button = form.querySelector("button[type=submit]");
    if (button.disabled) return;
    var body = { username: document.getElementById("acct-user").value,
                 role: document.getElementById("acct-role").value };
    A.busy(button, function () { return A.call("POST", "/api/admin/accounts", body, key); })
      .then(function (a) {
        key = A.newKey();
        result.innerHTML = "Account <strong>" + A.esc(a.username) + "</strong> (" +
          A.esc(a.role) + ") created. One-time password: <code>" + A.esc(a.one_time_password) + "</code>";
        form.reset();
        load();
      }, function (e) { result.textContent = e.message; });
  });

  table.addEventListener("click", function (ev) {
    var b = ev.target.closest("button.acct-active");
    if (!b || b.disabled) return;
    A.busy(b, function () {
      return A.call("POST", "/api/admin/accounts/" + b.dataset.id + "/active", { active: b.dataset.active === "true" });
    }).then(load, function (e) { A.toast(e.message, true); });
  });
})();
