// The users page (admins): the user list with per-user changes in one confirming dialog, and
// the add-user form. The identity service decides every change and checks the admin's session
// itself; its refusals are shown as it gave them. Passwords are sent once and never kept here.
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, show, localTime } = page;
  const me = byId("users").dataset.me;
  const dialog = byId("user-dialog");
  const dialogForm = byId("user-dialog-form");
  const addForm = byId("add-form");
  const addFields = { username: "User name", roles: "Roles", password: "Initial password" };
  let pending = null; // the change the dialog is asking about: {user, kind}

  const changes = {
    password: {
      button: "Reset password",
      title: (name) => `Reset the password of ${name}`,
      effect: (name) =>
        `${name} gets the new password. Every session of ${name} ends now; ` +
        "they log in again with the new password.",
      confirm: "Confirm: set the new password",
      path: (name) => `/api/users/${encodeURIComponent(name)}/password`,
      method: "POST",
      payload: () => ({ password: byId("user-dialog-password").value }),
    },
    disable: {
      button: "Disable",
      title: (name) => `Disable ${name}`,
      effect: (name) =>
        `${name} can no longer log in, and every session of ${name} ends now. ` +
        "The account stays; you can enable it again.",
      confirm: "Confirm: disable",
      path: (name) => `/api/users/${encodeURIComponent(name)}/disable`,
      method: "POST",
      payload: () => ({}),
    },
    enable: {
      button: "Enable",
      title: (name) => `Enable ${name}`,
      effect: (name) => `${name} can log in again with their password.`,
      confirm: "Confirm: enable",
      path: (name) => `/api/users/${encodeURIComponent(name)}/enable`,
      method: "POST",
      payload: () => ({}),
    },
    roles: {
      button: "Change roles",
      title: (name) => `Change the roles of ${name}`,
      effect: (name) => {
        const roles = checkedRoles(byId("user-dialog-roles"));
        if (roles.length === 0) {
          return `Choose at least one role for ${name}.`;
        }
        return `${name} gets the role(s) ${roles.join(", ")} in place of the old ones; ` +
          "open sessions of theirs get them at once.";
      },
      confirm: "Confirm: set the roles",
      path: (name) => `/api/users/${encodeURIComponent(name)}/roles`,
      method: "PUT",
      payload: () => ({ roles: checkedRoles(byId("user-dialog-roles")) }),
    },
  };

  function checkedRoles(container) {
    return [...container.querySelectorAll("input[name='roles']:checked")].map((input) => input.value);
  }

  function openDialog(user, kind) {
    const change = changes[kind];
    pending = { user, kind };
    show("user-dialog-error", "");
    byId("user-dialog-title").textContent = change.title(user.username);
    byId("user-dialog-confirm").textContent = change.confirm;
    byId("user-dialog-password-field").hidden = kind !== "password";
    byId("user-dialog-password").value = "";
    const roles = byId("user-dialog-roles");
    roles.hidden = kind !== "roles";
    for (const input of roles.querySelectorAll("input[name='roles']")) {
      input.checked = user.roles.includes(input.value);
    }
    byId("user-dialog-effect").textContent = change.effect(user.username);
    dialog.showModal();
    if (kind === "password") {
      byId("user-dialog-password").focus();
    }
  }

  byId("user-dialog-roles").addEventListener("change", () => {
    if (pending !== null) {
      byId("user-dialog-effect").textContent = changes[pending.kind].effect(pending.user.username);
    }
  });
  byId("user-dialog-cancel").addEventListener("click", () => dialog.close());
  dialog.addEventListener("close", () => {
    pending = null;
    byId("user-dialog-password").value = "";
  });

  dialogForm.addEventListener("submit", async (event) => {
    event.preventDefault();
    if (pending === null) {
      return;
    }
    const { user, kind } = pending;
    const change = changes[kind];
    const confirm = byId("user-dialog-confirm");
    show("user-dialog-error", "");
    confirm.disabled = true;
    try {
      const answer = await page.call(change.method, change.path(user.username), change.payload());
      if (answer.ok) {
        dialog.close();
        show("users-error", "");
        show("users-result", `Done: ${answer.data.message}.`);
        refresh();
      } else {
        show("user-dialog-error", `Refused: ${answer.data.error}`);
      }
    } catch {
      show("user-dialog-error", "The console cannot be reached. Try again.");
    } finally {
      confirm.disabled = false;
    }
  });

  function actionButton(user, kind) {
    const button = element("button", changes[kind].button, `user-action user-action-${kind}`);
    button.type = "button";
    button.dataset.action = kind;
    button.addEventListener("click", () => openDialog(user, kind));
    return button;
  }

  function row(user) {
    const tr = element("tr");
    tr.dataset.username = user.username;
    const name = element("th", user.username === me ? `${user.username} (you)` : user.username);
    name.scope = "row";
    const roles = element("td", user.roles.join(", "), "user-roles");
    const state = element("td", user.disabled ? "Disabled" : "Enabled", "user-state");
    state.dataset.disabled = String(user.disabled);
    const actions = element("div", undefined, "actions");
    actions.append(actionButton(user, "password"));
    // Disabling yourself is refused anyway; the button is not offered.
    if (user.disabled) {
      actions.append(actionButton(user, "enable"));
    } else if (user.username !== me) {
      actions.append(actionButton(user, "disable"));
    }
    actions.append(actionButton(user, "roles"));
    const actionsCell = element("td");
    actionsCell.append(actions);
    tr.append(name, roles, state, element("td", localTime(user.created_at)),
      element("td", localTime(user.updated_at)), actionsCell);
    return tr;
  }

  async function refresh() {
    try {
      const answer = await page.call("GET", "/api/users");
      if (answer.ok) {
        byId("user-rows").replaceChildren(...answer.data.map(row));
      } else {
        show("users-error", `The user list cannot be read: ${answer.data.error}`);
      }
    } catch {
      show("users-error", "The console cannot be reached. Try again.");
    }
  }

  function clearAddErrors() {
    for (const name of Object.keys(addFields)) {
      show(`error-${name}`, "");
      const input = addForm.elements[name];
      if (input instanceof HTMLInputElement) {
        input.removeAttribute("aria-invalid");
      }
    }
    show("add-error", "");
    show("add-result", "");
  }

  function showAddError(field, error) {
    const label = addFields[field];
    if (label === undefined) {
      show("add-error", error);
      return;
    }
    const detail = error.startsWith(`${field}: `) ? error.slice(field.length + 2) : error;
    const text = `${label}: ${detail}`;
    show(`error-${field}`, text);
    show("add-error", text);
    const input = addForm.elements[field];
    if (input instanceof HTMLInputElement) {
      input.setAttribute("aria-invalid", "true");
      input.focus();
    }
  }

  addForm.addEventListener("submit", async (event) => {
    event.preventDefault();
    clearAddErrors();
    const submit = byId("add-submit");
    submit.disabled = true;
    const username = addForm.elements.username.value.trim();
    try {
      const answer = await page.call("POST", "/api/users", {
        username,
        roles: checkedRoles(addForm),
        password: addForm.elements.password.value,
      });
      if (answer.ok) {
        show("add-result", `Done: ${answer.data.message}. They can log in now.`);
        addForm.reset();
        refresh();
      } else {
        // A wrong field is named by the API (roles.0 for a role, say): show it by its field.
        const field = (answer.data.field ?? "").split(".")[0] || null;
        showAddError(field, answer.data.error);
      }
    } catch {
      show("add-error", "The console cannot be reached. Try again.");
    } finally {
      submit.disabled = false;
    }
  });

  refresh();
})();
