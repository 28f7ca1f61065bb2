"""Automated participants for a study's rehearsal (``tpq study simulate``).

Each one goes through exactly what a person's browser does, over HTTP: the join link (with an
external id and a session id of the sitting, as a panel appends them: the same command again
resumes its participants), consent, instructions, then every step's pair until the completion
code. Answers come from :class:`core.expert.AutomatedExpert` with the chosen noise
preset, judging the pair's runs as they are shown (it is never told the condition or which
pairs are checks). Where both runs are the same run (an ``identical`` check), it answers
"can't tell", as anybody who looks would; the response model itself has no such answer. It
follows an instructed-response item's instruction, and answers a questionnaire with each
item's first option, middle point or the text "simulated".

With an abandonment rate, that share of them stop after a few answers (or before the
consent) and never come back, as people on a panel do; each is followed by a replacement, a new
person who joins at once and, while the study is full (the one who left still holds the place,
until the study's time limit or inactivity limit frees it), tries again every second, as a
panel keeps the slot open.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote, unquote, urlsplit

import httpx
import numpy as np

from app.domains import get_domain
from core.expert import AutomatedExpert
from core.model import LearnerConfig, Query, actions_from_json

__all__ = ["SimulatedParticipant", "simulate_participant", "simulate_study"]

API = "/api/v1"
#: the longest one step's pair may take to be prepared (seconds)
STEP_TIMEOUT_S = 600.0
#: replacements of one place at most (each may leave too)
MAX_REPLACEMENTS = 20


@dataclass(frozen=True)
class SimulatedParticipant:
    external_id: str
    participant_id: str
    steps: int
    completion_code: str | None
    seconds: float
    #: the participant stopped after ``steps`` answers and never came back
    abandoned: bool = False


def _check(r: httpx.Response, what: str) -> httpx.Response:
    if r.status_code >= 400:
        raise RuntimeError(f"{what}: HTTP {r.status_code} {r.text[:300]}")
    return r


def simulate_participant(client: httpx.Client, study_id: str, external_id: str,
                         noise: str, rng: np.random.Generator, response_ms: int = 1500,
                         think_s: tuple[float, float] = (0.0, 0.0),
                         coin: bool = False, abandon_after: int | None = None,
                         wait_for_place: bool = False) -> SimulatedParticipant:
    """One participant from the join link to the completion code; ``client`` has the server's
    base URL (any ``httpx.Client``, FastAPI's ``TestClient`` too). ``think_s``: before each
    answer it waits a time drawn uniformly from this range, as a person watching the runs.
    ``abandon_after``: the participant stops after that many answers (0: before the consent).
    ``wait_for_place``: a full study is asked again every second (a replacement waiting for
    a place to be freed), for up to :data:`STEP_TIMEOUT_S`."""
    t0 = time.monotonic()
    deadline = t0 + STEP_TIMEOUT_S
    while True:
        r = client.get(f"/studies/{quote(study_id)}/join",
                       params={"pid": external_id, "SESSION_ID": f"{external_id}-session"},
                       follow_redirects=False)
        full = r.status_code == 409 and "all the participants it needs" in r.text
        if not (r.status_code == 429 or (full and wait_for_place)) \
                or time.monotonic() > deadline:
            break
        # the join limits (all simulated participants come from one address): as asked
        time.sleep(float(r.headers.get("retry-after", "1")))
    if r.status_code != 303:
        raise RuntimeError(f"joining study {study_id!r}: HTTP {r.status_code} {r.text[:300]}")
    location = urlsplit(r.headers["location"])
    pid = location.path.rstrip("/").rsplit("/", 1)[-1]
    token = unquote(location.fragment.split("token=", 1)[1])
    headers = {"Authorization": f"Bearer {token}"}
    me = _check(client.get(f"{API}/participants/{pid}", headers=headers), "reading the page").json()
    domain = get_domain(me["domain"])
    expert = AutomatedExpert(domain, LearnerConfig.for_domain(domain), noise=noise)
    if abandon_after == 0:
        return SimulatedParticipant(external_id, pid, 0, None, time.monotonic() - t0, True)
    if me["stage"] == "consent":
        me = _check(client.post(f"{API}/participants/{pid}/consent", headers=headers,
                                json={"agree": True}), "consenting").json()
    if me["stage"] == "questionnaire":
        me = _questionnaire(client, pid, headers, me)
    if me["stage"] == "instructions":
        me = _check(client.post(f"{API}/participants/{pid}/begin", headers=headers),
                    "beginning").json()
    steps = 0
    deadline = time.monotonic() + STEP_TIMEOUT_S
    while me["stage"] in ("practice", "questions"):
        if abandon_after is not None and steps >= abandon_after:
            return SimulatedParticipant(external_id, pid, steps, None, time.monotonic() - t0,
                                        True)
        r = client.get(f"{API}/participants/{pid}/step", params={"wait": 20}, headers=headers)
        if r.status_code == 202:
            if time.monotonic() > deadline:
                raise RuntimeError(f"participant {pid}: no pair within {STEP_TIMEOUT_S:g} s")
            continue
        if r.status_code == 409:  # every step answered
            me = _check(client.get(f"{API}/participants/{pid}", headers=headers), "reading").json()
            break
        step = _check(r, "reading the step").json()
        choice = (str(rng.choice(["A", "B"])) if coin
                  else step.get("instructed_choice") or _answer(expert, step, rng))
        if think_s[1] > 0:
            time.sleep(float(rng.uniform(*think_s)))
        done = _check(client.post(f"{API}/participants/{pid}/answer", headers=headers, json={
            "step": step["step"], "choice": choice, "response_ms": response_ms}),
            "answering").json()
        steps += 1
        deadline = time.monotonic() + STEP_TIMEOUT_S
        if done["stage"] in ("complete", "questionnaire", "screened_out"):
            me = _check(client.get(f"{API}/participants/{pid}", headers=headers), "reading").json()
    if me["stage"] == "questionnaire":
        me = _questionnaire(client, pid, headers, me)
    return SimulatedParticipant(external_id, pid, steps, me.get("completion_code"),
                                time.monotonic() - t0)


def _questionnaire(client: httpx.Client, pid: str, headers: dict[str, str],
                   me: dict[str, Any]) -> dict[str, Any]:
    """Answer the questionnaire shown: a choice's first option, a Likert scale's middle point,
    a text "simulated"."""
    answers = {q["id"]: (q["options"][0] if q["kind"] == "choice"
                         else (q["scale"] + 1) // 2 if q["kind"] == "likert" else "simulated")
               for q in me["questions"]}
    return _check(client.post(f"{API}/participants/{pid}/questionnaire", headers=headers,
                              json={"answers": answers}), "answering the questionnaire").json()


def _answer(expert: AutomatedExpert, step: dict[str, Any], rng: np.random.Generator) -> str:
    runs = step["trajectories"]
    if runs[0] == runs[1]:
        return "equal"
    d = expert.domain
    query = Query(np.asarray(step["start_state"], dtype=np.float64),
                  np.asarray([t["states"] for t in runs], dtype=np.float64),
                  actions_from_json([t["actions"] for t in runs], d.continuous),
                  np.zeros((2, *d.theta_shape)))
    return expert.answer(query, rng)


def simulate_study(make_client: Callable[[], httpx.Client], study_id: str, participants: int,
                   noise: str = "probit", seed: int = 0, concurrency: int = 4,
                   prefix: str = "sim", think_s: tuple[float, float] = (0.0, 0.0),
                   coin: bool = False, abandon: float = 0.0,
                   on_done: Callable[[SimulatedParticipant], None] | None = None,
                   ) -> list[SimulatedParticipant]:
    """``participants`` automated participants, ``concurrency`` at a time, with external ids
    ``{prefix}-{seed}-{i}``; participant ``i`` answers from the random stream ``(seed, i)``.

    ``abandon``: the probability that a participant leaves after 0–3 answers (drawn from the
    stream ``(seed, i, 1)``); each who does is followed by a replacement, numbered from
    ``participants`` on (up to :data:`MAX_REPLACEMENTS` for one place). With ``abandon``
    above 0, every participant who finds the study full waits for a place. Every participant
    is in the answer, those who left too (``abandoned``)."""
    numbers = itertools.count(participants)
    lock = threading.Lock()

    def one(i: int) -> list[SimulatedParticipant]:
        out: list[SimulatedParticipant] = []
        while True:
            leave = np.random.default_rng([seed, i, 1])
            after = int(leave.integers(0, 4)) if leave.random() < abandon else None
            with make_client() as client:
                done = simulate_participant(client, study_id, f"{prefix}-{seed}-{i}", noise,
                                            np.random.default_rng([seed, i]), think_s=think_s,
                                            coin=coin, abandon_after=after,
                                            wait_for_place=bool(out) or abandon > 0)
            if on_done is not None:
                on_done(done)
            out.append(done)
            if not done.abandoned or len(out) > MAX_REPLACEMENTS:
                return out
            with lock:
                i = next(numbers)

    with ThreadPoolExecutor(max_workers=max(1, concurrency)) as pool:
        return [p for group in pool.map(one, range(participants)) for p in group]
