// Posts the login form to /api/session as JSON and goes to the overview once the session cookie
// is set. Plain script, no dependencies; messages are written with textContent only.
"use strict";

(() => {
  const form = document.getElementById("login-form");
  const error = document.getElementById("login-error");
  const submit = document.getElementById("login-submit");

  function showError(text) {
    error.textContent = text;
    error.hidden = false;
  }

  async function reasonOf(response) {
    try {
      const body = await response.json();
      if (typeof body.error === "string" && body.error !== "") {
        return body.error;
      }
    } catch {
      // Not JSON (a proxy's error page, say): fall back to the status below.
    }
    return `Login failed (HTTP ${response.status})`;
  }

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.hidden = true;
    submit.disabled = true;
    try {
      const response = await fetch("/api/session", {
        method: "POST",
        credentials: "same-origin",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({
          username: form.elements.username.value,
          password: form.elements.password.value,
        }),
      });
      if (response.ok) {
        window.location.assign("/");
        return;
      }
      showError(await reasonOf(response));
      form.elements.password.value = "";
      form.elements.password.focus();
    } catch {
      showError("The console cannot be reached. Try again.");
    } finally {
      submit.disabled = false;
    }
  });
})();
