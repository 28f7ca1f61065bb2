// The tpq page: start or resume a session, show each query's replay, send the answers.
// No framework, no build step. Talks to the REST API under /api/v1 (see /docs).
"use strict";

const API = "/api/v1";
const TASKS = {
  mountain_car: ["Mountain Car", "The car (box) should reach the green flag on the right hill. " +
    "Its engine is too weak to drive straight up: it has to rock back and forth. " +
    "The faint line is the path of the whole run."],
  cart_pole: ["Cart-Pole", "The pole should stay upright on the cart, and the cart between " +
    "the red limits. The faint line is the path of the pole's tip."],
  cart_pole_pymunk: ["Cart-Pole (pymunk)", "The pole should stay upright on the cart, and the " +
    "cart between the red limits. The faint line is the path of the pole's tip."],
  acrobot: ["Acrobot", "A two-link pendulum hangs from the dark pivot; only the elbow has a " +
    "motor. The red foot should swing up to the green target line. The faint line is the " +
    "foot's path."],
  acrobot_pymunk: ["Acrobot (pymunk)", "A two-link pendulum hangs from the dark pivot; only the " +
    "elbow has a motor. The red foot should swing up to the green target line."],
  bicycle: ["Bicycle", "Each run shows the bicycle from behind (the lean; past a red line it " +
    "falls, and is then drawn lying on the ground) and from above (the front wheel and handlebar " +
    "turning). The bicycle should not fall."],
};

// what the return on the "What it has learned" plot adds up
const RETURNS = {
  mountain_car: "−1 for every step before the car reaches the flag, so −500 means it never got there within 500 steps",
  cart_pole: "a penalty every step for the pole's tilt and the cart's distance from the centre, the largest once the pole has fallen",
  acrobot: "minus the foot's distance from the target point above the pivot, every step",
  bicycle: "a penalty every step for the lean, and a large one for falling over",
};
RETURNS.cart_pole_pymunk = RETURNS.cart_pole;
RETURNS.acrobot_pymunk = RETURNS.acrobot;

const state = {
  id: null, token: null, session: null, query: null, shownAt: 0,
  busy: false, pollTimer: null, spareTimer: null, spareAfter: null, learnedTimer: null,
};

const $ = (id) => document.getElementById(id);
window.tpqTimings = [];

// ---- errors, in words ------------------------------------------------------------------------
function showError(message) {
  const box = $("error");
  box.textContent = message;
  box.hidden = false;
}
function clearError() { $("error").hidden = true; }

function describe(detail) {
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {  // FastAPI validation errors
    return detail.map((d) => `${(d.loc || []).slice(1).join(".") || "request"}: ${d.msg}`).join("; ");
  }
  return JSON.stringify(detail);
}

class ApiError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

const WHAT = {
  401: "The session's key is missing from the link.",
  403: "The key in this link does not open this session.",
  404: "There is no such session (or query) on this server.",
  409: "The server refused this:",
  422: "The server could not accept the request:",
};

async function api(method, path, body) {
  let resp;
  try {
    resp = await fetch(API + path, {
      method,
      headers: Object.assign(
        { "Accept": "application/json" },
        body !== undefined ? { "Content-Type": "application/json" } : {},
        state.token ? { "Authorization": "Bearer " + state.token } : {}),
      body: body !== undefined ? JSON.stringify(body) : undefined,
    });
  } catch (err) {
    throw new ApiError(0, `Cannot reach the server (${err.message}). Check your connection and reload.`);
  }
  let data = null;
  try { data = await resp.json(); } catch (_) { /* empty or non-JSON body */ }
  if (!resp.ok) {
    const detail = data && data.detail !== undefined ? describe(data.detail) : resp.statusText;
    const lead = WHAT[resp.status] || `The server answered with an error (HTTP ${resp.status}):`;
    throw new ApiError(resp.status, `${lead} ${detail}`);
  }
  return { status: resp.status, data };
}

// ---- views ----------------------------------------------------------------------------------
function showStart() {
  $("start-view").hidden = false;
  $("query-view").hidden = true;
}

function sessionUrl() {
  return `${location.origin}/sessions/${state.id}#token=${encodeURIComponent(state.token)}`;
}

// A viser client playing `url`: a signed, minutes-long link to one replay, as the API hands it
// out (replay_url, next_replay_url). The token never goes into a URL: it stays in the fragment
// and the Authorization header, so it never reaches the server's access log.
function replaySrc(url) {
  return `/viser-client/index.html?playbackPath=${encodeURIComponent(url)}&hideViserLogo`;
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
  const [name, note] = TASKS[data.domain] || [data.domain, ""];
  $("task-name").textContent = `${name} · ${data.selector}`;
  $("task-note").textContent = note;
  renderProgress();
  await nextQuery();
}

// Ask for the next query until it is ready: the server holds each request open until the query
// is stored (a long poll, ?wait=), and answers 202 if it is still being prepared after that.
async function nextQuery() {
  clearTimeout(state.pollTimer);
  setButtons(false);
  let wait = 0;  // the first ask answers at once, so the "preparing" note shows without delay
  for (;;) {
    let res;
    try {
      res = await api("GET", `/sessions/${state.id}/query?wait=${wait}`);
    } catch (err) {
      if (err.status === 409) { await finished(); return; }
      throw err;
    }
    if (res.status === 200) { showQuery(res.data); return; }
    if (state.answered) state.answered.polls += 1;
    $("replay-wait").hidden = false;
    wait = 20;
  }
}

// Two viser clients take turns: while the person watches query q in the current one, the spare
// one starts up (script, WebGL) with the replay of "the query after q", which the server holds
// back until that query exists. After the answer the spare simply becomes the current one.
function showQuery(q) {
  const [current, spare] = [document.querySelector("#replay iframe.current"),
                            document.querySelector("#replay iframe.spare")];
  let shown = current;
  if (state.query && state.query.id === q.id) {
    // the same query again (e.g. after an error): keep it
  } else if (state.query && state.spareAfter === state.query.id && q.index === state.query.index + 1) {
    spare.classList.replace("spare", "current");
    current.classList.replace("current", "spare");
    spare.removeAttribute("aria-hidden");
    current.setAttribute("aria-hidden", "true");
    current.src = "about:blank";
    current.classList.remove("leaving");
    shown = spare;
  } else {
    current.src = replaySrc(q.replay_url);
    current.classList.remove("leaving");
  }
  state.query = q;
  $("replay").dataset.queryId = String(q.id);
  shown.dataset.queryId = String(q.id);
  // start the spare a moment later, so that it does not slow down the replay just shown
  clearTimeout(state.spareTimer);
  state.spareAfter = null;
  state.spareTimer = setTimeout(() => {
    if (state.query !== q || q.index + 1 >= state.session.max_queries) return;
    const next = document.querySelector("#replay iframe.spare");
    next.src = replaySrc(q.next_replay_url);
    state.spareAfter = q.id;
  }, 700);
  $("replay-wait").hidden = true;
  state.shownAt = performance.now();
  if (state.answered) {  // for the browser test's latency report (ms since the key or click)
    const a = state.answered;
    window.tpqTimings.push({ at: a.t0, stored: a.stored - a.t0, shown: state.shownAt - a.t0,
                             polls: a.polls, spare: shown !== current });
    state.answered = null;
  }
  state.busy = false;
  setButtons(true);
  renderProgress();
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
  try {
    await api("POST", `/sessions/${state.id}/queries/${q.id}/answer`, { choice, response_ms });
    state.answered = { t0, stored: performance.now(), polls: 0 };
    state.session.answers += 1;
    renderProgress();
    $("replay-wait").hidden = false;
    // stop painting the answered replay: frees the CPU for the next one (software WebGL)
    document.querySelector("#replay iframe.current").classList.add("leaving");
    await nextQuery();
    if ($("learned").open) refreshLearned();
  } catch (err) {
    showError(err.message);
    for (const f of document.querySelectorAll("#replay iframe")) f.classList.remove("leaving");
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
    const exp = await api("GET", `/sessions/${state.id}/export`);
    const points = exp.data.snapshots
      .filter((s) => s.estimated_return !== null && s.estimated_return !== undefined)
      .map((s) => [s.n_answers, s.estimated_return]);
    drawPlot(points, pol.data);
    if (pol.data.estimated_return === null || !pol.data.reference_returns) retryLearned();
  } catch (err) {
    showError(err.message);
  }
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
  const meaning = RETURNS[policy.domain] ? ` The return is ${RETURNS[policy.domain]}.` : "";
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
  const choice = { ArrowLeft: "A", ArrowRight: "B", ArrowDown: "equal" }[ev.key];
  if (choice && !$("query-view").hidden) { ev.preventDefault(); answer(choice); }
});
// The viser client warns about software WebGL (machines without a GPU); the person can do
// nothing about it and it covers run A, so it is hidden (the replay is same-origin).
function quiet(frame) {
  try {
    const style = frame.contentDocument.createElement("style");
    style.textContent = "#webgl-software-rendering { display: none !important; }";
    frame.contentDocument.head.appendChild(style);
  } catch (_) { /* not same-origin */ }
}
$("policy-frame").addEventListener("load", () => quiet($("policy-frame")));
// keys keep working after a click into the replay (the iframe would otherwise take them)
for (const frame of document.querySelectorAll("#replay iframe")) {
  frame.addEventListener("load", () => {
    quiet(frame);
    try {
      frame.contentWindow.addEventListener("keydown", (ev) => {
        const choice = { ArrowLeft: "A", ArrowRight: "B", ArrowDown: "equal" }[ev.key];
        if (choice && frame.classList.contains("current")) { ev.preventDefault(); answer(choice); }
      });
    } catch (_) { /* another origin: keys work only outside the replay */ }
  });
}
$("learned").addEventListener("toggle", () => { if ($("learned").open && state.id) refreshLearned(); });
$("learned-refresh").addEventListener("click", refreshLearned);
window.addEventListener("popstate", route);

route();
