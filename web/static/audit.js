// The audit page: search the ledger with the form's filters, page back with "Older" (`to` = the
// time of the oldest entry shown), verify the chain and export the current search. The ledger
// service answers every question; this script only asks and shows, always with textContent.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, show, localTime } = page;
  const pageSize = 50;
  const fieldLabels = { from: "From", to: "Before", person: "Person", action: "Action", source: "Service" };
  const form = byId("audit-form");
  let filters = new URLSearchParams();
  let olderThan = null;

  // The form's filters as the API takes them; a datetime-local value is the panel's local time.
  function filtersOf() {
    const params = new URLSearchParams();
    for (const name of ["from", "to"]) {
      const value = form.elements[name].value;
      if (value !== "") {
        const moment = new Date(value);
        params.set(name, Number.isNaN(moment.getTime()) ? value : moment.toISOString());
      }
    }
    for (const name of ["person", "action", "source"]) {
      const value = form.elements[name].value.trim();
      if (value !== "") {
        params.set(name, value);
      }
    }
    return params;
  }

  function clearErrors() {
    for (const name of Object.keys(fieldLabels)) {
      show(`error-${name}`, "");
      form.elements[name].removeAttribute("aria-invalid");
    }
    show("audit-error", "");
  }

  function showError(field, error) {
    const label = fieldLabels[field];
    if (label === undefined) {
      show("audit-error", error);
      return;
    }
    const detail = error.startsWith(`${field}: `) ? error.slice(field.length + 2) : error;
    const text = `${label}: ${detail}`;
    show(`error-${field}`, text);
    show("audit-error", text);
    form.elements[field].setAttribute("aria-invalid", "true");
    form.elements[field].focus();
  }

  function exportLinks() {
    const query = filters.toString();
    for (const [id, path] of [
      ["export-csv", "/api/audit/export.csv"],
      ["export-json", "/api/audit/export.json"],
    ]) {
      byId(id).href = query === "" ? path : `${path}?${query}`;
    }
  }

  function valueText(value) {
    return typeof value === "string" ? value : JSON.stringify(value);
  }

  function parametersList(parameters) {
    const list = element("ul", undefined, "audit-params");
    for (const key of Object.keys(parameters).sort()) {
      const item = element("li");
      item.append(element("span", `${key}: `, "audit-param-key"), valueText(parameters[key]));
      list.append(item);
    }
    return list;
  }

  function cell(label, content, className) {
    const td = element("td", undefined, className);
    td.dataset.label = label;
    td.append(content);
    return td;
  }

  function row(entry) {
    const tr = element("tr");
    tr.dataset.seq = String(entry.seq);
    const seq = element("th", `#${entry.seq}`, "audit-seq");
    seq.scope = "row";
    seq.dataset.label = "Entry";
    const who = element("span", entry.person === "" ? "—" : entry.person, "audit-person");
    const via = element("span", ` via ${entry.source}`, "audit-source");
    const person = cell("Person", who);
    person.append(via);
    tr.append(
      seq,
      cell("Time", localTime(entry.time), "audit-time"),
      person,
      cell("Action", entry.action, "audit-action"),
      cell("Result", entry.result === "" ? "—" : entry.result, "audit-result"),
      cell("Approval", entry.approval_id ?? "—", "audit-approval"),
      cell("Details", parametersList(entry.parameters), "audit-details"),
    );
    return tr;
  }

  function render(entries) {
    byId("audit-rows").replaceChildren(...entries.map(row));
    byId("audit-empty").hidden = entries.length > 0;
    byId("audit-table").hidden = entries.length === 0;
    const range =
      entries.length === 0
        ? ""
        : `Entries #${entries[0].seq} to #${entries[entries.length - 1].seq}, newest first` +
          (olderThan === null ? "." : ", older than the first page.");
    show("audit-range", range);
    byId("audit-newest").hidden = olderThan === null;
    byId("audit-older").hidden = entries.length < pageSize;
    byId("audit-older").dataset.before = entries.length > 0 ? entries[entries.length - 1].time : "";
  }

  async function load() {
    const params = new URLSearchParams(filters);
    if (olderThan !== null) {
      params.set("to", olderThan);
    }
    params.set("limit", String(pageSize));
    const button = byId("audit-search");
    button.disabled = true;
    try {
      const answer = await page.call("GET", `/api/audit?${params.toString()}`);
      if (answer.ok) {
        render(answer.data);
      } else {
        showError(answer.data.field ?? null, answer.data.error);
      }
    } catch {
      show("audit-error", "The console cannot be reached. Try again.");
    } finally {
      button.disabled = false;
    }
  }

  form.addEventListener("submit", (event) => {
    event.preventDefault();
    clearErrors();
    filters = filtersOf();
    olderThan = null;
    exportLinks();
    load();
  });

  form.addEventListener("reset", () => {
    clearErrors();
    filters = new URLSearchParams();
    olderThan = null;
    exportLinks();
    load();
  });

  byId("audit-older").addEventListener("click", () => {
    const before = byId("audit-older").dataset.before;
    if (before) {
      olderThan = before;
      load();
    }
  });

  byId("audit-newest").addEventListener("click", () => {
    olderThan = null;
    load();
  });

  byId("audit-verify").addEventListener("click", async () => {
    const button = byId("audit-verify");
    button.disabled = true;
    show("verify-intact", "");
    show("verify-broken", "");
    show("verify-running", "Verifying the whole ledger…");
    try {
      const answer = await page.call("POST", "/api/audit/verify");
      show("verify-running", "");
      if (!answer.ok) {
        show("verify-broken", `The ledger could not be verified: ${answer.data.error}`);
      } else if (answer.data.ok) {
        show("verify-intact", `Ledger intact: ${answer.data.entries} entries`);
      } else if (answer.data.first_bad_seq !== null) {
        show("verify-broken", `Ledger broken at entry #${answer.data.first_bad_seq}: ${answer.data.reason}`);
      } else {
        show("verify-broken", `Ledger broken: ${answer.data.reason}`);
      }
    } catch {
      show("verify-running", "");
      show("verify-broken", "The console cannot be reached. Try again.");
    } finally {
      button.disabled = false;
    }
  });

  exportLinks();
  load();
})();
