// The researcher's dashboard: studies, enrolment per condition, every participant, the
// learned policy's return against answers per participant and per condition (Figure 1 from
// people), and the downloads. Every call sends the admin token (kept in sessionStorage).
"use strict";

const TOKEN_KEY = "tpq-admin-token";
const state = { token: sessionStorage.getItem(TOKEN_KEY), study: null, timer: null };
const api = makeApi(() => state.token);
const COLORS = ["#285ac8", "#dc6e14", "#2e9d4f", "#9b3fb5", "#c23b3b", "#1f9aa8", "#8a6d1f",
                "#555555", "#d44f9a", "#4f6bd4", "#7aa02c", "#b07a2a"];
const REFRESH_MS = 5000;
// a colour square as SVG (a presentation attribute: the page's CSP allows no inline style)
const swatch = (i) => `<svg class="swatch" width="11" height="11" aria-hidden="true"><rect width="11" height="11" fill="${COLORS[i % COLORS.length]}"/></svg>`;

const esc = (v) => String(v ?? "").replace(/[&<>"']/g, (c) => (
  { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
const fmt = (v) => v === null || v === undefined ? "–" : Math.abs(v) >= 100 ? v.toFixed(0) : v.toFixed(2);
const utc = (iso) => iso ? iso.replace("T", " ").slice(0, 19) : "";

// The new-study form's tasks and selectors, as the server lists them (GET /api/v1/domains,
// /selectors): every usable task (the first selected), a condition per selector (those the
// server suggests checked).
async function fillStudyForm() {
  const form = $("study-form");
  if (form.dataset.filled) return;
  const [domains, selectors] = await Promise.all([listDomains(api), listSelectors(api)]);
  form.dataset.filled = "1";
  for (const d of domains.domains) {
    const origin = d.origin === "built-in" ? "" : ` (from ${d.origin})`;
    $("study-domain").append(new Option(`${d.title}${origin}`, d.name));
  }
  for (const sel of selectors.selectors) {
    const label = document.createElement("label");
    label.className = "inline";
    const input = Object.assign(document.createElement("input"), {
      type: "checkbox", name: "selector", value: sel.name,
      checked: selectors.study_default.includes(sel.name) });
    label.title = `${sel.title}: ${sel.description}`;
    label.append(input, ` ${sel.name}`);
    $("study-selectors").append(label);
  }
}

async function openDashboard() {
  $("login-form").hidden = !!state.token;
  $("studies-view").hidden = !state.token;
  if (!state.token) return;
  try {
    await fillStudyForm();
    await listStudies();
    const m = /(?:^#|&)study=([0-9a-f]+)/.exec(location.hash);
    if (m) await openStudy(m[1]);
  } catch (err) {
    showError(err.message);
    if (err.status === 401 || err.status === 403) logout();
  }
}

function logout() {
  sessionStorage.removeItem(TOKEN_KEY);
  state.token = null;
  clearTimeout(state.timer);
  $("study-view").hidden = true;
  openDashboard();
}

async function listStudies() {
  const { data } = await api("GET", "/studies");
  const body = $("studies").querySelector("tbody");
  body.innerHTML = data.map((s) => `<tr data-id="${esc(s.id)}" class="${state.study === s.id ? "selected" : ""}">
    <td>${esc(s.name)}</td><td>${esc(s.domain)}</td><td>${esc(s.status)}</td>
    <td>${s.enrolled} / ${s.participants_per_condition * s.conditions.length}</td>
    <td>${s.completed}</td><td>${utc(s.created_at)}</td></tr>`).join("");
  $("no-studies").hidden = data.length > 0;
  for (const tr of body.querySelectorAll("tr")) {
    tr.addEventListener("click", () => {
      history.replaceState(null, "", `#study=${tr.dataset.id}`);
      openStudy(tr.dataset.id).catch((err) => showError(err.message));
    });
  }
}

async function openStudy(id) {
  state.study = id;
  clearTimeout(state.timer);
  await refresh();
}

async function refresh() {
  const id = state.study;
  if (!id) return;
  const { data } = await api("GET", `/studies/${id}/results`);
  if (state.study !== id) return;
  renderStudy(data);
  await listStudies();
  clearTimeout(state.timer);
  state.timer = setTimeout(() => refresh().catch((err) => showError(err.message)), REFRESH_MS);
}

function renderStudy(res) {
  const s = res.study;
  $("study-view").hidden = false;
  $("study-title").textContent = `${s.name} · ${s.domain}`;
  const status = $("study-status");
  status.textContent = s.status;
  status.className = `status ${s.status}`;
  const join = location.origin + s.join_url;
  $("join-link").href = join;
  $("join-link").textContent = join;
  $("pause").disabled = s.status !== "open";
  $("resume").disabled = s.status !== "paused";
  $("close").disabled = s.status === "closed";
  const form = $("exclude-form");
  if (document.activeElement !== form.elements.min_check_pass) form.elements.min_check_pass.value = s.min_check_pass;
  $("conditions").querySelector("tbody").innerHTML = s.conditions.map((c) => {
    const kept = res.conditions[c.index].participants;
    return `<tr><td>${swatch(c.index)} ${c.index}</td>
      <td>${esc(c.selector)}${c.settings ? ` <span class="note">(${esc(Object.entries(c.settings).map(([k, v]) => `${k}=${v}`).join(", "))})</span>` : ""}</td>
      <td>${c.enrolled} / ${c.target}</td><td>${c.completed}</td><td>${kept}</td></tr>`;
  }).join("");
  $("participants").querySelector("tbody").innerHTML = res.participants.map((p) => {
    const last = p.curve.length ? p.curve[p.curve.length - 1][1] : null;
    const checks = p.checks_answered ? `${p.checks_passed} / ${p.checks_answered}` : "–";
    return `<tr data-participant="${esc(p.id)}" class="${p.excluded ? "excluded" : ""}">
      <td>${p.number}</td><td>${esc(p.external_id || "")}</td>
      <td>${swatch(p.condition)} ${p.condition} (${esc(p.selector)})</td>
      <td>${esc(p.stage)}${p.session_status === "failed" ? " (learner failed)" : ""}</td>
      <td>${p.answers}</td><td>${p.median_response_ms === null ? "–" : (p.median_response_ms / 1000).toFixed(1)}</td>
      <td>${checks}</td><td>${fmt(last)}</td><td>${predicted(res, p.id)}</td>
      <td>${p.outcome_probability === null || p.outcome_probability === undefined ? "–" : p.outcome_probability.toFixed(2)}</td>
      <td>${p.excluded ? "left out" : "in"}</td>
      <td>${RETURNABLE.includes(p.stage) ? `<button type="button" class="mark-returned" data-participant="${esc(p.id)}" title="they returned their place on the panel: it goes to a replacement">Mark returned</button>` : ""}
        <button type="button" class="delete-data" data-participant="${esc(p.id)}" title="delete everything of this participant at their request (the deletion is logged)">Delete data</button></td></tr>`;
  }).join("");
  drawFigure(res);
  drawStudyPredictive($("predictive"), res);
  showCalibration(res.calibration);
}

// The agreement between participants on the shared calibration pairs (Krippendorff's α).
function showCalibration(cal) {
  const box = $("calibration");
  box.hidden = !cal;
  if (!cal) return;
  const a = (x) => x === null ? "–" : x.toFixed(2);
  const per = cal.conditions.map((c) => `${c.index} (${esc(c.selector)}): ${a(c.alpha)} over ${c.raters}`).join("; ");
  box.textContent = `Agreement on the ${cal.pairs} calibration pairs every participant answers ` +
    `(Krippendorff's α, A = 1, can't tell = ½, B = 0): ${a(cal.overall.alpha)} over ` +
    `${cal.overall.raters} participants (nominal: ${a(cal.overall.alpha_nominal)}). Per condition: ${per}.`;
}

// The participant's running share of answers predicted (static/predictive.js), or "–".
function predicted(res, id) {
  const mine = res.predictive && res.predictive.participants[id];
  return mine && mine.curve.length ? mine.curve[mine.curve.length - 1].accuracy.toFixed(2) : "–";
}

function drawFigure(res) {
  const box = $("figure");
  const people = res.participants.filter((p) => p.curve.length);
  if (!people.length) {
    box.innerHTML = `<p class="note">No estimate yet: the learned policy's return is estimated in the background after each answer.</p>`;
    return;
  }
  const W = 900, H = 340, L = 70, R = 170, T = 20, B = 45;
  const refs = res.reference_returns;
  const lines = refs ? [[refs.target, "target policy"], [refs.uniform, "random actions"]] : [];
  const xs = [res.study.max_queries], ys = lines.map((l) => l[0]);
  for (const p of people) for (const [n, r] of p.curve) { xs.push(n); ys.push(r); }
  for (const c of res.conditions) for (const pt of c.curve) {
    if (pt.se !== null) ys.push(pt.mean - pt.se, pt.mean + pt.se);
  }
  const x1 = Math.max(1, ...xs);
  let y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (y1 - y0 < 1e-9) { y0 -= 1; y1 += 1; }
  const pad = 0.08 * (y1 - y0); y0 -= pad; y1 += pad;
  const sx = (x) => L + x / x1 * (W - L - R);
  const sy = (y) => T + (y1 - y) / (y1 - y0) * (H - T - B);
  const path = (pts) => pts.map((p, i) => `${i ? "L" : "M"}${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join("");
  const color = (i) => COLORS[i % COLORS.length];
  const personLines = people.filter((p) => !p.excluded).map((p) => `<path class="person" data-participant="${esc(p.id)}" stroke="${color(p.condition)}" d="${path(p.curve)}"><title>participant ${p.number}</title></path>`).join("");
  const bands = res.conditions.map((c) => {
    const pts = c.curve.filter((pt) => pt.se !== null);
    if (pts.length < 2) return "";
    const upper = pts.map((pt) => [pt.n_answers, pt.mean + pt.se]);
    const lower = pts.map((pt) => [pt.n_answers, pt.mean - pt.se]).reverse();
    return `<path class="band" fill="${color(c.index)}" d="${path(upper.concat(lower))}Z"/>`;
  }).join("");
  const means = res.conditions.filter((c) => c.curve.length).map((c) => `<path class="mean" data-condition="${c.index}" stroke="${color(c.index)}" d="${path(c.curve.map((pt) => [pt.n_answers, pt.mean]))}"><title>condition ${c.index} (${esc(c.selector)}): mean of ${c.participants}</title></path>`).join("");
  const legend = res.conditions.map((c) => `<span class="legend-item">${swatch(c.index)} ${c.index}: ${esc(c.selector)} (n = ${c.participants})</span>`).join("");
  const refLines = lines.map(([v, label]) => `<line class="ref" x1="${L}" y1="${sy(v).toFixed(1)}" x2="${W - R}" y2="${sy(v).toFixed(1)}"/><text x="${W - R + 10}" y="${sy(v) + 4}">${label} (${fmt(v)})</text>`).join("");
  const ticks = [y0, (y0 + y1) / 2, y1].map((v) => `<text x="${L - 6}" y="${sy(v) + 4}" text-anchor="end">${fmt(v)}</text>`).join("");
  box.innerHTML = `<p class="legend">${legend}</p><svg viewBox="0 0 ${W} ${H}" role="img" aria-label="Estimated return of the learned policy against answers, per participant and condition">
    <line class="axis" x1="${L}" y1="${H - B}" x2="${W - R}" y2="${H - B}"/>
    <line class="axis" x1="${L}" y1="${T}" x2="${L}" y2="${H - B}"/>
    ${ticks}${refLines}${bands}${personLines}${means}
    <text x="${L}" y="${H - B + 16}" text-anchor="middle">0</text>
    <text x="${sx(x1)}" y="${H - B + 16}" text-anchor="middle">${x1}</text>
    <text x="${(L + W - R) / 2}" y="${H - 8}" text-anchor="middle">answers given</text>
    <text x="14" y="${(T + H - B) / 2}" transform="rotate(-90 14 ${(T + H - B) / 2})" text-anchor="middle">estimated return</text>
  </svg>`;
}

// the stages a researcher can mark "returned" (db.studies: unfinished, or timed out)
const RETURNABLE = ["consent", "instructions", "tasks", "timed_out", "expired"];

async function markReturned(participant) {
  clearError();
  try {
    await api("PATCH", `/studies/${state.study}/participants/${participant}`, { stage: "returned" });
    await refresh();
  } catch (err) { showError(err.message); }
}

async function deleteData(participant) {
  const by = prompt("Delete all of this participant's data, at their request? It cannot be " +
                    "undone; the study's log keeps that it was done. At whose request?");
  if (by === null) return;
  clearError();
  try {
    await api("DELETE", `/studies/${state.study}/participants/${participant}?requested_by=${encodeURIComponent(by.slice(0, 200))}`);
    await refresh();
  } catch (err) { showError(err.message); }
}

async function setStatus(status) {
  clearError();
  try {
    await api("PATCH", `/studies/${state.study}`, { status });
    await refresh();
  } catch (err) { showError(err.message); }
}

// A download the browser saves, fetched with the token in the header (never in a URL).
async function download(path, filename) {
  clearError();
  const resp = await fetch(API + path, { headers: { "Authorization": "Bearer " + state.token } });
  if (!resp.ok) { showError(`The download failed (HTTP ${resp.status}).`); return; }
  const url = URL.createObjectURL(await resp.blob());
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

$("login-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  clearError();
  state.token = new FormData(ev.target).get("token");
  sessionStorage.setItem(TOKEN_KEY, state.token);
  ev.target.reset();
  openDashboard();
});
$("logout").addEventListener("click", logout);
$("pause").addEventListener("click", () => setStatus("paused"));
$("resume").addEventListener("click", () => setStatus("open"));
$("close").addEventListener("click", () => {
  if (confirm("Close the study? A closed study takes no new participants, ever.")) setStatus("closed");
});
$("participants").addEventListener("click", (ev) => {
  const b = ev.target.closest("button.mark-returned");
  if (b && confirm("Mark this participant returned? Their place goes to a replacement.")) {
    markReturned(b.dataset.participant);
  }
  const d = ev.target.closest("button.delete-data");
  if (d) deleteData(d.dataset.participant);
});
$("csv").addEventListener("click", () => download(`/studies/${state.study}/answers.csv`, `study-${state.study}-answers.csv`));
$("questionnaire-csv").addEventListener("click", () => download(`/studies/${state.study}/questionnaire.csv`, `study-${state.study}-questionnaire.csv`));
$("json").addEventListener("click", () => download(`/studies/${state.study}/export`, `study-${state.study}.json`));
$("exclude-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  try {
    await api("PATCH", `/studies/${state.study}`, { min_check_pass: Number(new FormData(ev.target).get("min_check_pass")) });
    await refresh();
  } catch (err) { showError(err.message); }
});
$("study-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  clearError();
  const f = new FormData(ev.target);
  const body = {
    name: f.get("name"), domain: f.get("domain"),
    // the steps per run, if given, are every condition's (segment_length; empty: the task's K)
    conditions: f.getAll("selector").map((selector) => (f.get("segment_length")
      ? { selector, settings: { segment_length: Number(f.get("segment_length")) } }
      : { selector })),
    participants_per_condition: Number(f.get("participants_per_condition")),
    max_queries: Number(f.get("max_queries")),
    practice_queries: Number(f.get("practice_queries") || 0),
    check_rate: Number(f.get("check_rate") || 0),
    instructions: f.get("instructions"), consent: f.get("consent"),
  };
  if (f.get("seed")) body.seed = Number(f.get("seed"));
  if (f.get("completion_url")) body.completion_url = f.get("completion_url");
  const codes = {};
  for (const outcome of ["completed", "declined", "screened_out", "timed_out"]) {
    if (f.get(`code_${outcome}`)) codes[outcome] = f.get(`code_${outcome}`);
  }
  if (Object.keys(codes).length) body.completion_codes = codes;
  for (const limit of ["time_limit_s", "inactivity_limit_s"]) {
    if (f.get(limit)) body[limit] = Number(f.get(limit));
  }
  const origins = String(f.get("frame_origins") || "").split(/\s+/).filter(Boolean);
  if (origins.length) body.frame_origins = origins;
  try {
    const { data } = await api("POST", "/studies", body);
    $("new-study").open = false;
    history.replaceState(null, "", `#study=${data.id}`);
    await openStudy(data.id);
  } catch (err) { showError(err.message); }
});

openDashboard();
