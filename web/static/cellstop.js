// The cell Stop in the bar at the top of every page, for operators, supervisors and admins (a
// viewer's page has no button, and then this script does nothing). One press, or F9, sends
// POST /api/cell/stop at once: no dialog, no control seat. It is a normal cycle stop through the
// PLC, not an e-stop. The button says "Stopping…" and then the outcome in words; the line under
// it says what the PLC gateway and the jobs service answered. Every value goes in as textContent.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId } = page;
  const button = byId("cell-stop");
  if (button === null) {
    return;
  }
  const label = byId("cell-stop-text");
  const result = byId("cell-stop-result");
  const READY_TEXT = "Stop cell";
  // The outcome stays on the button this long, then it reads "Stop cell" again; the line under
  // it keeps the last outcome with its time.
  const OUTCOME_SHOWN_MS = 8000;
  // F9, not Shift+Escape: Chrome and Chromium open their task manager on Shift+Escape (on
  // Windows, Linux and ChromeOS) before a page can see it, and a fumbled Escape closes the
  // open dialog instead. F9 is one key, easy with gloves, types nothing, and Chromium, Chrome
  // and Firefox on Linux give it no meaning (Edge's Immersive Reader and Firefox's Reader View
  // on Windows are prevented below). Ignored while the focus is in a field one types in.
  const SHORTCUT = "F9";
  let pressed = 0;
  let resetTimer = null;

  function typingIn(target) {
    if (!(target instanceof Element)) {
      return false;
    }
    return target.closest("input, textarea, select, [contenteditable]") !== null;
  }

  function clock() {
    const now = new Date();
    return [now.getHours(), now.getMinutes(), now.getSeconds()]
      .map((part) => String(part).padStart(2, "0"))
      .join(":");
  }

  function settle(state, word, text) {
    button.dataset.state = state;
    label.textContent = word;
    result.dataset.outcome = state;
    result.textContent = text;
    result.hidden = false;
    clearTimeout(resetTimer);
    resetTimer = setTimeout(() => {
      button.dataset.state = "ready";
      label.textContent = READY_TEXT;
    }, OUTCOME_SHOWN_MS);
  }

  function jobsWords(data) {
    return data.jobs_told
      ? `Jobs service: ${data.jobs_detail}.`
      : `The jobs service was not told: ${data.jobs_detail}.`;
  }

  async function stopCell() {
    const mine = ++pressed;
    clearTimeout(resetTimer);
    // Before anything is awaited, so the press shows at once.
    button.dataset.state = "stopping";
    label.textContent = "Stopping…";
    result.dataset.outcome = "stopping";
    result.textContent = "Stopping the cell…";
    result.hidden = false;
    let answer;
    try {
      answer = await page.call("POST", "/api/cell/stop");
    } catch {
      answer = null;
    }
    if (mine !== pressed) {
      return; // a later press is under way; its answer is the one shown
    }
    const at = clock();
    if (answer === null) {
      settle(
        "failed",
        "Not stopped",
        `${at}: the console cannot be reached. If the robot still moves, use the stop at the cell.`,
      );
    } else if (!answer.ok) {
      settle("failed", "Not stopped", `${at}: ${answer.data.error}`);
    } else if (answer.data.accepted) {
      settle("stopped", "Stopped", `Stopped at ${at}: ${answer.data.detail} ${jobsWords(answer.data)}`);
    } else {
      settle(
        "failed",
        "Not stopped",
        `${at}: the PLC gateway answered ${answer.data.outcome}: ${answer.data.detail} ` +
          "If the robot still moves, use the stop at the cell.",
      );
    }
  }

  button.addEventListener("click", stopCell);
  document.addEventListener("keydown", (event) => {
    if (event.key !== SHORTCUT || event.repeat || event.ctrlKey || event.altKey) {
      return;
    }
    if (event.metaKey || event.shiftKey || typingIn(event.target)) {
      return;
    }
    event.preventDefault();
    stopCell();
  });
  // Fetch the session's CSRF token now, so a press is one request, not two.
  page.csrfToken().catch(() => {});
})();
