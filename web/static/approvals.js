// The approvals queue, live from the `approvals` event, signed through a single dialog that says
// what will happen before it is confirmed; and the cycle leases in force, live from `leases`, which
// a supervisor may revoke with a password and a reason. The approval service decides; its refusal
// (four-eyes, password, role, safety, expiry) is shown as it gave it. Approving needs the control
// seat; the dialog says so before the password is typed. Programs are named as well as numbered
// (/api/programs), and each lease shows the time it has left, counting down in the browser from
// its `expires_at` (which already leaves time held out), or "held" while the lease is held.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, show, localTime, labels } = page;
  const dialog = byId("sign-dialog");
  const form = byId("sign-form");
  const password = byId("sign-password");
  const comment = byId("sign-comment");
  const confirm = byId("sign-confirm");
  let shown = "";
  let current = null;
  // The cell's programs, number -> name; empty until /api/programs answers.
  const programNames = new Map();
  let approvals = [];
  let leases = [];

  // "2 — palletize" in lists and facts; the bare number for a program the cell does not list.
  function programLabel(number) {
    const name = programNames.get(number);
    return name === undefined ? String(number) : `${number} — ${name}`;
  }

  // "program 2 (palletize)" inside a sentence.
  function programWords(number) {
    const name = programNames.get(number);
    return name === undefined ? `program ${number}` : `program ${number} (${name})`;
  }

  function atStart(text) {
    return text.charAt(0).toUpperCase() + text.slice(1);
  }

  function times(n) {
    return n === 1 ? "1 time" : `${n} times`;
  }

  function safetyWords(seen) {
    if (seen.ok) {
      return "Safe";
    }
    const reasons = seen.reasons.map((name) => labels.reason[name] ?? name);
    return reasons.length > 0 ? `Not safe: ${reasons.join("; ")}` : "Not safe";
  }

  // What a request is about: its job, or the drive a drive action commands.
  function subject(approval) {
    return approval.drive ? `drive ${approval.drive}` : `job ${approval.job_id}`;
  }

  function actionText(approval) {
    return labels.action[approval.action] ?? approval.action;
  }

  // In words, what approving executes.
  function approveEffect(approval) {
    const job = approval.job_id;
    switch (approval.action) {
      case "run_program":
        return `${atStart(programWords(approval.program))} will be selected and run ${times(approval.runs)} (job ${job}).`;
      case "resume_after_trip":
        return `Job ${job} will resume ${programWords(approval.program)} after the safety trip.`;
      case "fault_reset":
        return (
          "The robot controller's fault will be reset (FAULT_RESET). Nothing moves, and no " +
          "safety stop is reset: that takes the reset button at the cell."
        );
      case "drive_enable":
        return (
          `Drive ${approval.drive} will be brought to Operation enabled (CiA 402): it may then ` +
          "move when the cell commands it."
        );
      case "drive_disable":
        return `Drive ${approval.drive} will be switched off (disable voltage): it cannot move.`;
      case "drive_fault_reset":
        return (
          `The fault of drive ${approval.drive} will be reset (and a latched heartbeat loss ` +
          "cleared). Nothing moves, and no safety stop is reset."
        );
      default:
        return `${actionText(approval)} will be carried out (job ${job}).`;
    }
  }

  function meaning() {
    return form.elements.meaning.value;
  }

  function effect() {
    if (current === null) {
      return "";
    }
    if (meaning() === "reject") {
      return `The request will be rejected: nothing is executed, and your comment says why. (${actionText(current)}, ${subject(current)})`;
    }
    const warning = current.safety_now.ok
      ? ""
      : " The cell is not safe now, so the approval service will refuse it.";
    return approveEffect(current) + warning;
  }

  function updateDialog() {
    const rejecting = meaning() === "reject";
    comment.required = rejecting;
    byId("comment-need").textContent = rejecting ? "(required to reject)" : "(optional)";
    confirm.textContent = rejecting ? "Confirm: reject" : "Confirm: approve";
    byId("sign-effect").textContent = effect();
  }

  function fact(list, label, text, abnormal) {
    const row = element("div");
    row.append(element("dt", label));
    const value = element("dd", text);
    if (abnormal !== undefined) {
      value.dataset.abnormal = String(abnormal);
    }
    row.append(value);
    list.append(row);
  }

  function item(approval) {
    const li = element("li", undefined, "item");
    li.dataset.approvalId = approval.id;
    li.dataset.jobId = approval.job_id;
    li.dataset.drive = approval.drive ?? "";
    const forJob = approval.job_id
      ? ` · job ${approval.job_id}`
      : approval.drive
        ? ` · ${approval.drive}`
        : "";
    li.append(element("h3", `${actionText(approval)}${forJob}`));
    const facts = element("dl", undefined, "item-facts");
    if (approval.drive) {
      fact(facts, "Drive", approval.drive);
    } else if (approval.action !== "fault_reset") {
      fact(facts, "Program", programLabel(approval.program));
      fact(facts, "Runs", String(approval.runs));
    }
    fact(facts, "Asked by", `${approval.requested_by} (via ${approval.requested_via})`);
    fact(facts, "Asked at", localTime(approval.requested_at));
    fact(facts, "Expires", localTime(approval.expires_at));
    fact(facts, "Safety when asked", safetyWords(approval.safety_then), !approval.safety_then.ok);
    fact(facts, "Safety now", safetyWords(approval.safety_now), !approval.safety_now.ok);
    li.append(facts);
    if (page.canOperate) {
      const button = element("button", "Approve or reject…", "sign-open");
      button.type = "button";
      button.addEventListener("click", () => openDialog(approval));
      li.append(button);
    }
    return li;
  }

  function render(list) {
    approvals = list;
    const text = JSON.stringify(list);
    if (text === shown) {
      return;
    }
    shown = text;
    byId("approvals").replaceChildren(...list.map(item));
    byId("queue-empty").hidden = list.length > 0;
  }

  function openDialog(approval) {
    current = approval;
    form.reset();
    show("sign-error", "");
    show(
      "sign-seat",
      seatIsMine
        ? ""
        : "You do not have control of the cell: to approve, take control first (top of the page).",
    );
    describeDialog();
    dialog.showModal();
    password.focus();
  }

  // What the open dialog says about the request (again once the program names are known).
  function describeDialog() {
    if (current === null) {
      return;
    }
    byId("sign-what").textContent = current.drive
      ? `${actionText(current)} · drive ${current.drive} · asked by ${current.requested_by}`
      : current.action === "fault_reset"
        ? `${actionText(current)} · asked by ${current.requested_by}`
        : `${actionText(current)} · job ${current.job_id} · program ` +
          `${programLabel(current.program)}, ${times(current.runs)} · asked by ` +
          `${current.requested_by}`;
    byId("sign-safety").textContent = `Safety now: ${safetyWords(current.safety_now)}`;
    updateDialog();
  }

  form.addEventListener("change", updateDialog);
  byId("sign-cancel").addEventListener("click", () => dialog.close());

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    if (current === null) {
      return;
    }
    const chosen = meaning();
    if (chosen === "reject" && comment.value.trim() === "") {
      show("sign-error", "A comment is required to reject: say why.");
      comment.focus();
      return;
    }
    const approval = current;
    const told = effect();
    show("sign-error", "");
    confirm.disabled = true;
    try {
      const answer = await page.call("POST", `/api/approvals/${encodeURIComponent(approval.id)}/${chosen}`, {
        password: password.value,
        comment: comment.value,
      });
      if (!answer.ok) {
        show("sign-error", `Refused: ${answer.data.error}`);
        password.value = "";
        password.focus();
        return;
      }
      dialog.close();
      current = null;
      const record = answer.data;
      const outcome =
        chosen === "approve" ? `Approved by you: ${told}` : `Rejected by you (${subject(approval)}).`;
      const reason = record.reason ? ` ${record.reason}` : "";
      show("sign-result", `${outcome} The request is now ${record.state}.${reason}`);
    } catch {
      show("sign-error", "The console cannot be reached. Try again.");
    } finally {
      confirm.disabled = false;
    }
  });

  // Leases in force, with revoke for supervisors.
  const revokeDialog = byId("revoke-dialog");
  const revokeForm = byId("revoke-form");
  let revoking = null;
  let seatIsMine = false;

  // "1 h 2 min", "2 min 5 s", "45 s".
  function duration(totalS) {
    const s = Math.max(0, Math.floor(totalS));
    const hours = Math.floor(s / 3600);
    const minutes = Math.floor((s % 3600) / 60);
    const seconds = s % 60;
    if (hours > 0) {
      return `${hours} h ${minutes} min`;
    }
    return minutes > 0 ? `${minutes} min ${seconds} s` : `${seconds} s`;
  }

  // What a lease has left, as of now: its expiry minus now; held, the lifetime stands still.
  function timeLeft(lease) {
    if (lease.expires_at === null) {
      return "—";
    }
    const leftS = (Date.parse(lease.expires_at) - Date.now()) / 1000;
    if (lease.held) {
      return `held (${duration(leftS)} left once resumed)`;
    }
    return leftS > 0 ? duration(leftS) : "expiring now";
  }

  // Only the words change each second; the items (and their buttons) stay as they are.
  function tickLeases() {
    for (const lease of leases) {
      const shownLeft = document.querySelector(`li[data-lease-id="${CSS.escape(lease.id)}"] .lease-left`);
      if (shownLeft !== null) {
        shownLeft.textContent = timeLeft(lease);
        shownLeft.dataset.held = String(lease.held);
      }
    }
  }

  function leaseItem(lease) {
    const li = element("li", undefined, "item");
    li.dataset.leaseId = lease.id;
    li.append(element("h3", `Lease ${lease.id} · program ${programLabel(lease.program)}`));
    const facts = element("dl", undefined, "item-facts");
    fact(facts, "Cycles allowed", String(lease.cycles_allowed));
    fact(facts, "Approval", lease.approval_id);
    // "Holder", not "Held by": "held" is what a paused cycle is.
    fact(facts, "Holder", lease.holder);
    const left = element("div");
    left.append(element("dt", "Time left"), element("dd", timeLeft(lease), "lease-left"));
    facts.append(left);
    li.append(facts);
    if (page.canSupervise) {
      const button = element("button", "Revoke…", "revoke-open");
      button.type = "button";
      button.addEventListener("click", () => {
        revoking = lease;
        revokeForm.reset();
        show("revoke-error", "");
        byId("revoke-what").textContent =
          `Lease ${lease.id}: program ${programLabel(lease.program)}, up to ${times(lease.cycles_allowed)}. ` +
          "Revoking stops the robot's cycle if one is running; no further cycle runs under " +
          "this lease, and the job needs a new approval to continue.";
        revokeDialog.showModal();
        byId("revoke-password").focus();
      });
      li.append(button);
    }
    return li;
  }

  let leasesShown = "";

  function renderLeases(list) {
    leases = list;
    // A held lease's expiry moves on with every reading; that alone is no reason to rebuild.
    const text = JSON.stringify(list.map((lease) => ({ ...lease, expires_at: null })));
    if (text !== leasesShown) {
      leasesShown = text;
      byId("leases").replaceChildren(...list.map(leaseItem));
      byId("leases-empty").hidden = list.length > 0;
    }
    tickLeases();
  }

  // Names for what is listed already.
  function programsKnown() {
    shown = "";
    leasesShown = "";
    render(approvals);
    renderLeases(leases);
    describeDialog();
  }

  byId("revoke-cancel").addEventListener("click", () => revokeDialog.close());
  revokeForm.addEventListener("submit", async (event) => {
    event.preventDefault();
    if (revoking === null) {
      return;
    }
    const reason = byId("revoke-comment").value;
    if (reason.trim() === "") {
      show("revoke-error", "Say why the lease is revoked.");
      return;
    }
    const lease = revoking;
    const answer = await page.call("POST", `/api/leases/${encodeURIComponent(lease.id)}/revoke`, {
      password: byId("revoke-password").value,
      comment: reason,
    });
    if (!answer.ok) {
      show("revoke-error", `Refused: ${answer.data.error}`);
      return;
    }
    revokeDialog.close();
    revoking = null;
    show("sign-result", `Lease ${lease.id} revoked by you: ${answer.data.reason}`);
  });

  page.onEvent("approvals", render);
  page.onEvent("leases", renderLeases);
  window.setInterval(tickLeases, 1000);
  page
    .call("GET", "/api/programs")
    .then((answer) => {
      if (answer.ok) {
        for (const program of answer.data) {
          programNames.set(program.number, program.name);
        }
        programsKnown();
      }
    })
    .catch(() => {});
  // The first lists at once, before the stream has said anything.
  page
    .call("GET", "/api/approvals?state=pending")
    .then((answer) => answer.ok && render(answer.data))
    .catch(() => {});
  page
    .call("GET", "/api/leases")
    .then((answer) => answer.ok && renderLeases(answer.data))
    .catch(() => {});
  page.onEvent("seat", (seat) => {
    seatIsMine = seat.holder !== null && seat.holder.session === page.sessionTag;
  });
})();
