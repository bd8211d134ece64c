// Keeps the status page live from /api/events. Plain script, no dependencies, no build step.
// Every value is written with textContent, never as HTML, so nothing from the server can inject
// markup.
"use strict";

(() => {
  const body = document.body;
  const labels = JSON.parse(document.getElementById("labels").textContent);
  const heartbeatS = Number(body.dataset.heartbeatS) || 15;
  // Two missed heartbeats mean the stream is dead even if the socket has not noticed yet.
  const silenceLimitMs = (2 * heartbeatS + 1) * 1000;
  const retryMinMs = 1000;
  const retryMaxMs = 10000;
  const loginPage = "/login";
  const csrfToken = document.querySelector('meta[name="csrf-token"]').content;

  let source = null;
  let silenceTimer = null;
  let retryTimer = null;
  let retryMs = retryMinMs;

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
    byId("safety").dataset.ok = String(safety.ok);
    setText("safety-state", safety.ok ? "SAFE" : "NOT SAFE");
    setReasons(
      safety.reasons.map((name, i) => [name, safety.reason_texts[i] ?? labels.reason[name] ?? name]),
    );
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

    byId("link").dataset.up = String(status.link.up);
    setValue("link-state", status.link.up ? "Up" : "Down", !status.link.up);
    setText("link-since", localTime(status.link.since));
  }

  function showLive() {
    body.dataset.connection = "live";
    setText("connection-text", "Live");
  }

  function showLost() {
    if (body.dataset.connection === "lost") {
      return;
    }
    body.dataset.connection = "lost";
    setText("connection-text", "Connection lost: values are not live. Reconnecting…");
    // What the page last heard may be wrong by now, and unknown is unsafe.
    byId("safety").dataset.ok = "unknown";
    setText("safety-state", "UNKNOWN");
    setReasons([["connection_lost", "No live data: the console has lost its connection"]]);
  }

  function armSilenceTimer() {
    clearTimeout(silenceTimer);
    silenceTimer = setTimeout(() => {
      showLost();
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

  function toLogin() {
    window.location.assign(loginPage);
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

  async function logOut() {
    try {
      await fetch("/api/session", {
        method: "DELETE",
        credentials: "same-origin",
        headers: { "X-CSRF-Token": csrfToken },
      });
    } catch {
      // The server may be gone; the login page says so when it is.
    }
    toLogin();
  }

  function connect() {
    source = new EventSource("/api/events");
    armSilenceTimer();
    source.addEventListener("status", (event) => {
      render(JSON.parse(event.data));
      showLive();
      retryMs = retryMinMs;
      armSilenceTimer();
    });
    source.addEventListener("heartbeat", armSilenceTimer);
    source.addEventListener("session-ended", () => {
      source.close();
      toLogin();
    });
    source.addEventListener("error", () => {
      showLost();
      // CONNECTING means the browser retries by itself; CLOSED (an HTTP error) means it gave up.
      if (source !== null && source.readyState === EventSource.CLOSED) {
        source.close();
        source = null;
        clearTimeout(silenceTimer);
        reconnectOrLogin();
      }
    });
  }

  byId("logout").addEventListener("click", logOut);
  connect();
})();
