// The replay player shared by the expert's page (app.js) and a study participant's (study.js).
// No framework, no build step.
"use strict";

// A viser client playing `url`: a signed, minutes-long link to one replay, as the API hands it
// out (replay_url, next_replay_url, branches). No token ever goes into a URL: it stays in the
// fragment and the Authorization header, so it never reaches the server's access log.
function replaySrc(url) {
  return `/viser-client/index.html?playbackPath=${encodeURIComponent(url)}&hideViserLogo`;
}

// The viser client warns about software WebGL (machines without a GPU); the person can do
// nothing about it and it covers run A, so it is hidden (the replay is same-origin).
function quietFrame(frame) {
  try {
    const style = frame.contentDocument.createElement("style");
    style.textContent = "#webgl-software-rendering { display: none !important; }";
    frame.contentDocument.head.appendChild(style);
  } catch (_) { /* not same-origin */ }
}

const ANSWER_KEYS = { ArrowLeft: "A", ArrowRight: "B", ArrowDown: "equal" };
// a replaced client is unloaded this long after the pair that replaced it came to the front
const UNLOAD_AFTER_MS = 1500;

// Viser clients in `box` take turns: one iframe of class "current" in front, and spares
// (class "spare") that start up hidden (script, WebGL, the recording) with a replay that may
// come next: the replay of "the pair after this one", which the server holds back until it
// exists, or, once the learner has prepared them, the pair each answer ("A", "B") will bring.
// When a spare's pair is shown, the spare simply comes to the front: no client start-up.
class ReplayPlayer {
  constructor(box, onAnswerKey) {
    this.box = box;
    this.shownKey = null;
    this.timers = [];
    this.staleSeq = 0;
    this.branches = null;  // {data: {A, B} as the API gives them, of: the pair they follow}
    for (const frame of box.querySelectorAll("iframe")) {
      frame.addEventListener("load", () => {
        quietFrame(frame);
        // keys keep working after a click into the replay (the iframe would otherwise take them)
        try {
          frame.contentWindow.addEventListener("keydown", (ev) => {
            const choice = ANSWER_KEYS[ev.key];
            if (choice && frame.classList.contains("current")) { ev.preventDefault(); onAnswerKey(choice); }
          });
        } catch (_) { /* another origin: keys work only outside the replay */ }
      });
    }
  }

  current() { return this.box.querySelector("iframe.current"); }
  spares() { return Array.from(this.box.querySelectorAll("iframe.spare")); }

  // Whether a spare has started with the pair `key`.
  ready(key) { return this.spares().some((f) => f.dataset.key === key); }

  // Show the pair `key` (its replay at `url`): from the spare that has it (preloaded under
  // `key` or under `alias`, another name for the same pair), else in the front client.
  // Returns whether a spare had it. The other spares are stopped: they held what did not come.
  show(key, url, alias = null) {
    if (this.shownKey === key) return false;  // the same pair again (e.g. after an error)
    for (const t of this.timers) clearTimeout(t);
    const current = this.current();
    const spare = this.spares().find((f) => f.dataset.key === key || (alias && f.dataset.key === alias));
    if (spare) {
      spare.classList.replace("spare", "current");
      current.classList.replace("current", "spare");
      spare.removeAttribute("aria-hidden");
      current.setAttribute("aria-hidden", "true");
    } else {
      current.src = replaySrc(url);
    }
    // Unloading a viser client takes the page's main thread for a few hundred ms (its WebGL,
    // its React tree): done at once, it held back the first frames of the pair just shown.
    for (const f of this.spares()) {
      delete f.dataset.key;
      f.classList.remove("leaving");
      f.dataset.stale = String(++this.staleSeq);
      const seq = f.dataset.stale;
      setTimeout(() => { if (f.dataset.stale === seq) { f.src = "about:blank"; delete f.dataset.stale; } },
                 UNLOAD_AFTER_MS);
    }
    this.current().classList.remove("leaving");
    this.current().dataset.key = key;
    this.shownKey = key;
    this.branches = null;
    return !!spare;
  }

  // The pair shown is known under another name from now on (a branch shown at the answer
  // turned out to be the query the server stored).
  rename(key) {
    this.shownKey = key;
    this.current().dataset.key = key;
    this.branches = null;
  }

  // Start the spares with the pair each answer "A" and "B" will bring (`branches`, as
  // GET …/branches gives them: {A: {replay_url, digest} | null, B: …}) to the pair `of`.
  preloadBranches(branches, of) {
    this.branches = { data: branches, of };
    ["A", "B"].forEach((c, slot) => {
      if (branches[c]) this.preload(slot, `branch:${of}:${c}`, branches[c].replay_url);
    });
  }

  // At the answer `choice`: its branch comes to the front if a spare has started with it.
  // Returns {digest, at} (to check against the pair the server then stores), else null.
  showBranch(choice) {
    const b = this.branches, branch = b && b.data[choice];
    const key = b && `branch:${b.of}:${choice}`;
    if (!branch || !this.ready(key)) return null;
    this.show(key, branch.replay_url);
    return { digest: branch.digest, at: performance.now() };
  }

  // Start spare number `slot` with the pair `key` (replay `url`), `delayMs` from now, so that
  // it does not slow down the replay just shown; nothing if the pair shown changes meanwhile.
  preload(slot, key, url, delayMs = 700) {
    clearTimeout(this.timers[slot]);
    if (!url) return;
    const shown = this.shownKey;
    this.timers[slot] = setTimeout(() => {
      const frame = this.spares()[slot];
      if (this.shownKey !== shown || !frame) return;
      delete frame.dataset.stale;
      frame.src = replaySrc(url);
      frame.dataset.key = key;
    }, delayMs);
  }

  // Stop painting the answered replay: frees the CPU for the next one (software WebGL).
  leave() { this.current().classList.add("leaving"); }
  stay() { for (const f of this.box.querySelectorAll("iframe")) f.classList.remove("leaving"); }
}
