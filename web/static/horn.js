// The alarm horn, on every page: it sounds while any alarm is unacknowledged and not silenced,
// shelved, suppressed or out of service, and keeps going until that alarm is silenced or
// acknowledged. The sound is made here with WebAudio oscillators (no audio files). The switch in
// the top bar turns the horn off or on for this browser (kept in localStorage); its data-horn
// ("sounding", "quiet" or "off") and its words say what the horn is doing, and where the browser
// holds sound back until someone touches the page, the words say "Tap to enable sound".
"use strict";

(() => {
  const page = window.consolePage;
  const storageKey = "cell-console.horn";
  const button = document.getElementById("horn-toggle");
  const label = document.getElementById("horn-text");
  const words = { sounding: "Horn: sounding", quiet: "Horn: quiet", off: "Horn: off" };
  let enabled = readEnabled();
  let calling = false;
  let context = null;
  let tone = null;
  const playable = (window.AudioContext ?? window.webkitAudioContext) !== undefined;

  function readEnabled() {
    try {
      return window.localStorage.getItem(storageKey) !== "off";
    } catch {
      return true; // storage refused: the safe side is a horn that sounds
    }
  }

  function storeEnabled(on) {
    try {
      window.localStorage.setItem(storageKey, on ? "on" : "off");
    } catch {
      // Kept for this page only.
    }
  }

  // The same test as the alarm engine's: an overlaid alarm shows Normal and is not annunciated.
  function annunciating(alarm) {
    const unacknowledged = alarm.state === "unack_active" || alarm.state === "returned_unack";
    return (
      unacknowledged && !alarm.silenced && !alarm.shelved && !alarm.suppressed && !alarm.out_of_service
    );
  }

  function audio() {
    if (context === null) {
      const Context = window.AudioContext ?? window.webkitAudioContext;
      if (Context === undefined) {
        return null;
      }
      context = new Context();
      context.addEventListener("statechange", update);
    }
    return context;
  }

  // Held back by the browser until a user gesture: the horn cannot be heard yet.
  function blocked() {
    return context !== null && context.state !== "running";
  }

  function unlock() {
    const made = audio();
    if (made !== null && made.state !== "running") {
      made.resume().catch(() => {}); // still held back; the button keeps asking for a tap
    }
  }

  // A 880 Hz square tone gated on and off twice a second by a second, slow oscillator.
  function startTone(made) {
    const pitch = made.createOscillator();
    pitch.type = "square";
    pitch.frequency.value = 880;
    const pulse = made.createOscillator();
    pulse.type = "square";
    pulse.frequency.value = 2;
    const depth = made.createGain();
    depth.gain.value = 0.5;
    const gate = made.createGain();
    gate.gain.value = 0.5; // 0.5 ± 0.5 from the pulse: fully on, then off
    const volume = made.createGain();
    volume.gain.value = 0.2;
    pulse.connect(depth).connect(gate.gain);
    pitch.connect(gate).connect(volume).connect(made.destination);
    pitch.start();
    pulse.start();
    return {
      stop() {
        pitch.stop();
        pulse.stop();
        volume.disconnect();
      },
    };
  }

  function state() {
    if (!enabled) {
      return "off";
    }
    return calling ? "sounding" : "quiet";
  }

  function update() {
    const now = state();
    if (now === "sounding" && tone === null) {
      const made = audio();
      if (made !== null) {
        unlock();
        tone = startTone(made);
      }
    } else if (now !== "sounding" && tone !== null) {
      tone.stop();
      tone = null;
    }
    if (button === null) {
      return;
    }
    button.dataset.horn = now;
    button.setAttribute("aria-pressed", String(enabled));
    button.title = `Turn the alarm horn ${enabled ? "off" : "on"} in this browser`;
    if (!playable) {
      button.dataset.audio = "unavailable";
      label.textContent = `${words[now]} (this browser cannot play sound)`;
    } else if (enabled && blocked()) {
      button.dataset.audio = "blocked";
      label.textContent = `Tap to enable sound (${words[now].toLowerCase()})`;
    } else {
      button.dataset.audio = "allowed";
      label.textContent = words[now];
    }
  }

  if (button !== null) {
    button.addEventListener("click", () => {
      if (enabled && blocked()) {
        unlock(); // this tap only lets the horn be heard
        return;
      }
      enabled = !enabled;
      storeEnabled(enabled);
      if (enabled) {
        unlock();
      }
      update();
    });
  }
  // Any touch of the page is the gesture a browser waits for before it lets sound out.
  for (const name of ["pointerdown", "keydown"]) {
    document.addEventListener(name, () => enabled && unlock(), { capture: true });
  }
  // Turned off or on in another tab of this browser.
  window.addEventListener("storage", (event) => {
    if (event.key === storageKey) {
      enabled = readEnabled();
      update();
    }
  });

  page.onEvent("alarms", (alarms) => {
    calling = alarms.some(annunciating);
    update();
  });
  if (enabled) {
    audio(); // made now, so the button can ask for a tap before the first alarm comes
  }
  update();
})();
