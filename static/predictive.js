// The predictive learning curve (core.predictive): how well the learner predicted each answer
// before it saw it, against the number of answers. Needs no target policy. Used by the
// dashboard (every participant and each condition's mean ± s.e.) and by the session page's
// "What it has learned" (one curve). Pure SVG strings; the page's CSP allows no inline style.
"use strict";

const PREDICTIVE_COLORS = ["#285ac8", "#dc6e14", "#2e9d4f", "#9b3fb5", "#c23b3b", "#1f9aa8",
                           "#8a6d1f", "#555555", "#d44f9a", "#4f6bd4", "#7aa02c", "#b07a2a"];

// One panel: series [{cls, color, pts: [[n, y]], title, data}] and bands [{color, upper, lower}]
// on x in [0, x1] and y in [y0, y1]; a dashed line at `chance` (what a coin would score).
function predictivePanel({ W, H, x1, y0, y1, ylabel, chance, chanceLabel, series, bands, aria, kind }) {
  const L = 60, R = 20, T = 14, B = 40;
  const sx = (x) => L + x / x1 * (W - L - R);
  const sy = (y) => T + (y1 - Math.min(y1, Math.max(y0, y))) / (y1 - y0) * (H - T - B);
  const path = (pts) => pts.map((p, i) => `${i ? "L" : "M"}${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join("");
  const fmtY = (v) => Math.abs(v) >= 10 ? v.toFixed(0) : v.toFixed(2);
  const ticks = [y0, (y0 + y1) / 2, y1].map((v) => `<text x="${L - 6}" y="${sy(v) + 4}" text-anchor="end">${fmtY(v)}</text>`).join("");
  const bandPaths = bands.filter((b) => b.upper.length > 1).map((b) => `<path class="band" fill="${b.color}" d="${path(b.upper.concat(b.lower.slice().reverse()))}Z"/>`).join("");
  const lines = series.map((s) => `<path class="${s.cls}" ${s.data} stroke="${s.color}" d="${path(s.pts)}"><title>${s.title}</title></path>`).join("");
  return `<svg viewBox="0 0 ${W} ${H}" role="img" data-kind="${kind}" aria-label="${aria}">
    <line class="axis" x1="${L}" y1="${H - B}" x2="${W - R}" y2="${H - B}"/>
    <line class="axis" x1="${L}" y1="${T}" x2="${L}" y2="${H - B}"/>
    ${ticks}
    <line class="ref" x1="${L}" y1="${sy(chance).toFixed(1)}" x2="${W - R}" y2="${sy(chance).toFixed(1)}"/>
    <text x="${W - R - 4}" y="${sy(chance) - 5}" text-anchor="end">${chanceLabel}</text>
    ${bandPaths}${lines}
    <text x="${L}" y="${H - B + 16}" text-anchor="middle">0</text>
    <text x="${sx(x1)}" y="${H - B + 16}" text-anchor="middle">${x1}</text>
    <text x="${(L + W - R) / 2}" y="${H - 6}" text-anchor="middle">answers given</text>
    <text x="12" y="${(T + H - B) / 2}" transform="rotate(-90 12 ${(T + H - B) / 2})" text-anchor="middle">${ylabel}</text>
  </svg>`;
}

// The y range of the mean log predictive panel: from the lowest value shown (at most ln ½) to 0.
function logRange(values) {
  const low = Math.min(Math.log(0.5), ...values);
  return [low - 0.08 * Math.abs(low), 0];
}

// The dashboard: res is GET /studies/{id}/results. Two panels, accuracy and mean log predictive.
function drawStudyPredictive(box, res) {
  const pred = res.predictive;
  const people = pred ? res.participants.filter((p) => !p.excluded && pred.participants[p.id] && pred.participants[p.id].curve.length) : [];
  if (!people.length) {
    box.innerHTML = `<p class="note">No prediction yet: each answer is scored once the learner's posterior for it is stored${pred && pred.pending ? ` (${pred.pending} answers still to score)` : ""}.</p>`;
    return;
  }
  const color = (i) => PREDICTIVE_COLORS[i % PREDICTIVE_COLORS.length];
  const x1 = Math.max(1, res.study.max_queries);
  const panel = (key, seKey, ylabel, chance, chanceLabel, [y0, y1], kind) => predictivePanel({
    W: 440, H: 300, x1, y0, y1, ylabel, chance, chanceLabel, kind,
    aria: `${ylabel} against answers, per participant and condition`,
    bands: pred.conditions.map((c) => {
      const pts = c.curve.filter((pt) => pt[seKey] !== null);
      return { color: color(c.index), upper: pts.map((pt) => [pt.n_answers, pt[key] + pt[seKey]]), lower: pts.map((pt) => [pt.n_answers, pt[key] - pt[seKey]]) };
    }),
    series: people.map((p) => ({
      cls: "person", color: color(p.condition), title: `participant ${p.number}`,
      data: `data-participant="${p.id}"`,
      pts: pred.participants[p.id].curve.map((pt) => [pt.n_answers, pt[key]]),
    })).concat(pred.conditions.filter((c) => c.curve.length).map((c) => ({
      cls: "mean", color: color(c.index), data: `data-condition="${c.index}"`,
      title: `condition ${c.index} (${c.selector}): mean of ${c.participants}`,
      pts: c.curve.map((pt) => [pt.n_answers, pt[key]]),
    }))),
  });
  const logs = [];
  for (const p of people) for (const pt of pred.participants[p.id].curve) logs.push(pt.mean_log);
  box.innerHTML = panel("accuracy", "accuracy_se", "answers predicted (running)", 0.5, "a coin", [0, 1], "accuracy") +
    panel("mean_log", "mean_log_se", "mean log predictive (running)", Math.log(0.5), "a coin (ln ½)", logRange(logs), "mean_log") +
    (pred.pending ? `<p class="note">${pred.pending} answers still to score (the next refresh goes on).</p>` : "");
}

// The session page: pred is GET /sessions/{id}/policy's "predictive".
function drawSessionPredictive(box, pred) {
  if (!pred || !pred.curve.length) {
    box.textContent = "How well the learner predicts your answers appears after your first A or B answer.";
    return;
  }
  const pts = pred.curve;
  const last = pts[pts.length - 1];
  const x1 = Math.max(1, last.n_answers);
  box.innerHTML = predictivePanel({
    W: 700, H: 220, x1, y0: 0, y1: 1, ylabel: "answers predicted", chance: 0.5,
    chanceLabel: "a coin", kind: "accuracy", bands: [],
    aria: "Share of your answers the learner predicted before it saw them, against answers",
    series: [{ cls: "curve", color: PREDICTIVE_COLORS[0], data: "", title: "running accuracy", pts: pts.map((p) => [p.n_answers, p.accuracy]) }],
  }) + `<p class="note">Before each of your answers, the learner gave the answer you then chose a
    probability; it predicted ${Math.round(100 * last.accuracy)} % of your ${pts.length} A/B answers
    (a coin: 50 %), mean log probability ${last.mean_log.toFixed(2)} (a coin: ${Math.log(0.5).toFixed(2)}).</p>`;
}
