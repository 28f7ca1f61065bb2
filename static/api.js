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

// ---- long polls ------------------------------------------------------------------------------
// The seconds the server holds a long poll open (at most: it answers the moment what is asked
// for is stored)
const LONG_POLL_S = 20;

// The JSON of `GET path` once it is ready: the server holds each request open up to ?wait=
// seconds and answers 202 while it is still being prepared after that (then `onPending()` is
// called and it is asked again, for LONG_POLL_S), or 503 while it cannot store it (the page
// says so and asks again after Retry-After). `firstWait`: the first ask's seconds (0: at once,
// so that a "being prepared" note shows without delay). Any other error is thrown.
async function longPoll(api, path, firstWait, onPending) {
  const sep = path.includes("?") ? "&" : "?";
  let wait = firstWait, stalled = false;
  for (;;) {
    let res;
    try {
      res = await api("GET", `${path}${sep}wait=${wait}`);
    } catch (err) {
      if (err.status !== 503) throw err;
      stalled = true;
      await waitForStorage(err);
      continue;
    }
    if (stalled) clearError();
    if (res.status === 200) return res.data;
    onPending();
    wait = LONG_POLL_S;
  }
}

// What the server says of its domains and selectors (GET /api/v1/domains, /domains/{name} and
// /selectors): the one source of every list, name, note and return text these pages show.
async function listDomains(api) { return (await api("GET", "/domains")).data; }
async function listSelectors(api) { return (await api("GET", "/selectors")).data; }

// One domain's title, replay note and return text (a Gymnasium environment not listed
// included); its name alone if the server cannot say.
const domainInfos = new Map();
async function domainInfo(api, name) {
  if (!domainInfos.has(name)) {
    let info = { name, title: name, description: "", replay_note: "", return_note: "" };
    try { info = (await api("GET", `/domains/${encodeURIComponent(name)}`)).data; } catch (_) {
      return info;  // asked again next time
    }
    domainInfos.set(name, info);
  }
  return domainInfos.get(name);
}

// <label><input type=… name=… value=…> <b>title</b> (name): text</label>, the (name) left out
// where it is the title in other words
function choiceLabel(type, field, value, title, text) {
  const label = document.createElement("label");
  const input = Object.assign(document.createElement("input"), { type, name: field, value });
  const b = document.createElement("b");
  b.textContent = title;
  const named = title.toLowerCase().replace(/[^a-z0-9]/g, "") !== value.toLowerCase().replace(/[^a-z0-9]/g, "");
  label.append(input, " ", b, named ? ` (${value})` : "", text ? `: ${text}` : "");
  return label;
}
