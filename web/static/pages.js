// Shared by the approvals and jobs pages: the CSRF token from /api/session, JSON calls with it,
// the connection marker, logging out, and small helpers. Plain script, no build step; every value
// is written with textContent, never as HTML.
"use strict";

(() => {
  const loginPage = "/login";
  const body = document.body;
  let tokenPromise = null;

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
      : "Connection lost: the lists are not live. Retrying…";
  }

  // Reads `path` now and every `periodMs`, handing the JSON to `render`.
  function poll(path, render, periodMs = 2000) {
    async function once() {
      try {
        const answer = await call("GET", path);
        if (answer.ok) {
          render(answer.data);
          setLive(true);
        } else {
          setLive(false);
        }
      } catch {
        setLive(false);
      }
      setTimeout(once, periodMs);
    }
    once();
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

  window.consolePage = {
    byId,
    call,
    poll,
    show,
    localTime,
    element,
    canOperate: body.dataset.canOperate === "true",
    labels: JSON.parse(byId("labels").textContent),
  };
})();
