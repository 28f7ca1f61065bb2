// The REST API under /api/v1 (see /docs) as the pages call it, with its errors in words.
// Shared by the expert's page (app.js), a study participant's (study.js) and the dashboard
// (admin.js). No framework, no build step.
"use strict";

const API = "/api/v1";
const $ = (id) => document.getElementById(id);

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
  // retryAfter: the seconds a 503 asks to wait (its Retry-After header), else 0
  constructor(status, message, retryAfter = 0) {
    super(message); this.status = status; this.retryAfter = retryAfter;
  }
}

// A 503 says the server cannot store right now (a full disk, a lost database) and goes on by
// itself once it can: say so, and wait as long as it asks before the caller asks again.
async function waitForStorage(err) {
  showError(err.message);
  const seconds = Math.min(60, Math.max(1, err.retryAfter || 5));
  await new Promise((resolve) => setTimeout(resolve, 1000 * seconds));
}

const WHAT = {
  401: "The session's key is missing from the link.",
  403: "The key in this link does not open this session.",
  404: "There is no such session, study or participant (or query) on this server.",
  409: "The server refused this:",
  422: "The server could not accept the request:",
  503: "Please wait:",
};

// `api(method, path, body)`: the JSON of a call, or an ApiError whose message says in words
// what went wrong; `getToken()` is the bearer token to send (none if it returns null).
function makeApi(getToken) {
  return async function api(method, path, body) {
    const token = getToken();
    let resp;
    try {
      resp = await fetch(API + path, {
        method,
        headers: Object.assign(
          { "Accept": "application/json" },
          body !== undefined ? { "Content-Type": "application/json" } : {},
          token ? { "Authorization": "Bearer " + token } : {}),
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
      throw new ApiError(resp.status, `${lead} ${detail}`,
                         Number(resp.headers.get("Retry-After")) || 0);
    }
    return { status: resp.status, data };
  };
}

// What each task is about and what its return adds up, in words.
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

