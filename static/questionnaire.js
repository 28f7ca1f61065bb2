// A study's questionnaire on the participant's page (stage "questionnaire"): the items as a
// form (a text box, a Likert scale's points, or a choice's options), sent as
// POST /participants/{id}/questionnaire {"answers": {id: value}}. Built with DOM calls, never
// from HTML strings: the items are the researcher's text, shown as text.
"use strict";

function questionField(q) {
  const box = document.createElement("fieldset");
  box.className = "question-item";
  box.dataset.question = q.id;
  const legend = document.createElement("legend");
  legend.textContent = q.text + (q.required ? " *" : "");
  box.append(legend);
  if (q.kind === "text") {
    const area = Object.assign(document.createElement("textarea"), { name: q.id, rows: 3, maxLength: 4000 });
    area.required = !!q.required;
    box.append(area);
    return box;
  }
  const values = q.kind === "likert" ? Array.from({ length: q.scale }, (_, i) => i + 1) : q.options;
  const row = document.createElement("div");
  row.className = q.kind === "likert" ? "likert" : "options";
  if (q.kind === "likert" && q.anchors) row.append(Object.assign(document.createElement("span"), { className: "anchor", textContent: q.anchors[0] }));
  for (const v of values) {
    const label = document.createElement("label");
    label.className = "inline";
    const input = Object.assign(document.createElement("input"), { type: "radio", name: q.id, value: String(v) });
    input.required = !!q.required;
    label.append(input, ` ${v}`);
    row.append(label);
  }
  if (q.kind === "likert" && q.anchors) row.append(Object.assign(document.createElement("span"), { className: "anchor", textContent: q.anchors[1] }));
  box.append(row);
  return box;
}

// Show the questionnaire of `info` (GET /participants/{id}) in `form`; `send(answers)` posts it.
function showQuestionnaire(form, info, send) {
  form.replaceChildren(...info.questions.map(questionField));
  const submit = Object.assign(document.createElement("button"), { type: "submit", className: "primary", textContent: "Continue" });
  const actions = document.createElement("div");
  actions.className = "actions";
  actions.append(submit);
  form.append(actions);
  form.onsubmit = (ev) => {
    ev.preventDefault();
    const data = new FormData(form), answers = {};
    for (const q of info.questions) {
      const v = data.get(q.id);
      if (v === null || v === "") continue;
      answers[q.id] = q.kind === "likert" ? Number(v) : String(v);
    }
    send(answers);
  };
}
