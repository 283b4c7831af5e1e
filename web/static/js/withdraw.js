// The participant page's ways out: "Withdraw from the study" (in the header on every step and
// in the drive overlay during a trial), after a confirmation; and a recruitment panel's end
// redirect (completion, screen-out). participant.js calls PsnEnd.init once and PsnEnd.render
// with every state; the server decides everything (server/study/withdrawal.py, recruitment.py).
window.PsnEnd = (function () {
  "use strict";
  const $ = (id) => document.getElementById(id);
  let hooks = null, redirecting = null, busy = false;
  const end = { open: false };  // the confirmation is open: the page counts as not attending

  function init(h) {
    hooks = h;
    for (const id of ["withdraw-open", "hud-withdraw"]) $(id).addEventListener("click", openDialog);
    $("withdraw-cancel").addEventListener("click", closeDialog);
    $("withdraw-confirm").addEventListener("click", confirmWithdraw);
    $("withdraw-dialog").addEventListener("close", () => { if (end.open) closeDialog(); });
  }

  function openDialog() {
    const rule = hooks.state() && hooks.state().withdrawal_data;
    $("withdraw-data").textContent = rule === "delete"
      ? "Everything you have done in this study so far will be deleted."
      : "What you have done so far is kept for the study under your anonymous code, " +
        "as the consent form says.";
    $("withdraw-error").hidden = true;
    end.open = true;
    hooks.pageState();  // at once: a running trial is held (as for an unfocused tab)
    $("withdraw-dialog").showModal();
    $("withdraw-cancel").focus();
  }

  function closeDialog() {
    end.open = false;
    if ($("withdraw-dialog").open) $("withdraw-dialog").close();
    if (document.activeElement) document.activeElement.blur();  // Space must not reopen it
    window.focus();
    hooks.pageState();  // the trial resumes after its countdown
  }

  async function confirmWithdraw() {
    if (busy) return;
    busy = true;
    $("withdraw-confirm").disabled = $("withdraw-cancel").disabled = true;
    $("withdraw-confirm").textContent = "Withdrawing…";
    try {
      const s = await hooks.call("/withdraw", { confirm: true });
      end.open = false;
      $("withdraw-dialog").close();
      hooks.render(s);
    } catch (e) {
      $("withdraw-error").textContent = `${e.message} — please try again.`;
      $("withdraw-error").hidden = false;
    } finally {
      busy = false;
      $("withdraw-confirm").disabled = $("withdraw-cancel").disabled = false;
      $("withdraw-confirm").textContent = "Yes, withdraw";
    }
  }

  // Every state: true when it is the end of the session (withdrawn), which this shows.
  function render(s) {
    const over = !!s.withdrawn || !!s.excluded ||
      (s.system_check_result && s.system_check_result.action === "excluded");
    $("withdraw-open").hidden = over || s.step === "debrief";
    $("hud-withdraw").hidden = over;
    if (s.redirect_url) redirect(s.redirect_url, s.panel, s.redirect_after_s);
    if (!s.withdrawn) return false;
    hooks.stopDriving();
    hooks.show("step-withdrawn");
    $("progress").textContent = "";
    $("withdrawn-text").textContent = s.text;
    $("withdrawn-return").hidden = !s.return_url;
    if (s.return_url) {
      $("withdrawn-return-link").href = s.return_url;
      $("withdrawn-return-link").textContent = `Return to ${s.panel}`;
    }
    hooks.disconnect();  // nothing more to drive or watch
    return true;
  }

  // The panel's completion (or screen-out) URL, after a few seconds to read the page.
  function redirect(url, panel, afterS) {
    if (redirecting === url) return;
    redirecting = url;
    $("panel-name").textContent = panel;
    $("panel-return-link").href = url;
    $("panel-return").hidden = false;
    let left = Math.max(0, Math.round(afterS || 0));
    $("panel-seconds").textContent = left;
    window.psn.redirect = url;
    const tick = () => {
      if (left <= 0) { location.assign(url); return; }
      $("panel-seconds").textContent = left--;
      setTimeout(tick, 1000);
    };
    tick();
  }

  return { init, render, end };
})();
