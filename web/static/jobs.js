// The job list, live from the `jobs` event, with filters, the create form, the per-job controls
// and a detail view (results, parameters, every state change). The jobs service decides every
// transition; its refusals are shown as they were given, next to the form (naming the field) or
// above the list. Actions that lead to motion say what will happen and ask first. The form offers
// the cell's programs by name (/api/programs), and every program number shown carries its name.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, show, labels } = page;
  const fieldLabels = { id: "Job id", program: "Program", runs_planned: "Runs" };
  const confirmDialog = byId("confirm-dialog");
  let shown = "";

  // Which controls make sense in which state; the jobs service checks again.
  const controlsFor = {
    NotAllowedToStart: ["start", "cancel"],
    AllowedToStart: ["revoke-start", "cancel"],
    Running: ["pause", "stop", "abort"],
    Interrupted: ["resume", "stop", "abort"],
    Ended: ["clear"],
    Aborted: ["clear"],
  };
  const controlText = {
    start: "Start",
    "revoke-start": "Revoke start",
    pause: "Pause",
    resume: "Resume",
    stop: "Stop",
    abort: "Abort",
    cancel: "Cancel",
    clear: "Clear",
  };
  const confirmText = {
    start: (job) =>
      `Start job ${job.id}? It waits for an approval; once a second person approves, the robot ` +
      `runs ${programWords(job.program)} ${job.runs_planned - job.runs_completed} more time(s).`,
    pause: (job) =>
      `Pause job ${job.id}? The robot holds where it is; Resume continues the cycle.`,
    resume: (job) =>
      `Resume job ${job.id}? The robot continues ${programWords(job.program)}; after a safety trip ` +
      "the job first waits for a fresh approval.",
    stop: (job) => `Stop job ${job.id}? The robot stops and the job ends (Ended).`,
    abort: (job) => `Abort job ${job.id}? The robot stops now and the job ends (Aborted).`,
  };
  let jobs = [];
  let detailId = null;
  // The cell's programs, number -> name; empty until /api/programs answers.
  const programNames = new Map();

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

  function ask(text) {
    byId("confirm-text").textContent = text;
    confirmDialog.returnValue = "";
    confirmDialog.showModal();
    return new Promise((resolve) => {
      confirmDialog.addEventListener("close", () => resolve(confirmDialog.returnValue === "yes"), {
        once: true,
      });
    });
  }

  async function control(job, segment) {
    show("action-error", "");
    show("action-result", "");
    if (segment in confirmText && !(await ask(confirmText[segment](job)))) {
      return;
    }
    try {
      const answer = await page.call("POST", `/api/jobs/${encodeURIComponent(job.id)}/${segment}`, {});
      if (answer.ok) {
        const state = answer.data.job ? ` It is now ${answer.data.job.state}.` : "";
        show("action-result", `${controlText[segment]}: done for job ${job.id}.${state}`);
        refreshSoon();
      } else {
        show("action-error", `${controlText[segment]} job ${job.id} refused: ${answer.data.error}`);
      }
    } catch {
      show("action-error", "The console cannot be reached. Try again.");
    }
  }

  function cell(text, abnormal) {
    const td = element("td", text);
    if (abnormal !== undefined) {
      td.dataset.abnormal = String(abnormal);
    }
    return td;
  }

  function row(job) {
    const tr = element("tr");
    tr.dataset.jobId = job.id;
    const name = element("th");
    name.scope = "row";
    const open = element("button", job.name ? `${job.id} (${job.name})` : job.id, "job-open");
    open.type = "button";
    open.title = "Show the job's results and history";
    open.addEventListener("click", () => showDetail(job.id));
    name.append(open);
    const state = cell(job.state, labels.abnormal_job_state.includes(job.state));
    state.className = "job-state";
    const substate = cell(job.substate ?? "—");
    substate.className = "job-substate";
    const runs = cell(`${job.runs_completed} / ${job.runs_planned}`);
    runs.className = "job-runs";
    const program = cell(programLabel(job.program));
    program.className = "job-program";
    tr.append(name, program, state, substate, runs, cell(`${job.parts_good} / ${job.parts_bad}`));
    const actions = element("div", undefined, "actions");
    if (page.canOperate) {
      for (const segment of controlsFor[job.state] ?? []) {
        const button = element("button", controlText[segment], `control control-${segment}`);
        button.type = "button";
        button.dataset.control = segment;
        button.addEventListener("click", () => control(job, segment));
        actions.append(button);
      }
    }
    const actionsCell = element("td");
    actionsCell.append(actions);
    tr.append(actionsCell);
    return tr;
  }

  // The filter: which states, and a part of the id or name.
  const FILTERS = {
    all: () => true,
    open: (job) => !["Ended", "Aborted"].includes(job.state),
    done: (job) => ["Ended", "Aborted"].includes(job.state),
  };

  function visible(job) {
    const which = byId("filter-state").value;
    const text = byId("filter-text").value.trim().toLowerCase();
    const inState = FILTERS[which] ? FILTERS[which](job) : job.state === which;
    const named = text === "" || `${job.id} ${job.name}`.toLowerCase().includes(text);
    return inState && named;
  }

  function render(list) {
    jobs = list;
    const chosen = list.filter(visible);
    const text = JSON.stringify(chosen);
    if (text !== shown) {
      shown = text;
      byId("job-rows").replaceChildren(...chosen.map(row));
    }
    byId("jobs-empty").hidden = list.length > 0;
    byId("jobs-filtered").hidden = list.length === 0 || chosen.length > 0;
    if (detailId !== null) {
      const job = list.find((candidate) => candidate.id === detailId);
      if (job !== undefined && byId("detail").dataset.seen !== JSON.stringify(job)) {
        showDetail(detailId);
      }
    }
  }

  async function refresh() {
    const answer = await page.call("GET", "/api/jobs");
    if (answer.ok) {
      render(answer.data);
    }
  }

  function detailFact(list, label, text) {
    const row = element("div");
    row.append(element("dt", label), element("dd", text));
    list.append(row);
  }

  async function showDetail(id) {
    detailId = id;
    const answer = await page.call("GET", `/api/jobs/${encodeURIComponent(id)}`);
    const detail = byId("detail");
    if (!answer.ok) {
      show("detail-error", answer.data.error);
      return;
    }
    show("detail-error", "");
    const job = answer.data;
    const summary = jobs.find((candidate) => candidate.id === id);
    detail.dataset.seen = summary === undefined ? "" : JSON.stringify(summary);
    detail.dataset.jobId = id;
    byId("detail-title").textContent = `Job ${job.id}${job.name ? ` (${job.name})` : ""}`;
    const facts = byId("detail-facts");
    facts.replaceChildren();
    detailFact(facts, "State", job.substate ? `${job.state} (${job.substate})` : job.state);
    detailFact(facts, "Result", job.result);
    detailFact(facts, "Program", programLabel(job.program));
    detailFact(facts, "Runs", `${job.runs_completed} of ${job.runs_planned}`);
    detailFact(facts, "Parts", `${job.parts_good} good, ${job.parts_bad} bad`);
    detailFact(facts, "Priority", String(job.priority));
    detailFact(facts, "Approval", job.approval_id ?? "—");
    detailFact(facts, "Started", page.localTime(job.started_at));
    detailFact(facts, "Ended", page.localTime(job.ended_at));
    for (const parameter of job.parameters) {
      const unit = parameter.unit ? ` ${parameter.unit}` : "";
      detailFact(facts, `Parameter ${parameter.key}`, `${parameter.value}${unit}`);
    }
    byId("history-rows").replaceChildren(
      ...job.history.map((change) => {
        const tr = element("tr");
        const by = change.by.person ? `${change.by.person} (${change.by.service})` : change.by.service;
        tr.append(
          element("td", page.localTime(change.at)),
          element("td", change.substate ? `${change.state} (${change.substate})` : change.state),
          element("td", change.reason || "—"),
          element("td", by),
        );
        return tr;
      }),
    );
    detail.hidden = false;
  }

  function refreshSoon() {
    refresh().catch(() => {});
  }

  // The picker: a choice to make first, then each program as "2 — palletize".
  function fillPicker(programs) {
    const picker = byId("job-program");
    if (picker === null) {
      return;
    }
    const choose = element("option", "Choose a program");
    choose.value = "";
    picker.replaceChildren(
      choose,
      ...programs.map((program) => {
        const option = element("option", programLabel(program.number));
        option.value = String(program.number);
        return option;
      }),
    );
  }

  async function loadPrograms() {
    const answer = await page.call("GET", "/api/programs");
    if (!answer.ok) {
      const picker = byId("job-program");
      if (picker !== null) {
        const none = element("option", "No programs");
        none.value = "";
        picker.replaceChildren(none);
        show("create-error", `The cell's programs could not be read: ${answer.data.error}`);
      }
      return;
    }
    for (const program of answer.data) {
      programNames.set(program.number, program.name);
    }
    fillPicker(answer.data);
    // Names for what is already listed.
    shown = "";
    render(jobs);
    if (detailId !== null && !byId("detail").hidden) {
      showDetail(detailId);
    }
  }

  // A number field sends a number when it is one, and its text otherwise, so the API names it.
  function numberOf(text) {
    const trimmed = text.trim();
    return /^\d+$/.test(trimmed) ? Number(trimmed) : trimmed;
  }

  function clearFieldErrors(form) {
    for (const name of Object.keys(fieldLabels)) {
      show(`error-${name}`, "");
      form.elements[name].removeAttribute("aria-invalid");
    }
    show("create-error", "");
    show("create-result", "");
  }

  function showFieldError(form, field, error) {
    const label = fieldLabels[field];
    if (label === undefined) {
      show("create-error", field ? `${field}: ${error}` : error);
      return;
    }
    const detail = error.startsWith(`${field}: `) ? error.slice(field.length + 2) : error;
    const text = `${label}: ${detail}`;
    show(`error-${field}`, text);
    show("create-error", text);
    form.elements[field].setAttribute("aria-invalid", "true");
    form.elements[field].focus();
  }

  const form = byId("create-form");
  if (form !== null) {
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      clearFieldErrors(form);
      if (form.elements.program.value === "") {
        showFieldError(form, "program", "choose the program to run");
        return;
      }
      const submit = byId("create-submit");
      submit.disabled = true;
      const id = form.elements.id.value.trim();
      try {
        const answer = await page.call("POST", "/api/jobs", {
          id,
          program: Number(form.elements.program.value),
          runs_planned: numberOf(form.elements.runs_planned.value),
          start: form.elements.start.checked,
        });
        if (answer.ok) {
          const job = answer.data.job;
          const started = form.elements.start.checked ? " It waits for an approval on the Approvals page." : "";
          show("create-result", `Job ${id} created${job ? ` (${job.state})` : ""}.${started}`);
          form.reset();
          refreshSoon();
        } else {
          showFieldError(form, answer.data.field ?? null, answer.data.error);
        }
      } catch {
        show("create-error", "The console cannot be reached. Try again.");
      } finally {
        submit.disabled = false;
      }
    });
  }

  byId("filter-state").addEventListener("change", () => render(jobs));
  byId("filter-text").addEventListener("input", () => render(jobs));
  byId("detail-close").addEventListener("click", () => {
    detailId = null;
    byId("detail").hidden = true;
  });
  page.onEvent("jobs", render);
  refreshSoon(); // the first list at once, before the stream has said anything
  loadPrograms().catch(() => {
    if (form !== null) {
      show("create-error", "The cell's programs could not be read. Reload the page.");
    }
  });
})();
