// A study participant's page: consent, instructions, practice pairs, the questions, the
// completion code. Reads the participant id from the path and the key from the fragment
// (#token=...), which the join link's redirect put there and the browser never sends.
// It never learns the condition, the selector or which pairs are attention checks.
"use strict";

const state = { id: null, token: null, info: null, step: null, shownAt: 0, busy: false,
                early: null, answeredAt: null };
const api = makeApi(() => state.token);
const viewing = new PairViewing();  // static/viewing.js
const player = new ReplayPlayer($("replay"), (choice) => answer(choice));
// answer -> next pair in front, and -> two frames of its viser client painted (ms), for the
// browser benchmark (scripts/browser_latency.py)
window.tpqTimings = [];
window.tpqPaints = [];

function notePaint(t0, early) {
  // the replay now in front, once its recording has arrived: two of its frames painted since
  const f = player.current(), src = f.src;
  const path = new URL(decodeURIComponent(new URL(src).searchParams.get("playbackPath") || ""),
                       location.origin).pathname;
  const poll = () => {
    if (player.current() !== f || f.src !== src) return;  // replaced meanwhile
    let w = null;
    try { w = f.contentWindow; } catch (_) { return; }
    const arrived = w && w.location.href === src && w.performance.getEntriesByType("resource")
      .some((e) => e.name.includes(path) && e.responseEnd > 0);
    if (!arrived) { setTimeout(poll, 5); return; }
    w.requestAnimationFrame(() => w.requestAnimationFrame(
      () => window.tpqPaints.push({ ms: performance.now() - t0, early })));
  };
  poll();
}
const VIEWS = ["consent-view", "instructions-view", "task-view", "done-view", "declined-view",
               "expired-view", "questionnaire-view", "ended-view"];

function show(view) {
  for (const v of VIEWS) $(v).hidden = v !== view;
}

function setButtons(enabled) {
  for (const b of document.querySelectorAll(".choice")) b.disabled = !enabled;
}

async function load() {
  const { data } = await api("GET", `/participants/${state.id}`);
  state.info = data;
  const task = await domainInfo(api, data.domain);
  $("study-name").textContent = data.study_name;
  $("task-name").textContent = task.title;
  $("task-note").textContent = task.replay_note;
  $("task-about").textContent = task.replay_note;
  state.dt = task.dt;
  switch (data.stage) {
    case "consent":
      $("consent-text").innerHTML = data.consent_html;  // safe HTML, rendered by the server
      show("consent-view");
      break;
    case "instructions":
      $("instructions-text").innerHTML = data.instructions_html;
      if (data.practice_steps) {
        $("practice-about").hidden = false;
        $("practice-about").textContent = `The first ${data.practice_steps} pair` +
          `${data.practice_steps > 1 ? "s are" : " is"} practice: ${data.practice_steps > 1 ? "they do" : "it does"} not count.`;
      }
      show("instructions-view");
      break;
    case "questionnaire":  // static/questionnaire.js
      $("questionnaire-title").textContent = data.questionnaire === "before"
        ? "Before you begin: a few questions" : "Last: a few questions";
      showQuestionnaire($("questionnaire-form"), data,
                        (answers) => act("POST", "questionnaire", { answers }));
      show("questionnaire-view");
      break;
    case "practice":
    case "questions":
      show("task-view");
      await nextStep();
      break;
    case "complete":
      show("done-view");
      break;
    case "expired":
      show("expired-view");
      break;
    case "declined":
      show("declined-view");
      break;
    default:  // timed out, returned, screened out (outcome.js)
      showEnded(data.stage);
      show("ended-view");
  }
  showOutcome(data);  // the code, and back to the panel, once the path has ended
}

function renderProgress() {
  const info = state.info, st = state.step;
  if (!info || !st) return;
  const practice = info.practice_steps;
  $("progress").textContent = st.practice
    ? `Practice ${st.step + 1} of ${practice}`
    : `Question ${st.step - practice + 1} of ${st.total_steps - practice}`;
  $("practice-note").hidden = !st.practice;
  $("instruction").hidden = !st.instruction;  // an instructed-response item
  $("instruction").textContent = st.instruction || "";
}

// Ask for the step's pair until it is ready (a long poll, longPoll in api.js); a 409: the
// participant is past the tasks, and their page says where they stand.
async function nextStep() {
  setButtons(false);
  let st;
  try {
    st = await longPoll(api, `/participants/${state.id}/step`, state.early ? LONG_POLL_S : 0,
                        () => { if (!state.early) $("replay-wait").hidden = false; });
  } catch (err) {
    if (err.status === 409) { await load(); return; }
    throw err;
  }
  showStep(st);
}

const stepKey = (step) => `${state.id}:${step}`;

// The next pair plays the moment the participant answers where it is known already: the next
// step's pair when it does not depend on the answer (next_known), or the answer's branch (the
// question the learner prepared for "A" or "B"), checked by its digest once the step arrives.
function showStep(st) {
  const early = state.early;
  state.early = null;
  const key = stepKey(st.step);
  const matched = early && (early.key === key || early.digest === st.digest);
  if (matched) player.rename(key); else player.show(key, st.replay_url);
  state.step = st;
  $("replay").dataset.step = String(st.step);
  player.preload(0, stepKey(st.step + 1), st.next_replay_url);
  if (st.step + 1 < st.total_steps && !st.next_known) loadBranches(st);
  $("replay-wait").hidden = true;
  const now = performance.now();
  state.shownAt = matched ? early.at : now;
  if (state.answeredAt !== null) {
    if (!matched) notePaint(state.answeredAt, false);
    window.tpqTimings.push({ at: state.answeredAt, shown: state.shownAt - state.answeredAt,
                             confirmed: now - state.answeredAt, early: !!matched,
                             step: st.step });
    state.answeredAt = null;
  }
  state.busy = false;
  viewing.start(st, state.shownAt, state.dt, state.info.min_view_s);
  enableWhenViewed();
  renderProgress();
}

// The answer buttons work once the pair has been in front for the study's min_view_s.
function enableWhenViewed() {
  clearTimeout(state.viewTimer);
  const ready = viewing.ready();
  setButtons(ready);
  if (!ready) state.viewTimer = setTimeout(enableWhenViewed, 100);
}

async function loadBranches(st) {
  let res;
  try {
    res = await api("GET", `/participants/${state.id}/branches?step=${st.step}&wait=${LONG_POLL_S}`);
  } catch (_) { return; }
  if (state.step === st) player.preloadBranches(res.data, st.step);
}

function showEarly(st, choice) {
  const next = stepKey(st.step + 1);
  if (st.next_known && player.ready(next)) {
    player.show(next, null);
    return { key: next, at: performance.now() };
  }
  return player.showBranch(choice);
}

async function answer(choice) {
  if (state.busy || !state.step || $("task-view").hidden || !viewing.ready()) return;
  state.busy = true;
  setButtons(false);
  clearError();
  const st = state.step;
  state.answeredAt = window.tpqAnswerAt = performance.now();
  const response_ms = Math.max(0, Math.round(state.answeredAt - state.shownAt));
  const watched = viewing.summary();
  state.early = st.step + 1 < st.total_steps ? showEarly(st, choice) : null;
  if (state.early) notePaint(state.answeredAt, true); else player.leave();
  try {
    const { data } = await api("POST", `/participants/${state.id}/answer`,
                               { step: st.step, choice, response_ms, ...watched });
    if (["complete", "questionnaire", "screened_out"].includes(data.stage)) { await load(); return; }
    if (!state.early) $("replay-wait").hidden = false;
    await nextStep();
  } catch (err) {
    if (err.status === 409 && await pathEnded(api, state.id)) { await load(); return; }
    showError(err.message);
    if (state.early) {  // the answer was not stored: the answered pair again
      state.early = null;
      player.show(stepKey(st.step), st.replay_url);
    }
    player.stay();
    state.busy = false;
    setButtons(true);
  }
}

async function act(method, path, body) {
  clearError();
  try {
    await api(method, `/participants/${state.id}/${path}`, body);
    await load();
  } catch (err) {
    showError(err.message);  // a 429 (the study is busy) says when to try again
    if (err.status === 409) await load();  // e.g. the place expired meanwhile
  }
}

$("agree").addEventListener("click", () => act("POST", "consent", { agree: true }));
$("decline").addEventListener("click", () => act("POST", "consent", { agree: false }));
$("begin").addEventListener("click", () => act("POST", "begin"));
for (const b of document.querySelectorAll(".choice")) {
  b.addEventListener("click", () => answer(b.dataset.choice));
}
document.addEventListener("keydown", (ev) => {
  if (ev.target instanceof HTMLInputElement || ev.target instanceof HTMLTextAreaElement || ev.altKey || ev.ctrlKey || ev.metaKey) return;
  const choice = ANSWER_KEYS[ev.key];
  if (choice && !$("task-view").hidden) { ev.preventDefault(); answer(choice); }
});

(function start() {
  const m = /^\/participate\/([^/]+)\/?$/.exec(location.pathname);
  const t = /(?:^#|&)token=([^&]+)/.exec(location.hash);
  if (!m || !t) {
    showError("This link is incomplete: open the study's link again (the one you were given).");
    return;
  }
  state.id = decodeURIComponent(m[1]);
  state.token = decodeURIComponent(t[1]);
  $("own-link").href = location.href;
  $("own-link").textContent = location.href;
  load().catch((err) => showError(err.message));
})();
