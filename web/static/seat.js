// The control seat in the top bar of every page: who controls the cell from a console, and the
// buttons to take it, ask for it, hand it over, take it over (supervisors) and release it. The
// console decides; a refusal is shown as it gave it. Live from the `seat` event (pages.js).
"use strict";

(() => {
  const page = window.consolePage;
  const { byId, element, show, localTime } = page;
  const seatBox = byId("seat");

  function hide(id, hidden) {
    const button = byId(id);
    if (button !== null) {
      button.hidden = hidden;
    }
  }

  async function act(path, payload) {
    show("seat-error", "");
    const answer = await page.call("POST", path, payload);
    if (!answer.ok) {
      show("seat-error", answer.data.error);
    }
  }

  function render(seat) {
    const holder = seat.holder;
    const mine = holder !== null && holder.session === page.sessionTag;
    const asked = seat.requests.some((request) => request.session === page.sessionTag);
    let state = "free";
    let text = "Nobody has control of the cell";
    if (mine) {
      state = "mine";
      const minutes = Math.round(seat.idle_s / 60);
      text = `You have control (released after ${minutes} min without use)`;
    } else if (holder !== null) {
      state = "held";
      text = `${holder.user} has control since ${localTime(holder.since)}`;
      if (asked) {
        text += "; you asked for it";
      }
    }
    seatBox.dataset.state = state;
    byId("seat-text").textContent = text;
    if (!page.canOperate) {
      return;
    }
    hide("seat-take", holder !== null);
    hide("seat-ask", holder === null || mine || asked);
    hide("seat-take-over", holder === null || mine);
    hide("seat-release", !mine);
    const requests = byId("seat-requests");
    requests.replaceChildren();
    if (mine) {
      for (const request of seat.requests) {
        const button = element("button", `Hand control to ${request.user}`);
        button.type = "button";
        button.dataset.to = request.user;
        button.addEventListener("click", () => act("/api/seat/hand-over", { to: request.user }));
        requests.append(button);
      }
    }
  }

  if (page.canOperate) {
    byId("seat-take").addEventListener("click", () => act("/api/seat/take"));
    byId("seat-ask").addEventListener("click", () => act("/api/seat/request"));
    byId("seat-release").addEventListener("click", () => act("/api/seat/release"));
    const takeOver = byId("seat-take-over");
    if (takeOver !== null) {
      // Taking over moves nothing: it only changes who may sign, resume and reset next.
      takeOver.addEventListener("click", () => act("/api/seat/take-over"));
    }
  }
  page.onEvent("seat", render);
})();
