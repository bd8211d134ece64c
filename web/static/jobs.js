// The job list, refreshed every two seconds, with the create form and the per-job controls.
// The jobs service decides every transition; its refusals are shown as it gave them, next to
// the form (naming the field) or above the list.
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
    stop: (id) => `Stop job ${id}? It ends normally after the current cycle (Ended).`,
    abort: (id) => `Abort job ${id}? It ends now (Aborted).`,
  };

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
    if (segment in confirmText && !(await ask(confirmText[segment](job.id)))) {
      return;
    }
    try {
      const answer = await page.call("POST", `/api/jobs/${encodeURIComponent(job.id)}/${segment}`, {});
      if (answer.ok) {
        const state = answer.data.job ? ` It is now ${answer.data.job.state}.` : "";
        show("action-result", `${controlText[segment]}: done for job ${job.id}.${state}`);
        shown = "";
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
    const name = element("th", job.name ? `${job.id} (${job.name})` : job.id);
    name.scope = "row";
    const state = cell(job.state, labels.abnormal_job_state.includes(job.state));
    state.className = "job-state";
    const substate = cell(job.substate ?? "—");
    substate.className = "job-substate";
    const runs = cell(`${job.runs_completed} / ${job.runs_planned}`);
    runs.className = "job-runs";
    tr.append(name, cell(String(job.program)), state, substate, runs, cell(`${job.parts_good} / ${job.parts_bad}`));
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

  function render(jobs) {
    const text = JSON.stringify(jobs);
    if (text === shown) {
      return;
    }
    shown = text;
    byId("job-rows").replaceChildren(...jobs.map(row));
    byId("jobs-empty").hidden = jobs.length > 0;
  }

  async function refresh() {
    const answer = await page.call("GET", "/api/jobs");
    if (answer.ok) {
      render(answer.data);
    }
  }

  function refreshSoon() {
    refresh().catch(() => {});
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
      const submit = byId("create-submit");
      submit.disabled = true;
      const id = form.elements.id.value.trim();
      try {
        const answer = await page.call("POST", "/api/jobs", {
          id,
          program: numberOf(form.elements.program.value),
          runs_planned: numberOf(form.elements.runs_planned.value),
          start: form.elements.start.checked,
        });
        if (answer.ok) {
          const job = answer.data.job;
          const started = form.elements.start.checked ? " It waits for an approval on the Approvals page." : "";
          show("create-result", `Job ${id} created${job ? ` (${job.state})` : ""}.${started}`);
          form.reset();
          shown = "";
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

  page.poll("/api/jobs", render);
})();
