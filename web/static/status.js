// Keeps the status page live from the `status` event of the page's stream (pages.js). Plain
// script, no dependencies, no build step.
// Every value is written with textContent, never as HTML, so nothing from the server can inject
// markup.
"use strict";

(() => {
  const body = document.body;
  const labels = JSON.parse(document.getElementById("labels").textContent);

  const byId = (id) => document.getElementById(id);

  function setText(id, text) {
    const element = byId(id);
    if (element.textContent !== text) {
      element.textContent = text;
    }
  }

  function setValue(id, text, abnormal) {
    setText(id, text);
    byId(id).dataset.abnormal = String(abnormal);
  }

  function pad(number) {
    return String(number).padStart(2, "0");
  }

  function localTime(iso) {
    if (iso === null) {
      return "—";
    }
    const t = new Date(iso);
    return (
      `${t.getFullYear()}-${pad(t.getMonth() + 1)}-${pad(t.getDate())} ` +
      `${pad(t.getHours())}:${pad(t.getMinutes())}:${pad(t.getSeconds())}`
    );
  }

  function setReasons(items) {
    const list = byId("safety-reasons");
    list.replaceChildren(
      ...items.map(([name, text]) => {
        const item = document.createElement("li");
        item.dataset.reason = name;
        item.textContent = text;
        return item;
      }),
    );
  }

  function render(status) {
    const safety = status.safety;
    // The console's own copy can be out of date (the PLC gateway froze or is restarting):
    // then the state is unknown, which is not the same as a known NOT SAFE.
    byId("safety").dataset.ok = safety.unknown ? "unknown" : String(safety.ok);
    setText("safety-state", safety.unknown ? "UNKNOWN" : safety.ok ? "SAFE" : "NOT SAFE");
    const reasons = safety.reasons.map((name, i) => [
      name,
      safety.reason_texts[i] ?? labels.reason[name] ?? name,
    ]);
    if (safety.detail) {
      reasons.push(["detail", safety.detail]);
    }
    setReasons(reasons);
    setValue(
      "stop-cause",
      labels.stop_cause[safety.stop_cause] ?? safety.stop_cause,
      labels.abnormal_stop_cause.includes(safety.stop_cause),
    );
    setText("safety-revision", String(safety.revision));
    setText("safety-age", `${safety.age_ms} ms`);

    setValue("mode", labels.mode[safety.mode] ?? safety.mode, labels.abnormal_mode.includes(safety.mode));
    const cell = status.cell;
    setValue(
      "robot-mode",
      labels.robot_mode[cell.robot_mode] ?? cell.robot_mode,
      labels.abnormal_robot_mode.includes(cell.robot_mode),
    );
    setText("program", cell.program ? String(cell.program) : "none");
    setText("cycle-count", String(cell.cycle_count));
    setText("parts-good", String(cell.parts_good));
    setText("parts-bad", String(cell.parts_bad));

    const job = status.job;
    byId("job-none").hidden = job !== null;
    byId("job-facts").hidden = job === null;
    if (job !== null) {
      setText("job-id", job.id);
      setText("job-state", job.substate ? `${job.state} (${job.substate})` : job.state);
      setText("job-program", String(job.program));
      setText("job-runs", `${job.runs_completed} of ${job.runs_planned}`);
      setText("job-parts", `${job.parts_good} / ${job.parts_bad}`);
    }

    byId("link").dataset.up = String(status.link.up);
    setValue("link-state", status.link.up ? "Up" : "Down", !status.link.up);
    setText("link-since", localTime(status.link.since));
  }

  function showUnknown() {
    // What the page last heard may be wrong by now, and unknown is unsafe.
    byId("safety").dataset.ok = "unknown";
    setText("safety-state", "UNKNOWN");
    setReasons([["connection_lost", "No live data: the console has lost its connection"]]);
  }

  window.consolePage.onEvent("status", render);
  window.consolePage.onEvent("connection", showUnknown);
})();
