// How a participant watched the pair in front (app/studies/viewing.py), sent with the answer:
// whether each run was played to its end, how often the looping replay started again, and how
// long the tab was hidden (the Page Visibility API), all counted while the pair was in front;
// and the study's min_view_s, before which the pair cannot be answered. The replay plays in
// real time from the moment it is shown (one frame per step at the task's dt, then the last
// frame held HOLD_S, then again), so "played to its end" is: shown, with the tab visible, for
// at least the run's live steps × dt (the page does not read the viser client's own pause).
"use strict";

const HOLD_S = 0.6;  // app/replay/record.py HOLD_SECONDS

class PairViewing {
  constructor() {
    this.shownAt = null;
    document.addEventListener("visibilitychange", () => this.onVisibility());
  }

  // The pair `st` (GET /participants/{id}/step) came to the front at `at` (performance.now()).
  start(st, at, dt, minViewS) {
    this.shownAt = at;
    this.hiddenMs = 0;
    this.hiddenSince = document.hidden ? at : null;
    this.minViewMs = 1000 * (minViewS || 0);
    const live = (actions) => actions.filter((a) => a >= 0).length;
    this.runMs = st.trajectories.map((t) => 1000 * dt * live(t.actions));
    const steps = Math.max(...st.trajectories.map((t) => t.actions.length));
    this.loopMs = 1000 * (dt * (steps + 1) + HOLD_S);
  }

  onVisibility() {
    if (this.shownAt === null) return;
    const now = performance.now();
    if (document.hidden) {
      if (this.hiddenSince === null) this.hiddenSince = now;
    } else if (this.hiddenSince !== null) {
      this.hiddenMs += now - this.hiddenSince;
      this.hiddenSince = null;
    }
  }

  hidden(now) { return this.hiddenMs + (this.hiddenSince !== null ? now - this.hiddenSince : 0); }
  visible(now) { return Math.max(0, now - this.shownAt - this.hidden(now)); }

  // Whether the pair has been in front, visible, for the study's min_view_s.
  ready() { return this.shownAt !== null && this.visible(performance.now()) >= this.minViewMs; }

  // The fields of the answer's body.
  summary() {
    const now = performance.now(), v = this.visible(now);
    return { played_a: v >= this.runMs[0], played_b: v >= this.runMs[1],
             replays: Math.floor(v / this.loopMs), hidden_ms: Math.round(this.hidden(now)) };
  }
}
