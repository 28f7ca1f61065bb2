// The end of a study participant's path (study.js calls these): what the page says for the
// ways it ends besides completing and declining, then the code for the way it ended and the
// way back to the panel: the study's completion link (Prolific and the like), or the form
// that MTurk's ExternalQuestion takes (completion_form). Both go a moment after the code is
// shown, so that a participant can note it.
"use strict";

const RETURN_DELAY_MS = 2500;
const ENDED = {
  timed_out: ["Time is up", "The time for this study has run out, so nothing more is asked. " +
              "Thank you for your answers."],
  returned: ["This place was returned", "Your place in this study was returned, so nothing " +
             "more is asked. You may close this page."],
  screened_out: ["Thank you", "Your answers to the attention checks did not meet this " +
                 "study's requirement, so your participation ends here and nothing more is " +
                 "asked. You may close this page."],
};

function showEnded(stage) {
  const [title, text] = ENDED[stage] || ["Thank you", "Nothing more is asked."];
  $("ended-title").textContent = title;
  $("ended-text").textContent = text;
}

// Whether the participant's path has ended meanwhile (an answer refused with 409: timed out,
// or marked returned, while the pair was shown).
async function pathEnded(api, id) {
  try {
    const { data } = await api("GET", `/participants/${id}`);
    return !["practice", "questions"].includes(data.stage);
  } catch (_) {
    return false;
  }
}

let outcomeSent = false;

function showOutcome(data) {
  const code = data.completion_code;
  $("outcome").hidden = !code;
  if (!code || outcomeSent) return;
  $("completion-code").textContent = code;
  const form = data.completion_form;
  if (form) {
    const f = $("completion-form");
    f.action = form.action;
    f.replaceChildren(...Object.entries(form.fields).map(([name, value]) => {
      const input = document.createElement("input");
      Object.assign(input, { type: "hidden", name, value });
      return input;
    }));
    $("completion-submit-line").hidden = false;
    $("completion-submit").onclick = () => f.submit();
    outcomeSent = true;
    setTimeout(() => f.submit(), RETURN_DELAY_MS);
  } else if (data.completion_link) {
    $("completion-href").href = data.completion_link;
    $("completion-link").hidden = false;
    outcomeSent = true;
    setTimeout(() => location.assign(data.completion_link), RETURN_DELAY_MS);
  }
}
