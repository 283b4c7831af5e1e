// Accounts (admin only): create one with a one-time password; activate / deactivate.
(function () {
  "use strict";
  var A = window.Admin;
  document.getElementById("new-account").addEventListener("submit", function (ev) {
    ev.preventDefault();
    A.call("POST", "/api/admin/accounts", { username: document.getElementById("acct-user").value,
                                            role: document.getElementById("acct-role").value })
      .then(function (a) {
        document.getElementById("acct-result").innerHTML = "Account <strong>" + A.esc(a.username) + "</strong> (" +
          A.esc(a.role) + ") created. One-time password: <code>" + A.esc(a.one_time_password) + "</code>";
      }, function (e) { document.getElementById("acct-result").textContent = e.message; });
  });
  document.querySelectorAll("button.acct-active").forEach(function (b) {
    b.addEventListener("click", function () {
      A.call("POST", "/api/admin/accounts/" + b.dataset.id + "/active", { active: b.dataset.active === "true" })
        .then(function () { location.reload(); }, function (e) { A.toast(e.message, true); });
    });
  });
})();
