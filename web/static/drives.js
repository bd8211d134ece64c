// The Drives panel of the overview, live from the `drives` event of the page's stream (pages.js):
// one card per drive with its state in words (colour is only ever added to words), and for those
// who may operate, big Enable / Disable / Fault reset buttons that only ASK: each files an
// approval request that a second person signs on the approvals page. Cards are built once per
// drive and updated in place, so a button being pressed is never replaced under the finger.
// Every value is written with textContent, never as HTML.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, localTime } = page;
  const ACTIONS = [
    ["enable", "Enable", "enable"],
    ["disable", "Disable", "disable"],
    ["fault_reset", "Fault reset", "fault-reset"],
  ];
  const cards = new Map();
  // The drive requests waiting for a signature, from the `approvals` event.
  let pending = [];
  const PENDING_WORDS = {
    drive_enable: "Enable",
    drive_disable: "Disable",
    drive_fault_reset: "Fault reset",
  };
  // Requests on their way, per drive: their buttons stay disabled until the answer.
  const asking = new Set();
  // Per drive, the request this page filed last: {id, label, seen} (seen pending yet).
  const filed = new Map();
  let live = false;

  function setText(node, text) {
    if (node.textContent !== text) {
      node.textContent = text;
    }
  }

  function fact(list, label, key) {
    const row = element("div");
    row.append(element("dt", label));
    const value = element("dd");
    value.dataset.fact = key;
    row.append(value);
    list.append(row);
    return value;
  }

  function buildCard(drive) {
    const card = element("li", undefined, "drive");
    card.dataset.drive = drive.name;
    const head = element("div", undefined, "drive-head");
    head.append(element("h3", `${drive.name} (node ${drive.node_id})`, "drive-name"));
    const condition = element("p", undefined, "drive-condition");
    condition.setAttribute("role", "status");
    head.append(condition);
    card.append(head);
    const facts = element("dl", undefined, "drive-facts");
    const parts = {
      condition,
      nmt: fact(facts, "NMT", "nmt"),
      state: fact(facts, "CiA 402 state", "state"),
      heartbeat: fact(facts, "Heartbeat", "heartbeat"),
      emcy: fact(facts, "Last EMCY", "emcy"),
      statusword: fact(facts, "Statusword", "statusword"),
    };
    card.append(facts);
    parts.problem = element("p", undefined, "drive-problem");
    card.append(parts.problem);
    parts.buttons = new Map();
    if (page.canOperate) {
      const row = element("div", undefined, "drive-actions");
      for (const [action, label, path] of ACTIONS) {
        const button = element("button", label, "drive-action");
        button.type = "button";
        button.dataset.action = action;
        button.addEventListener("click", () => ask(drive.name, action, label, path));
        row.append(button);
        parts.buttons.set(action, button);
      }
      card.append(row);
    }
    parts.pending = element("p", undefined, "drive-pending");
    parts.pending.hidden = true;
    card.append(parts.pending);
    parts.result = element("p", undefined, "drive-result");
    parts.result.setAttribute("role", "status");
    parts.result.hidden = true;
    card.append(parts.result);
    cards.set(drive.name, parts);
    return card;
  }

  function heartbeatWords(drive) {
    if (drive.heartbeat_lost) {
      return "lost";
    }
    if (drive.heartbeat_age_ms === null) {
      return drive.condition === "unknown" ? "unknown" : "never heard";
    }
    return drive.heartbeat_fresh ? `${drive.heartbeat_age_ms} ms ago` : `lost (${drive.heartbeat_age_ms} ms ago)`;
  }

  function emcyWords(emcy) {
    if (emcy === null) {
      return "none";
    }
    const still = emcy.active ? "" : " (reset since)";
    return `${emcy.text}, code ${emcy.code_hex}, at ${localTime(emcy.at)}${still}`;
  }

  function update(drive) {
    const parts = cards.get(drive.name);
    const card = parts.condition.closest("li");
    card.dataset.condition = drive.condition;
    card.dataset.abnormal = String(drive.abnormal);
    setText(parts.condition, drive.condition_text);
    parts.condition.dataset.abnormal = String(drive.abnormal);
    const unknown = drive.condition === "unknown";
    setText(parts.nmt, drive.nmt_text);
    parts.nmt.dataset.abnormal = String(!unknown && drive.nmt !== "operational");
    setText(parts.state, drive.state_text);
    parts.state.dataset.abnormal = String(
      !unknown && ["fault", "fault reaction active", "unknown"].includes(drive.state),
    );
    setText(parts.heartbeat, heartbeatWords(drive));
    parts.heartbeat.dataset.abnormal = String(!unknown && !drive.heartbeat_fresh);
    setText(parts.emcy, emcyWords(drive.last_emcy));
    parts.emcy.dataset.abnormal = String(drive.last_emcy !== null && drive.last_emcy.active);
    setText(parts.statusword, unknown ? "—" : drive.statusword_hex);
    setText(parts.problem, drive.problem);
    parts.problem.hidden = drive.problem === "";
    for (const [action, button] of parts.buttons) {
      const allowed = drive.actions.includes(action);
      button.disabled = !allowed || asking.has(drive.name);
      button.dataset.allowed = String(allowed);
    }
  }

  // Which requests for this drive wait for a second person, so nobody asks twice.
  function showPending() {
    for (const [name, parts] of cards) {
      const waiting = pending.filter((approval) => approval.drive === name);
      const text = waiting
        .map(
          (approval) =>
            `${PENDING_WORDS[approval.action] ?? approval.action} asked by ` +
            `${approval.requested_by} (approval ${approval.id})`,
        )
        .join("; ");
      setText(parts.pending, text ? `Waiting for approval: ${text}` : "");
      parts.pending.hidden = text === "";
      const mine = filed.get(name);
      if (mine === undefined) {
        continue;
      }
      if (waiting.some((approval) => approval.id === mine.id)) {
        mine.seen = true;
      } else if (mine.seen) {
        // Signed, rejected or expired: the drive's state above says what came of it.
        filed.delete(name);
        say(name, `${mine.label} (approval ${mine.id}) no longer waits: see the approvals page for how it was decided.`, false);
      }
    }
  }

  function boardWords(board) {
    if (!board.live) {
      return `Drive state unknown: ${board.detail || "no current drive state from the CANopen gateway"}`;
    }
    const bus = board.bus_up ? "CANopen bus up" : "CANopen bus DOWN";
    return board.detail ? `${bus}: ${board.detail}` : bus;
  }

  function render(board) {
    live = board.live;
    const panel = byId("drives");
    panel.dataset.live = String(board.live);
    const line = byId("drives-board");
    setText(line, boardWords(board));
    line.dataset.abnormal = String(!board.live || !board.bus_up);
    const list = byId("drive-cards");
    const names = board.drives.map((drive) => drive.name);
    if (names.join("\n") !== [...cards.keys()].join("\n")) {
      cards.clear();
      list.replaceChildren(...board.drives.map(buildCard));
    }
    board.drives.forEach(update);
    showPending();
    if (board.drives.length === 0) {
      list.replaceChildren(element("li", "No drives are configured.", "empty"));
    }
  }

  function say(name, text, abnormal) {
    const result = cards.get(name)?.result;
    if (result === undefined) {
      return;
    }
    result.textContent = text;
    result.dataset.abnormal = String(abnormal);
    result.hidden = false;
  }

  async function ask(name, action, label, path) {
    if (!live) {
      say(name, "Drive state unknown: nothing can be asked now.", true);
      return;
    }
    asking.add(name);
    for (const button of cards.get(name).buttons.values()) {
      button.disabled = true;
    }
    try {
      const answer = await page.call("POST", `/api/drives/${encodeURIComponent(name)}/${path}`);
      if (answer.ok) {
        filed.set(name, { id: answer.data.approval_id, label, seen: false });
        say(
          name,
          `${label} asked (approval ${answer.data.approval_id}): waiting for a second person's ` +
            "approval on the approvals page.",
          false,
        );
      } else {
        say(name, `${label} refused: ${answer.data.error}`, true);
      }
    } catch {
      say(name, "The console cannot be reached. Try again.", true);
    } finally {
      asking.delete(name);
    }
  }

  function showUnknown() {
    // The page lost its stream: what it last heard may be wrong by now.
    const line = byId("drives-board");
    byId("drives").dataset.live = "false";
    live = false;
    setText(line, "Drive state unknown: the console has lost its connection");
    line.dataset.abnormal = "true";
    for (const parts of cards.values()) {
      setText(parts.condition, "Drive state unknown");
      parts.condition.dataset.abnormal = "true";
      parts.condition.closest("li").dataset.condition = "unknown";
      for (const button of parts.buttons.values()) {
        button.disabled = true;
      }
    }
  }

  page.onEvent("drives", render);
  page.onEvent("approvals", (list) => {
    pending = list.filter((approval) => approval.drive);
    showPending();
  });
  page.onEvent("connection", showUnknown);
})();
