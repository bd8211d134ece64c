// The alarms page: the active list (live from the "alarms" event, read once on load), every
// action behind one dialog that says what will happen before it is confirmed, the journal search
// with a CSV export of the same filters, and the KPIs drawn as small SVG charts. The alarm service
// decides every action; its refusal is shown next to the list as it gave it.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, show, localTime } = page;
  const labels = JSON.parse(byId("alarm-labels").textContent);
  const canOperate = page.canOperate;
  const canSupervise = page.canSupervise;
  const user = byId("user").textContent;
  const svgNs = "http://www.w3.org/2000/svg";
  const dialog = byId("action-dialog");
  const form = byId("action-form");
  const comment = byId("action-comment");
  const duration = byId("shelve-duration");
  const confirmButton = byId("action-confirm");
  const journalForm = byId("journal-form");
  const dayMs = 24 * 3600 * 1000;
  const bucketMs = 10 * 60 * 1000;
  const floodLevel = 10;
  const journalShown = 500;
  // The KPIs are read again after a change of the list, but not more often than this.
  const kpiPeriodMs = 5000;
  const noActivations = "No activations in the last 24 hours.";
  let shown = "";
  let eventsSeen = 0;
  let pending = null;
  let kpiTimer = null;
  let kpiReadAt = 0;

  function unacknowledged(alarm) {
    return alarm.state === "unack_active" || alarm.state === "returned_unack";
  }

  // Which actions make sense for an alarm, and who may take them; the alarm service checks again.
  const actions = {
    ack: {
      button: "Acknowledge",
      done: "Acknowledged",
      allowed: canOperate,
      applies: unacknowledged,
    },
    silence: {
      button: "Silence",
      done: "Silenced",
      allowed: canOperate,
      applies: (alarm) => unacknowledged(alarm) && !alarm.silenced,
    },
    reset: {
      button: "Reset",
      done: "Reset",
      allowed: canOperate,
      applies: (alarm) => alarm.latched,
    },
    shelve: {
      button: "Shelve…",
      done: "Shelved",
      allowed: canSupervise,
      applies: (alarm) => !alarm.shelved && !alarm.out_of_service,
    },
    unshelve: {
      button: "Unshelve",
      done: "Unshelved",
      allowed: canSupervise,
      applies: (alarm) => alarm.shelved,
    },
  };

  function look(priority) {
    return labels.priority[priority] ?? { number: 9, text: priority, shape: "circle" };
  }

  function stateWords(alarm) {
    if (alarm.out_of_service) {
      return "out of service";
    }
    if (alarm.shelved) {
      return "shelved";
    }
    if (alarm.suppressed) {
      return "suppressed by design";
    }
    return labels.state[alarm.state] ?? alarm.state;
  }

  function priorityCell(priority) {
    const seen = look(priority);
    const td = element("td", undefined, "alarm-priority");
    const shape = element("span", undefined, `priority-shape shape-${seen.shape}`);
    shape.setAttribute("aria-hidden", "true");
    td.append(shape, element("span", seen.text, "priority-text"));
    return td;
  }

  function markers(alarm) {
    const list = element("ul", undefined, "alarm-markers");
    const add = (name, text) => {
      const li = element("li", text, "alarm-marker");
      li.dataset.marker = name;
      list.append(li);
    };
    if (alarm.latched) {
      add("latched", "Latched: needs a reset");
    }
    if (alarm.first_out) {
      add("first-out", "First out");
    }
    if (alarm.chattering) {
      add("chattering", "Chattering");
    }
    if (alarm.shelved) {
      const until = alarm.shelved_until ? `until ${localTime(alarm.shelved_until)}` : "one-shot";
      add("shelved", `Shelved ${until}`);
    }
    if (alarm.silenced && unacknowledged(alarm)) {
      add("silenced", "Silenced");
    }
    if (alarm.suppressed) {
      add("suppressed", "Suppressed in this cell mode");
    }
    if (alarm.out_of_service) {
      add("out-of-service", "Out of service");
    }
    return list;
  }

  function actionButtons(alarm) {
    const td = element("td", undefined, "actions");
    for (const [name, action] of Object.entries(actions)) {
      if (action.allowed && action.applies(alarm)) {
        const button = element("button", action.button);
        button.type = "button";
        button.dataset.action = name;
        button.addEventListener("click", () => openDialog(alarm, name));
        td.append(button);
      }
    }
    // The alarm's text tells the operator to request a fault reset: here it is. It only asks;
    // a second person approves it on the approvals page before the robot's fault is reset.
    if (alarm.key === "robot.fault" && alarm.state !== "returned_unack") {
      const button = element("button", "Request fault reset");
      button.type = "button";
      button.dataset.action = "fault-reset";
      button.addEventListener("click", () => requestFaultReset(button));
      td.append(button);
    }
    return td;
  }

  async function requestFaultReset(button) {
    button.disabled = true;
    show("action-refusal", "");
    try {
      const answer = await page.call("POST", "/api/cell/fault-reset");
      if (answer.ok) {
        show(
          "action-result",
          `Fault reset asked (${answer.data.approval_id}): a second person approves it on the ` +
            "Approvals page, then the robot's fault is reset. A job it stopped needs its own " +
            "approval to resume.",
        );
      } else {
        show("action-refusal", `Fault reset not asked: ${answer.data.error}`);
      }
    } finally {
      button.disabled = false;
    }
  }

  function row(alarm) {
    const tr = element("tr", undefined, "alarm-row");
    tr.dataset.alarmKey = alarm.key;
    tr.dataset.priority = alarm.priority;
    tr.dataset.state = alarm.state;
    tr.dataset.annunciated = String(!alarm.shelved && !alarm.suppressed && !alarm.out_of_service);
    tr.append(priorityCell(alarm.priority));
    const what = element("td", undefined, "alarm-what");
    what.append(element("span", alarm.text, "alarm-text"), element("span", alarm.key, "alarm-key"));
    what.append(markers(alarm));
    tr.append(what);
    tr.append(element("td", stateWords(alarm), "alarm-state"));
    tr.append(element("td", localTime(alarm.since), "alarm-since"));
    tr.append(element("td", alarm.action, "alarm-action"));
    if (canOperate) {
      tr.append(actionButtons(alarm));
    }
    return tr;
  }

  function render(alarms) {
    const text = JSON.stringify(alarms);
    if (text === shown) {
      return;
    }
    shown = text;
    byId("alarm-rows").replaceChildren(...alarms.map(row));
    const waiting = alarms.filter(unacknowledged).length;
    byId("alarms-summary").textContent =
      alarms.length === 0
        ? "No active alarms."
        : `${alarms.length} in the list, ${waiting} unacknowledged. Highest priority first, then oldest.`;
    scheduleKpis();
  }

  // A read answered after a newer event would show an older list; the event wins.
  async function readList() {
    const before = eventsSeen;
    try {
      const answer = await page.call("GET", "/api/alarms");
      if (!answer.ok) {
        show("action-refusal", `The alarm list cannot be read: ${answer.data.error}`);
      } else if (eventsSeen === before) {
        render(answer.data);
      }
    } catch {
      show("action-refusal", "The console cannot be reached. The list is not live.");
    }
  }

  // ------------------------------------------------------------------ the action dialog

  function durationWords() {
    const choice = duration.options[duration.selectedIndex];
    if (Number(duration.value) === 0) {
      return "until it next returns to normal (one-shot)";
    }
    return `for ${choice.textContent}`;
  }

  function resetEffect(alarm) {
    const after =
      alarm.state === "unack_active" ? " and waits for an acknowledgement as returned" : "";
    const refuses =
      "Reset only releases the alarm's latch; it needs the control seat, and the alarm " +
      "service refuses it while the cause is still present.";
    if (alarm.key.startsWith("safety.")) {
      return (
        `${refuses} The alarm clears${after}; the cell still needs the safety reset at the PLC ` +
        "and an approval before it moves."
      );
    }
    return `${refuses} The alarm clears${after}. Nothing at the cell is reset or moved.`;
  }

  // In words, what confirming does.
  function effect(alarm, action) {
    const name = `“${alarm.text}”`;
    switch (action) {
      case "ack":
        if (alarm.state === "returned_unack") {
          return (
            `${name} is acknowledged under your name (${user}). ` +
            "Its condition has already cleared, so it leaves the list."
          );
        }
        return (
          `${name} is acknowledged under your name (${user}) and the horn stops for it. ` +
          "Its cause is not cleared: it stays in the list as acknowledged until the condition " +
          `clears${alarm.latched ? " and it is reset" : ""}.`
        );
      case "silence":
        return (
          `The horn stops for ${name}. ` +
          "It stays unacknowledged; acknowledge it once you have dealt with it."
        );
      case "reset":
        return resetEffect(alarm);
      case "shelve":
        return (
          `${name} is shelved ${durationWords()}: it stays in the list marked shelved but no ` +
          "longer sounds the horn or asks for an acknowledgement, and your reason goes into the " +
          "journal. Its condition is still watched: if the cause is present when the shelve " +
          "ends, it comes back unacknowledged."
        );
      case "unshelve":
        return (
          `The shelve of ${name} ends now. If its cause is still present, it comes back at ` +
          "once: unacknowledged, with the horn."
        );
      default:
        return "";
    }
  }

  function updateEffect() {
    if (pending !== null) {
      byId("action-effect").textContent = effect(pending.alarm, pending.action);
    }
  }

  function openDialog(alarm, action) {
    pending = { alarm, action };
    form.reset();
    show("action-error", "");
    show("action-result", "");
    show("action-refusal", "");
    const shelving = action === "shelve";
    const verb = actions[action].button.replace("…", "");
    byId("shelve-fields").hidden = !shelving;
    comment.required = shelving;
    byId("comment-need").textContent = shelving ? "(required: why it is shelved)" : "(optional)";
    byId("action-title").textContent = `${verb}: ${alarm.text}`;
    byId("action-what").textContent =
      `${look(alarm.priority).text} · ${alarm.key} · ` +
      `${stateWords(alarm)} since ${localTime(alarm.since)}`;
    confirmButton.textContent = `Confirm: ${verb.toLowerCase()}`;
    updateEffect();
    dialog.showModal();
    (shelving ? comment : confirmButton).focus();
  }

  async function take(alarm, action, payload) {
    const verb = actions[action].button.replace("…", "");
    const path = `/api/alarms/${encodeURIComponent(alarm.key)}/${action}`;
    const answer = await page.call("POST", path, payload);
    if (answer.ok) {
      show("action-result", `${actions[action].done} by you: ${alarm.text} (${alarm.key}).`);
      readList();
    } else {
      show("action-refusal", `${verb} “${alarm.text}” refused: ${answer.data.error}`);
    }
  }

  duration.addEventListener("change", updateEffect);
  byId("action-cancel").addEventListener("click", () => {
    pending = null;
    dialog.close();
  });

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    if (pending === null) {
      return;
    }
    const { alarm, action } = pending;
    const payload = { comment: comment.value };
    if (action === "shelve") {
      if (comment.value.trim() === "") {
        show("action-error", "Say why it is shelved: a reason is required.");
        comment.focus();
        return;
      }
      payload.duration_s = Number(duration.value);
    }
    confirmButton.disabled = true;
    try {
      pending = null;
      dialog.close();
      await take(alarm, action, payload);
    } catch {
      show("action-refusal", "The console cannot be reached. Try again.");
    } finally {
      confirmButton.disabled = false;
    }
  });

  // ------------------------------------------------------------------ the journal

  function journalParams() {
    const params = new URLSearchParams();
    for (const [name, id] of [
      ["from", "journal-from"],
      ["to", "journal-to"],
    ]) {
      // datetime-local is local time without a zone; the API wants an instant.
      const value = byId(id).value;
      const at = value === "" ? NaN : new Date(value).getTime();
      if (!Number.isNaN(at)) {
        params.set(name, new Date(at).toISOString());
      }
    }
    const key = byId("journal-key").value.trim();
    if (key !== "") {
      params.set("key", key);
    }
    for (const name of ["priority", "state"]) {
      const value = byId(`journal-${name}`).value;
      if (value !== "") {
        params.set(name, value);
      }
    }
    return params;
  }

  function withQuery(path, params) {
    const query = params.toString();
    return query === "" ? path : `${path}?${query}`;
  }

  function updateCsvLink() {
    byId("journal-csv").href = withQuery("/api/alarms/journal.csv", journalParams());
  }

  function journalRow(entry) {
    const tr = element("tr", undefined, "journal-row");
    tr.dataset.alarmKey = entry.key;
    tr.dataset.event = entry.event;
    tr.append(element("td", localTime(entry.at), "journal-at"));
    tr.append(element("td", entry.key, "journal-key"));
    tr.append(priorityCell(entry.priority));
    tr.append(element("td", labels.event[entry.event] ?? entry.event, "journal-event"));
    tr.append(element("td", labels.state[entry.state] ?? entry.state, "journal-state"));
    tr.append(element("td", entry.value, "journal-value"));
    tr.append(element("td", entry.person === "" ? "—" : entry.person, "journal-person"));
    tr.append(element("td", entry.comment, "journal-comment"));
    return tr;
  }

  async function searchJournal() {
    show("journal-error", "");
    const params = journalParams();
    params.set("limit", String(journalShown));
    try {
      const answer = await page.call("GET", withQuery("/api/alarms/journal", params));
      if (!answer.ok) {
        show("journal-error", `The search was refused: ${answer.data.error}`);
        return;
      }
      // The API answers oldest first; a person reading it wants the latest on top.
      const entries = [...answer.data].reverse();
      byId("journal-rows").replaceChildren(...entries.map(journalRow));
      const more =
        entries.length === journalShown
          ? ` (the newest ${journalShown}; export the CSV for all)`
          : "";
      show(
        "journal-summary",
        entries.length === 0
          ? "No journal entries match."
          : `${entries.length} entries, newest first${more}.`,
      );
    } catch {
      show("journal-error", "The console cannot be reached. Try again.");
    }
  }

  journalForm.addEventListener("input", updateCsvLink);
  journalForm.addEventListener("change", updateCsvLink);
  journalForm.addEventListener("submit", (event) => {
    event.preventDefault();
    updateCsvLink();
    searchJournal();
  });

  // ------------------------------------------------------------------ the KPIs

  function svg(tag, attributes, className) {
    const made = document.createElementNS(svgNs, tag);
    for (const [name, value] of Object.entries(attributes)) {
      made.setAttribute(name, String(value));
    }
    if (className !== undefined) {
      made.setAttribute("class", className);
    }
    return made;
  }

  function svgText(text, attributes, className) {
    const made = svg("text", attributes, className);
    made.textContent = text;
    return made;
  }

  function chart(width, height, description) {
    const made = svg("svg", { viewBox: `0 0 ${width} ${height}`, role: "img" }, "chart");
    made.setAttribute("aria-label", description);
    return made;
  }

  function seconds(value) {
    if (value < 60) {
      return `${value.toFixed(1)} s`;
    }
    if (value < 3600) {
      return `${Math.floor(value / 60)} min ${Math.round(value % 60)} s`;
    }
    return `${Math.floor(value / 3600)} h ${Math.round((value % 3600) / 60)} min`;
  }

  function numbers(kpis) {
    const list = byId("kpi-numbers");
    const facts = [
      ["Activations", String(kpis.activations), false],
      ["Alarms per 10 min (average)", kpis.alarms_per_10min.toFixed(2), false],
      [
        "Time in flood",
        `${seconds(kpis.flood_time_s)} (${kpis.flood_time_pct.toFixed(1)} %)`,
        kpis.flood_time_s > 0,
      ],
      ["Acknowledgements", String(kpis.acks), false],
      ["Ack latency, median", seconds(kpis.ack_latency_median_s), false],
      ["Ack latency, 95th percentile", seconds(kpis.ack_latency_p95_s), false],
      ["Chattering alarms", String(kpis.chattering), kpis.chattering > 0],
      ["Stale alarms (active over 24 h)", String(kpis.stale), kpis.stale > 0],
    ];
    list.replaceChildren(
      ...facts.map(([label, value, abnormal]) => {
        const item = element("div");
        const dd = element("dd", value);
        dd.dataset.abnormal = String(abnormal);
        item.append(element("dt", label), dd);
        return item;
      }),
    );
  }

  function rateChart(activations, fromMs) {
    const buckets = new Array(dayMs / bucketMs).fill(0);
    for (const at of activations) {
      const index = Math.floor((at - fromMs) / bucketMs);
      if (index >= 0 && index < buckets.length) {
        buckets[index] += 1;
      }
    }
    const width = 720;
    const height = 170;
    const left = 34;
    const top = 10;
    const plotHeight = 130;
    const step = (width - left - 4) / buckets.length;
    const most = Math.max(floodLevel + 2, ...buckets);
    const y = (count) => top + plotHeight - (plotHeight * count) / most;
    const made = chart(
      width,
      height,
      `Alarms per 10 minutes over the last 24 hours; the most in one is ${Math.max(...buckets)}.`,
    );
    buckets.forEach((count, index) => {
      if (count === 0) {
        return;
      }
      const box = {
        x: left + index * step,
        y: y(count),
        width: Math.max(step - 1, 1),
        height: y(0) - y(count),
      };
      const bar = svg("rect", box, count >= floodLevel ? "bar bar-flood" : "bar");
      const start = new Date(fromMs + index * bucketMs).toISOString();
      const title = svg("title", {});
      title.textContent = `${localTime(start)}: ${count} ${count === 1 ? "alarm" : "alarms"}`;
      bar.append(title);
      made.append(bar);
    });
    made.append(svg("line", { x1: left, y1: y(0), x2: width - 4, y2: y(0) }, "axis"));
    made.append(svg("line", { x1: left, y1: y(floodLevel), x2: width - 4, y2: y(floodLevel) }, "flood-line"));
    const axisLabel = (count) => ({ x: left - 6, y: y(count) + 5, "text-anchor": "end" });
    made.append(svgText(String(floodLevel), axisLabel(floodLevel), "chart-label"));
    made.append(svgText("0", axisLabel(0), "chart-label"));
    made.append(svgText("24 h ago", { x: left, y: height - 8 }, "chart-label"));
    made.append(svgText("now", { x: width - 4, y: height - 8, "text-anchor": "end" }, "chart-label"));
    byId("kpi-rate").replaceChildren(made);
  }

  // Horizontal bars, one row per item: its words, the bar, the count.
  function barList(container, rows, description, empty) {
    const total = rows.reduce((sum, item) => sum + item.count, 0);
    if (total === 0) {
      byId(container).replaceChildren(element("p", empty, "empty"));
      return;
    }
    const width = 720;
    const rowHeight = 30;
    const labelWidth = 260;
    const barSpace = width - labelWidth - 110;
    const most = Math.max(...rows.map((item) => item.count));
    const made = chart(width, rows.length * rowHeight + 4, description);
    rows.forEach((item, index) => {
      const y = index * rowHeight + 4;
      made.append(svgText(item.label, { x: 0, y: y + 19 }, "chart-label"));
      const length = item.count === 0 ? 0 : Math.max(2, (barSpace * item.count) / most);
      if (length > 0) {
        const bar = svg("rect", { x: labelWidth, y: y + 4, width: length, height: rowHeight - 10 }, "bar");
        bar.dataset.key = item.key;
        made.append(bar);
      }
      const share = Math.round((100 * item.count) / total);
      const where = { x: labelWidth + length + 8, y: y + 19 };
      made.append(svgText(`${item.count} (${share} %)`, where, "chart-label"));
    });
    byId(container).replaceChildren(made);
  }

  function priorityChart(distribution) {
    const rows = distribution
      .map((item) => ({ ...item, label: look(item.key).text, number: look(item.key).number }))
      .sort((a, b) => a.number - b.number);
    barList("kpi-priority", rows, "Activations by priority over the last 24 hours.", noActivations);
  }

  function topChart(topTen) {
    const rows = topTen.map((item) => ({ key: item.key, label: item.key, count: item.count }));
    const description = "The ten alarms that went active most often in the last 24 hours.";
    barList("kpi-top", rows, description, noActivations);
  }

  async function readKpis() {
    const toMs = Date.now();
    const fromMs = toMs - dayMs;
    const span = new URLSearchParams({
      from: new Date(fromMs).toISOString(),
      to: new Date(toMs).toISOString(),
    });
    const rows = new URLSearchParams(span);
    rows.set("limit", "10000");
    try {
      const [kpis, journal] = await Promise.all([
        page.call("GET", withQuery("/api/alarms/kpis", span)),
        page.call("GET", withQuery("/api/alarms/journal", rows)),
      ]);
      if (!kpis.ok || !journal.ok) {
        show("kpi-error", `The KPIs cannot be read: ${(kpis.ok ? journal : kpis).data.error}`);
        return;
      }
      show("kpi-error", "");
      numbers(kpis.data);
      const activations = journal.data
        .filter((entry) => entry.event === "activate")
        .map((entry) => new Date(entry.at).getTime());
      rateChart(activations, fromMs);
      priorityChart(kpis.data.priority_distribution);
      topChart(kpis.data.top_ten);
    } catch {
      show("kpi-error", "The console cannot be reached; the KPIs are not up to date.");
    }
  }

  function scheduleKpis() {
    if (kpiTimer !== null) {
      return;
    }
    const wait = Math.max(0, kpiReadAt + kpiPeriodMs - Date.now());
    kpiTimer = setTimeout(async () => {
      kpiTimer = null;
      kpiReadAt = Date.now();
      await readKpis();
    }, wait);
  }

  page.onEvent("alarms", (alarms) => {
    eventsSeen += 1;
    render(alarms);
  });
  readList();
  updateCsvLink();
  searchJournal();
  scheduleKpis();
})();
