// Shared by every console page: the one event stream (/api/events) with its named topics, the
// live safety banner, the connection marker, the CSRF token from /api/session and JSON calls with
// it, logging out, and small helpers. Plain script, no build step; every value is written with
// textContent, never as HTML.
"use strict";

(() => {
  const loginPage = "/login";
  const body = document.body;
  let tokenPromise = null;
  const heartbeatS = Number(body.dataset.heartbeatS) || 15;
  // Two missed heartbeats mean the stream is dead even if the socket has not noticed yet.
  const silenceLimitMs = (2 * heartbeatS + 1) * 1000;
  const retryMinMs = 1000;
  const retryMaxMs = 10000;
  const handlers = new Map();
  const latest = new Map();
  let source = null;
  let silenceTimer = null;
  let retryTimer = null;
  let retryMs = retryMinMs;

  const byId = (id) => document.getElementById(id);

  function toLogin() {
    window.location.assign(loginPage);
  }

  // The token belongs to the session; the page asks for it once, before its first change.
  function csrfToken() {
    if (tokenPromise === null) {
      tokenPromise = fetch("/api/session", { credentials: "same-origin" }).then(async (response) => {
        if (response.status === 401) {
          toLogin();
        }
        if (!response.ok) {
          tokenPromise = null;
          throw new Error(`the session could not be read (HTTP ${response.status})`);
        }
        return (await response.json()).csrf_token;
      });
    }
    return tokenPromise;
  }

  // Answers {ok, status, data}; data is the JSON body, or {error} when there was none.
  async function call(method, path, payload) {
    const headers = { Accept: "application/json" };
    if (method !== "GET") {
      headers["X-CSRF-Token"] = await csrfToken();
    }
    if (payload !== undefined) {
      headers["Content-Type"] = "application/json";
    }
    const response = await fetch(path, {
      method,
      credentials: "same-origin",
      headers,
      body: payload === undefined ? undefined : JSON.stringify(payload),
    });
    if (response.status === 401) {
      toLogin();
    }
    let data = null;
    try {
      data = await response.json();
    } catch {
      data = null;
    }
    if (!response.ok && (data === null || typeof data.error !== "string")) {
      data = { error: `the console answered HTTP ${response.status}` };
    }
    return { ok: response.ok, status: response.status, data };
  }

  function setLive(live) {
    const state = live ? "live" : "lost";
    if (body.dataset.connection === state) {
      return;
    }
    body.dataset.connection = state;
    byId("connection-text").textContent = live
      ? "Live"
      : "Connection lost: values are not live. Reconnecting…";
    if (!live) {
      // What the page last heard may be wrong by now, and unknown is unsafe.
      showBanner(null);
      dispatch("connection", { live: false });
    }
  }

  // The banner on every page: the live safety state in words, unknown when not live.
  function showBanner(safety) {
    const banner = byId("safety-banner");
    if (safety === null) {
      banner.dataset.ok = "unknown";
      byId("banner-state").textContent = "SAFETY UNKNOWN";
      byId("banner-reasons").textContent = "No live data: the console has lost its connection";
      return;
    }
    banner.dataset.ok = safety.unknown ? "unknown" : String(safety.ok);
    byId("banner-state").textContent = safety.unknown
      ? "SAFETY UNKNOWN"
      : safety.ok
        ? "SAFE"
        : "NOT SAFE";
    const texts = safety.reasons.map(
      (name, i) => safety.reason_texts?.[i] ?? labels.reason?.[name] ?? name,
    );
    if (safety.detail) {
      texts.push(safety.detail);
    }
    byId("banner-reasons").textContent = safety.ok
      ? "No safety reason stops the cell"
      : texts.join("; ");
  }

  // Which job the strip under the banner shows: the running one, else an interrupted one, else
  // the next allowed to start, else the one that ended last.
  const JOB_RANK = { Running: 0, Interrupted: 1, AllowedToStart: 2 };

  function jobOfInterest(jobs) {
    const active = jobs.filter((job) => job.state in JOB_RANK);
    if (active.length > 0) {
      active.sort((a, b) => JOB_RANK[a.state] - JOB_RANK[b.state] || b.priority - a.priority);
      return active[0];
    }
    const ended = jobs.filter((job) => job.ended_at !== null);
    ended.sort((a, b) => (a.ended_at < b.ended_at ? 1 : -1));
    return ended[0] ?? null;
  }

  function showJobStrip(jobs) {
    const strip = byId("job-strip");
    const job = jobOfInterest(jobs);
    if (job === null) {
      strip.hidden = true;
      return;
    }
    const state = job.substate ? `${job.state} (${job.substate})` : job.state;
    const result = job.result && job.result !== "unknown" ? `, ${job.result}` : "";
    strip.dataset.jobId = job.id;
    strip.dataset.state = job.state;
    strip.textContent =
      `Job ${job.id}: ${state}${result} · program ${job.program} · ` +
      `runs ${job.runs_completed} of ${job.runs_planned} · ` +
      `parts ${job.parts_good} good, ${job.parts_bad} bad`;
    strip.hidden = false;
  }

  function dispatch(name, data) {
    latest.set(name, data);
    for (const handler of handlers.get(name) ?? []) {
      try {
        handler(data);
      } catch (error) {
        console.error(`the ${name} view failed: ${error}`);
      }
    }
  }

  // Calls `handler(data)` with each `name` event of the stream (and at once with the last one
  // heard). Names: status, drives, approvals, jobs, leases, alarms, seat; and connection {live}.
  function onEvent(name, handler) {
    if (!handlers.has(name)) {
      handlers.set(name, []);
    }
    handlers.get(name).push(handler);
    if (latest.has(name)) {
      handler(latest.get(name));
    }
  }

  function armSilenceTimer() {
    clearTimeout(silenceTimer);
    silenceTimer = setTimeout(() => {
      setLive(false);
      reconnectLater();
    }, silenceLimitMs);
  }

  function reconnectLater() {
    if (source !== null) {
      source.close();
      source = null;
    }
    clearTimeout(silenceTimer);
    clearTimeout(retryTimer);
    retryTimer = setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, retryMaxMs);
  }

  // An EventSource cannot see why the server refused it; ask, and go to the login page when the
  // session is what ended.
  async function reconnectOrLogin() {
    try {
      const response = await fetch("/api/session", { credentials: "same-origin" });
      if (response.status === 401) {
        toLogin();
        return;
      }
    } catch {
      // Unreachable: keep retrying the stream below.
    }
    reconnectLater();
  }

  const TOPICS = ["status", "drives", "approvals", "jobs", "leases", "alarms", "seat"];

  function connect() {
    source = new EventSource("/api/events");
    armSilenceTimer();
    for (const topic of TOPICS) {
      source.addEventListener(topic, (event) => {
        const data = JSON.parse(event.data);
        if (topic === "status") {
          showBanner(data.safety);
        } else if (topic === "jobs") {
          showJobStrip(data);
        }
        setLive(true);
        retryMs = retryMinMs;
        armSilenceTimer();
        dispatch(topic, data);
      });
    }
    source.addEventListener("heartbeat", armSilenceTimer);
    source.addEventListener("session-ended", () => {
      source.close();
      toLogin();
    });
    source.addEventListener("error", () => {
      setLive(false);
      // CONNECTING means the browser retries by itself; CLOSED (an HTTP error) means it gave up.
      if (source !== null && source.readyState === EventSource.CLOSED) {
        source.close();
        source = null;
        clearTimeout(silenceTimer);
        reconnectOrLogin();
      }
    });
  }

  function show(id, text) {
    const element = byId(id);
    element.textContent = text;
    element.hidden = text === "";
  }

  function pad(number) {
    return String(number).padStart(2, "0");
  }

  function localTime(iso) {
    if (iso === null || iso === undefined) {
      return "—";
    }
    const t = new Date(iso);
    return (
      `${t.getFullYear()}-${pad(t.getMonth() + 1)}-${pad(t.getDate())} ` +
      `${pad(t.getHours())}:${pad(t.getMinutes())}:${pad(t.getSeconds())}`
    );
  }

  function element(tag, text, className) {
    const made = document.createElement(tag);
    if (text !== undefined) {
      made.textContent = text;
    }
    if (className !== undefined) {
      made.className = className;
    }
    return made;
  }

  async function logOut() {
    try {
      await fetch("/api/session", {
        method: "DELETE",
        credentials: "same-origin",
        headers: { "X-CSRF-Token": await csrfToken() },
      });
    } catch {
      // The server may be gone; the login page says so when it is.
    }
    toLogin();
  }

  byId("logout").addEventListener("click", logOut);
  body.dataset.connection = "connecting";
  const labels = JSON.parse(byId("labels").textContent);

  window.consolePage = {
    byId,
    call,
    csrfToken,
    onEvent,
    show,
    localTime,
    element,
    canOperate: body.dataset.canOperate === "true",
    canSupervise: body.dataset.canSupervise === "true",
    isAdmin: body.dataset.isAdmin === "true",
    sessionTag: body.dataset.sessionTag,
    labels,
  };
  // After the page's own scripts (deferred, in order) have registered their handlers.
  document.addEventListener("DOMContentLoaded", connect);
})();
