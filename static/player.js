// The replay player shared by the expert's page (app.js) and a study participant's (study.js).
// No framework, no build step.
"use strict";

// A viser client playing `url`: a signed, minutes-long link to one replay, as the API hands it
// out (replay_url, next_replay_url). No token ever goes into a URL: it stays in the fragment
// and the Authorization header, so it never reaches the server's access log.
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

// Two viser clients in `box` (iframes of class "current" and "spare") take turns: while the
// person watches one pair, the spare one starts up (script, WebGL) with the replay of the next
// pair, which the server may hold back until that pair exists. When the next pair is shown,
// the spare simply becomes the current one: no client start-up after the answer.
class ReplayPlayer {
  constructor(box, onAnswerKey) {
    this.box = box;
    this.shownKey = null;
    this.spareKey = null;
    this.timer = null;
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

  frames() {
    return [this.box.querySelector("iframe.current"), this.box.querySelector("iframe.spare")];
  }

  // Show the replay of the pair `key` (its link `url`); returns whether the spare had it ready
  // (it was preloaded under `key`, or under `spareKey`, another name for the same pair).
  show(key, url, spareKey = key) {
    const [current, spare] = this.frames();
    clearTimeout(this.timer);
    if (this.shownKey === key) return false;  // the same pair again (e.g. after an error)
    let fromSpare = false;
    if (this.spareKey !== null && this.spareKey === spareKey) {
      spare.classList.replace("spare", "current");
      current.classList.replace("current", "spare");
      spare.removeAttribute("aria-hidden");
      current.setAttribute("aria-hidden", "true");
      current.src = "about:blank";
      current.classList.remove("leaving");
      fromSpare = true;
    } else {
      current.src = replaySrc(url);
      current.classList.remove("leaving");
    }
    this.shownKey = key;
    this.spareKey = null;
    (fromSpare ? spare : current).dataset.key = String(key);
    return fromSpare;
  }

  // Start the spare with the replay of the pair `key` a moment later, so that it does not slow
  // down the replay just shown.
  preload(key, url, delayMs = 700) {
    clearTimeout(this.timer);
    this.spareKey = null;
    if (!url) return;
    const shown = this.shownKey;
    this.timer = setTimeout(() => {
      if (this.shownKey !== shown) return;
      this.frames()[1].src = replaySrc(url);
      this.spareKey = key;
    }, delayMs);
  }

  // Stop painting the answered replay: frees the CPU for the next one (software WebGL).
  leave() { this.frames()[0].classList.add("leaving"); }
  stay() { for (const f of this.box.querySelectorAll("iframe")) f.classList.remove("leaving"); }
}
