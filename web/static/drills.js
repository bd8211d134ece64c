// The drills page (supervisors and admins, --sim only): the drill library with Run and Run all,
// the run's steps as they happen (one event stream per run, relaying the runner's progress
// lines), then the verdict and the report. The launcher runs the drills; this page only names
// them.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, show, call } = page;
  const rows = byId("drill-rows");
  const runAll = byId("run-all");
  const runSection = byId("drill-run");
  const runDrills = byId("run-drills");
  const cancel = byId("run-cancel");
  const links = byId("run-links");
  const outcomeText = {
    passed: "PASSED",
    failed: "FAILED",
    error: "ERROR",
    done: "done",
    skipped: "skipped",
  };
  let library = [];
  let source = null; // the EventSource of the run followed
  let runId = null;
  let running = false;
  let stopping = false; // this page asked for the run to stop
  const drillItems = new Map(); // drill name -> {item, state, steps}

  function setRunning(value) {
    running = value;
    runAll.disabled = value || library.length === 0;
    for (const button of rows.querySelectorAll("button")) {
      button.disabled = value;
    }
    cancel.hidden = !value;
  }

  function renderLibrary() {
    rows.replaceChildren();
    if (library.length === 0) {
      const row = element("tr");
      const cell = element("td", "The drill library is empty.");
      cell.colSpan = 3;
      row.append(cell);
      rows.append(row);
    }
    for (const drill of library) {
      const row = element("tr");
      row.dataset.drill = drill.name;
      row.append(element("th", drill.name), element("td", drill.description));
      const button = element("button", "Run");
      button.type = "button";
      button.setAttribute("aria-label", `Run ${drill.name}`);
      button.addEventListener("click", () => start([drill.name]));
      const cell = element("td");
      cell.append(button);
      row.append(cell);
      rows.append(row);
    }
    setRunning(running);
  }

  async function start(names) {
    show("drills-error", "");
    setRunning(true);
    const answer = await call("POST", "/api/drills/runs", { drills: names });
    if (!answer.ok) {
      show("drills-error", `Not started: ${answer.data.error}`);
      setRunning(false);
      if (answer.status === 409) {
        followCurrent();
      }
      return;
    }
    follow(answer.data.id, names);
  }

  function follow(id, names) {
    if (source !== null) {
      source.close();
    }
    runId = id;
    drillItems.clear();
    runDrills.replaceChildren();
    links.hidden = true;
    delete byId("run-state").dataset.abnormal;
    runSection.hidden = false;
    byId("run-title").textContent = id;
    stopping = false;
    show("run-state", `Starting ${names.length === 1 ? names[0] : `${names.length} drills`}…`);
    setRunning(true);
    source = new EventSource(`/api/drills/runs/${encodeURIComponent(id)}/events`);
    source.addEventListener("progress", (event) => onLine(JSON.parse(event.data)));
    source.addEventListener("finished", (event) => onFinished(JSON.parse(event.data)));
    source.addEventListener("dropped", (event) => {
      const { dropped } = JSON.parse(event.data);
      show("run-state", `${dropped} older progress lines are no longer kept; the report has them all.`);
    });
    source.addEventListener("session-ended", () => window.location.assign("/login"));
    source.addEventListener("error", () => {
      if (source !== null && source.readyState === EventSource.CLOSED) {
        show("run-state", "The live view of the run was lost; reload the page to follow it again.");
      }
    });
  }

  function drillItem(name) {
    let entry = drillItems.get(name);
    if (entry === undefined) {
      const item = element("li", undefined, "run-drill");
      item.dataset.drill = name;
      const head = element("h3", name);
      const state = element("p", "running…", "drill-state");
      state.dataset.outcome = "running";
      const steps = element("ol", undefined, "drill-steps");
      item.append(head, state, steps);
      runDrills.append(item);
      entry = { item, state, steps };
      drillItems.set(name, entry);
    }
    return entry;
  }

  function markOutcome(node, outcome) {
    node.dataset.outcome = outcome;
    node.dataset.abnormal = String(outcome === "failed" || outcome === "error");
  }

  function stepText(line) {
    const parts = [`${line.summary}`];
    if (line.reaction_ms !== null && line.reaction_ms !== undefined) {
      const limit = line.limit_ms === null || line.limit_ms === undefined ? "" : ` (limit ${line.limit_ms} ms)`;
      parts.push(`reacted in ${Math.round(line.reaction_ms)} ms${limit}`);
    }
    return parts.join(" — ");
  }

  function onLine(line) {
    switch (line.event) {
      case "run-start":
        show("run-state", `Running ${line.drills.length === 1 ? line.drills[0] : `${line.drills.length} drills`}…`);
        break;
      case "drill-start":
        drillItem(line.drill);
        break;
      case "step": {
        const entry = drillItem(line.drill);
        const item = element("li", undefined, "drill-step");
        item.dataset.index = String(line.index);
        const outcome = element("span", outcomeText[line.outcome] || line.outcome, "step-outcome");
        markOutcome(outcome, line.outcome);
        item.append(outcome, element("span", stepText(line), "step-text"));
        // A passed step's message repeats its reaction; a failure's says what was seen instead.
        if (line.message && !["passed", "done"].includes(line.outcome)) {
          item.append(element("p", line.message, "step-message"));
        }
        entry.steps.append(item);
        break;
      }
      case "drill-end": {
        const entry = drillItem(line.drill);
        const seconds = (line.duration_ms / 1000).toFixed(1);
        entry.state.textContent = `${outcomeText[line.outcome] || line.outcome} in ${seconds} s` +
          (line.message ? `: ${line.message}` : "");
        markOutcome(entry.state, line.outcome);
        break;
      }
      case "run-end":
        show("run-state", line.passed ? "Run PASSED: every drill passed." : "Run FAILED: not every drill passed.");
        byId("run-state").dataset.abnormal = String(!line.passed);
        break;
      default:
        break;
    }
  }

  function onFinished(end) {
    if (source !== null) {
      source.close();
      source = null;
    }
    if (byId("run-state").dataset.abnormal === undefined) {
      // No run-end line: the runner was stopped or failed before it could say.
      show(
        "run-state",
        stopping
          ? "The run was stopped before its end: no verdict."
          : `The run ended without a verdict (exit status ${end.exit_code}).`,
      );
      byId("run-state").dataset.abnormal = "true";
    }
    const base = `/api/drills/runs/${encodeURIComponent(runId)}`;
    byId("report-open").href = `${base}/report`;
    byId("report-json").href = `${base}/report.json`;
    byId("report-junit").href = `${base}/junit.xml`;
    links.hidden = false;
    setRunning(false);
  }

  async function followCurrent() {
    const answer = await call("GET", "/api/drills/current");
    if (answer.ok && answer.data.id !== null && (answer.data.running || runId === null)) {
      follow(answer.data.id, answer.data.drills);
    }
  }

  cancel.addEventListener("click", async () => {
    if (runId === null) {
      return;
    }
    cancel.disabled = true;
    stopping = true;
    const answer = await call("POST", `/api/drills/runs/${encodeURIComponent(runId)}/cancel`);
    cancel.disabled = false;
    if (!answer.ok) {
      show("drills-error", `Not stopped: ${answer.data.error}`);
    }
  });
  runAll.addEventListener("click", () => start(library.map((drill) => drill.name)));

  async function load() {
    const answer = await call("GET", "/api/drills");
    if (!answer.ok) {
      show("drills-error", `The drill library could not be read: ${answer.data.error}`);
      return;
    }
    library = answer.data;
    renderLibrary();
    await followCurrent();
  }

  load();
})();
