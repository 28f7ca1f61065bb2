// The tpq page: start or resume a session, show each query's replay, send the answers.
// No framework, no build step. Talks to the REST API under /api/v1 (see /docs).
"use strict";

const state = {
  id: null, token: null, session: null, domain: null, query: null, shownAt: 0, early: null,
  busy: false, pollTimer: null, learnedTimer: null,
};
const player = new ReplayPlayer(document.getElementById("replay"), (choice) => answer(choice));

window.tpqTimings = [];

const api = makeApi(() => state.token);

// ---- views ----------------------------------------------------------------------------------
function showStart() {
  $("start-view").hidden = false;
  $("query-view").hidden = true;
  fillStartForm();
}

// The tasks and the selectors the server offers (GET /api/v1/domains, /selectors): the built-in
// tasks first (the first one checked), the variants of a task (another simulator of it) under
// "Same tasks", then those that installed packages add, each with where it comes from.
async function fillStartForm() {
  const form = $("start-form");
  if (form.dataset.filled) return;
  form.dataset.filled = "1";
  let domains, selectors;
  try {
    [domains, selectors] = await Promise.all([listDomains(api), listSelectors(api)]);
  } catch (err) {
    delete form.dataset.filled;
    showError(err.message);
    return;
  }
  for (const d of domains.domains) {
    const builtIn = d.origin === "built-in";
    const text = builtIn ? d.description : `${d.description} (from ${d.origin})`;
    const label = choiceLabel("radio", "domain", d.name, d.title, text);
    if (d.variant_of) {
      $("variant-domains").append(label);
      $("variant-domains").hidden = false;
    } else {
      $(builtIn ? "builtin-domains" : "plugin-domains").append(label);
    }
  }
  const first = form.querySelector("input[name=domain]");
  if (first) first.checked = true;
  // the steps per run each task allows (K_range), its own K as the placeholder
  const byName = new Map(domains.domains.map((d) => [d.name, d]));
  const steps = form.querySelector("input[name=segment_length]");
  const showSteps = () => {
    const d = byName.get(new FormData(form).get("domain"));
    if (!d) return;
    [steps.min, steps.max] = d.K_range;
    steps.placeholder = String(d.K);
    steps.title = `${d.K_range[0]} to ${d.K_range[1]}; empty: the task's own, ${d.K}`;
  };
  form.addEventListener("change", (ev) => { if (ev.target.name === "domain") showSteps(); });
  showSteps();
  for (const sel of selectors.selectors) {
    const label = choiceLabel("radio", "selector", sel.name, sel.title, sel.description);
    label.querySelector("input").checked = sel.name === selectors.default;
    $("selector-choices").append(label);
  }
}

function sessionUrl() {
  return `${location.origin}/sessions/${state.id}#token=${encodeURIComponent(state.token)}`;
}

function setButtons(enabled) {
  for (const b of document.querySelectorAll(".choice")) b.disabled = !enabled;
}

function renderProgress() {
  const s = state.session;
  if (!s) return;
  const n = s.answers;
  const shown = state.query ? ` · question ${state.query.index + 1}` : "";
  $("progress").textContent = `${n} of ${s.max_queries} answered${shown}`;
}

async function openSession(id, token) {
  state.id = id;
  state.token = token;
  $("start-view").hidden = true;
  $("query-view").hidden = false;
  const link = sessionUrl();
  $("session-link").href = link;
  $("session-link").textContent = link;
  const { data } = await api("GET", `/sessions/${id}`);
  state.session = data;
  state.domain = await domainInfo(api, data.domain);
  // K, the steps each run shows (the session's segment_length, else the domain's own)
  const k = data.segment_length ?? state.domain.K;
  const seconds = (k * state.domain.dt).toFixed(k * state.domain.dt < 10 ? 1 : 0);
  $("task-name").textContent = `${state.domain.title} · ${data.selector} · ` +
    `runs of ${k} step${k === 1 ? "" : "s"} (${seconds} s)`;
  $("task-note").textContent = state.domain.replay_note;
  renderProgress();
  await nextQuery();
}

// Ask for the next query until it is ready (a long poll, longPoll in api.js); a 409: the
// session asks no more.
async function nextQuery() {
  clearTimeout(state.pollTimer);
  setButtons(false);
  let q;
  try {
    // the first ask answers at once, so the "preparing" note shows without delay (unless the
    // answer's branch is shown already: then wait for the stored query)
    q = await longPoll(api, `/sessions/${state.id}/query`, state.early ? LONG_POLL_S : 0, () => {
      if (state.answered) state.answered.polls += 1;
      if (!state.early) $("replay-wait").hidden = false;
    });
  } catch (err) {
    if (err.status === 409) { await finished(); return; }
    throw err;
  }
  showQuery(q);
}

// Spare players (static/player.js) hold what may come next: first "the query after q" (the
// server holds it back until that query exists), then, once the learner has prepared them, the
// query each answer "A" and "B" will bring (its branches), which plays the moment the person
// answers, before the answer has reached the server. The query then stored is checked by its
// digest: a branch that does not match is replaced by the stored query's replay.
function showQuery(q) {
  const prev = state.query, early = state.early;
  state.early = null;
  let fromSpare = true;
  if (early && early.digest === q.digest) {
    player.rename(q.id);
  } else {
    const after = prev && q.index === prev.index + 1 ? `after:${prev.id}` : null;
    fromSpare = player.show(q.id, q.replay_url, after);
  }
  state.query = q;
  $("replay").dataset.queryId = String(q.id);
  player.current().dataset.queryId = String(q.id);
  const hasNext = q.index + 1 < state.session.max_queries;
  player.preload(0, `after:${q.id}`, hasNext ? q.next_replay_url : null);
  if (hasNext) loadBranches(q);
  $("replay-wait").hidden = true;
  const now = performance.now();
  state.shownAt = early && early.digest === q.digest ? early.at : now;
  if (state.answered) {  // for the browser test's latency report (ms since the key or click)
    const a = state.answered;
    window.tpqTimings.push({ at: a.t0, stored: a.stored - a.t0, shown: state.shownAt - a.t0,
                             confirmed: now - a.t0, polls: a.polls, spare: fromSpare,
                             branch: !!early && early.digest === q.digest });
    state.answered = null;
  }
  state.busy = false;
  setButtons(true);
  renderProgress();
}

async function loadBranches(q) {
  let res;
  try {
    res = await api("GET", `/sessions/${state.id}/queries/${q.id}/branches?wait=${LONG_POLL_S}`);
  } catch (_) { return; }  // the spare with "the query after" still serves
  if (state.query === q) player.preloadBranches(res.data, q.id);
}

async function finished() {
  state.query = null;
  const { data } = await api("GET", `/sessions/${state.id}`);
  state.session = data;
  renderProgress();
  setButtons(false);
  $("replay-wait").hidden = true;
  const box = $("finished");
  box.hidden = false;
  box.textContent = data.status === "finished"
    ? `Done: all ${data.answers} questions answered. Thank you! "What it has learned" below shows the result.`
    : `This session is ${data.status}${data.error ? ": " + data.error : ""}.`;
  $("learned").open = true;
  refreshLearned();
}

async function answer(choice) {
  if (state.busy || !state.query) return;
  state.busy = true;
  setButtons(false);
  clearError();
  const q = state.query;
  const t0 = performance.now();
  const response_ms = Math.max(0, Math.round(t0 - state.shownAt));
  state.early = player.showBranch(choice);
  if (state.early) $("replay-wait").hidden = true; else player.leave();
  try {
    await api("POST", `/sessions/${state.id}/queries/${q.id}/answer`, { choice, response_ms });
    state.answered = { t0, stored: performance.now(), polls: 0 };
    state.session.answers += 1;
    renderProgress();
    if (!state.early) $("replay-wait").hidden = false;
    await nextQuery();
    if ($("learned").open) refreshLearned();
  } catch (err) {
    showError(err.message);
    if (state.early) {  // the answer was not stored: the answered pair again
      state.early = null;
      player.show(q.id, q.replay_url);
    }
    player.stay();
    state.busy = false;
    setButtons(true);
  }
}

// ---- what it has learned ----------------------------------------------------------------------
// While the panel is open and the newest estimate is missing, look again every few seconds
// (the policy's return is estimated in the background, after the next query is ready).
function retryLearned() {
  clearTimeout(state.learnedTimer);
  state.learnedTimer = setTimeout(() => { if ($("learned").open) refreshLearned(); }, 3000);
}

async function refreshLearned() {
  try {
    const pol = await api("GET", `/sessions/${state.id}/policy`);
    if (pol.status === 202) {
      $("plot").textContent = "The learner has not formed its first beliefs yet.";
      retryLearned();
      return;
    }
    // a new replay only for a new posterior (each read signs a new link to the same one)
    const frame = $("policy-frame");
    const shown = `${state.id}/${pol.data.n_answers}`;
    if (frame.dataset.shown !== shown) {
      frame.src = replaySrc(pol.data.replay_url);
      frame.dataset.shown = shown;
    }
    showJudge(pol.data.judge);
    drawSessionPredictive($("predictive-plot"), pol.data.predictive);
    const exp = await api("GET", `/sessions/${state.id}/export`);
    const points = exp.data.snapshots
      .filter((s) => s.estimated_return !== null && s.estimated_return !== undefined)
      .map((s) => [s.n_answers, s.estimated_return]);
    drawPlot(points, pol.data);
    const unscored = pol.data.predictive && pol.data.predictive.pending;
    if (pol.data.estimated_return === null || !pol.data.reference_returns || unscored) retryLearned();
  } catch (err) {
    showError(err.message);
  }
}

// Which kind of person the answers point to, where the learner keeps both models of a person:
// one who compares each run with what a target policy would do, or one who prefers the run
// that does better by a hidden reward of what they see (its three heaviest terms shown).
function showJudge(judge) {
  const box = $("judge");
  box.hidden = !judge;
  if (!judge) return;
  const p = judge.outcome_probability;
  const terms = Object.entries(judge.reward)
    .sort((a, b) => Math.abs(b[1]) - Math.abs(a[1])).slice(0, 3)
    .map(([name, w]) => `${name.replaceAll("_", " ")} ${w >= 0 ? "+" : "−"}${Math.abs(w).toFixed(1)}`);
  const shown = judge.reported === "outcome" ? "the policy planned for that reward" : "the policy closest to what you showed you want";
  const ahead = judge.looks_ahead == null ? "" :
    ` (looking past the steps shown to where each run leads: ${judge.looks_ahead.toFixed(2)})`;
  box.textContent = `How you judge, from your answers: by outcomes ${p.toFixed(2)}${ahead}, ` +
    `by a target behaviour ${(1 - p).toFixed(2)}. The reward you seem to want weighs ` +
    `${terms.join(", ")}. Shown above: ${shown}.`;
}

function drawPlot(points, policy) {
  const box = $("plot");
  if (!points.length) {
    box.textContent = "The return of the learned policy has not been estimated yet (it is computed in the background after each answer).";
    return;
  }
  const W = 700, H = 260, L = 70, R = 160, T = 20, B = 45;
  const refs = policy.reference_returns;
  const lines = refs ? [[refs.target, "target policy"], [refs.uniform, "random actions"]] : [];
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]).concat(lines.map((l) => l[0]));
  const x0 = 0, x1 = Math.max(1, ...xs);
  let y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (y1 - y0 < 1e-9) { y0 -= 1; y1 += 1; }
  const pad = 0.08 * (y1 - y0); y0 -= pad; y1 += pad;
  const sx = (x) => L + (x - x0) / (x1 - x0) * (W - L - R);
  const sy = (y) => T + (y1 - y) / (y1 - y0) * (H - T - B);
  const path = points.map((p, i) => `${i ? "L" : "M"}${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join("");
  const dots = points.map((p) => `<circle class="dot" r="3" cx="${sx(p[0]).toFixed(1)}" cy="${sy(p[1]).toFixed(1)}"><title>${p[0]} answers: ${p[1].toFixed(2)}</title></circle>`).join("");
  const fmt = (v) => Math.abs(v) >= 100 ? v.toFixed(0) : v.toFixed(2);
  const ticks = [y0, (y0 + y1) / 2, y1].map((v) => `<text x="${L - 6}" y="${sy(v) + 4}" text-anchor="end">${fmt(v)}</text>`).join("");
  const refLines = lines.map(([v, label]) => `<line class="ref" x1="${L}" y1="${sy(v).toFixed(1)}" x2="${W - R}" y2="${sy(v).toFixed(1)}"/>
    <text class="ref-label" x="${W - R + 6}" y="${sy(v) + 4}">${label} (${fmt(v)})</text>`).join("");
  const returns = state.domain && state.domain.return_note;
  const meaning = returns ? ` The return is ${returns}.` : "";
  box.innerHTML = `<svg viewBox="0 0 ${W} ${H}" role="img" aria-label="Estimated return of the learned policy against the number of answers">
    <line class="axis" x1="${L}" y1="${H - B}" x2="${W - R}" y2="${H - B}"/>
    <line class="axis" x1="${L}" y1="${T}" x2="${L}" y2="${H - B}"/>
    ${ticks}${refLines}
    <text x="${L}" y="${H - B + 16}" text-anchor="middle">0</text>
    <text x="${sx(x1)}" y="${H - B + 16}" text-anchor="middle">${x1}</text>
    <text x="${(L + W - R) / 2}" y="${H - 8}" text-anchor="middle">answers given</text>
    <text x="14" y="${(T + H - B) / 2}" transform="rotate(-90 14 ${(T + H - B) / 2})" text-anchor="middle">return of the learned policy</text>
    <path class="curve" d="${path}"/>${dots}
  </svg>
  <p class="note">Higher is better: the task's own score of the learned policy, averaged over
    ${policy.eval_episodes} runs (the learner never sees it). Latest: ${fmt(points[points.length - 1][1])}.${meaning}</p>`;
}

// ---- wiring -----------------------------------------------------------------------------------
function tokenFromHash(hash) {
  const m = /(?:^#|&)token=([^&]+)/.exec(hash);
  return m ? decodeURIComponent(m[1]) : null;
}

function route() {
  const m = /^\/sessions\/([^/]+)\/?$/.exec(location.pathname);
  if (!m) { showStart(); return; }
  const token = tokenFromHash(location.hash);
  if (!token) {
    showStart();
    showError("This session link has no key (#token=… at its end). Paste the full link below.");
    return;
  }
  openSession(decodeURIComponent(m[1]), token).catch((err) => showError(err.message));
}

$("start-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const f = new FormData(ev.target);
  const body = {
    domain: f.get("domain"), selector: f.get("selector"), expert: "human",
    max_queries: Number(f.get("max_queries")),
  };
  if (f.get("segment_length")) body.settings = { segment_length: Number(f.get("segment_length")) };
  const button = ev.target.querySelector("button[type=submit]");
  button.disabled = true;
  try {
    state.token = null;
    const { data } = await api("POST", "/sessions", body);
    history.pushState(null, "", `/sessions/${data.id}#token=${encodeURIComponent(data.token)}`);
    await openSession(data.id, data.token);
  } catch (err) {
    showError(err.message);
  } finally {
    button.disabled = false;
  }
});

$("resume-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  clearError();
  let url;
  try { url = new URL(new FormData(ev.target).get("link"), location.origin); } catch (_) {
    showError("That is not a link."); return;
  }
  if (!/^\/sessions\/[^/]+\/?$/.test(url.pathname) || !tokenFromHash(url.hash)) {
    showError("That link is not a session link: it should look like …/sessions/<id>#token=<key>.");
    return;
  }
  if (url.pathname === location.pathname) {  // only the fragment differs: no reload happens
    history.replaceState(null, "", url.pathname + url.hash);
    route();
  } else {
    location.assign(url.pathname + url.hash);
  }
});

for (const b of document.querySelectorAll(".choice")) {
  b.addEventListener("click", () => answer(b.dataset.choice));
}
document.addEventListener("keydown", (ev) => {
  if (ev.target instanceof HTMLInputElement || ev.altKey || ev.ctrlKey || ev.metaKey) return;
  const choice = ANSWER_KEYS[ev.key];
  if (choice && !$("query-view").hidden) { ev.preventDefault(); answer(choice); }
});
$("policy-frame").addEventListener("load", () => quietFrame($("policy-frame")));
$("learned").addEventListener("toggle", () => { if ($("learned").open && state.id) refreshLearned(); });
$("learned-refresh").addEventListener("click", refreshLearned);
window.addEventListener("popstate", route);

route();
