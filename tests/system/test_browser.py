"""The page in a real browser: Debian's chromium driven by Playwright against a real server.

The app runs under uvicorn in a subprocess on a free loopback port with a fresh SQLite file,
at uvicorn's info level (every request line is logged, as in production) and with an admin
token, so that a test can search the log and every URL the page asked for for a secret.
Screenshots of the query view of every domain go to ``test-artifacts/`` (gitignored); the
answer-to-next-replay times are printed and written to ``test-artifacts/latency.json``.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Iterator
from urllib.parse import unquote

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from db.models import QueryRow, ResponseRow

pytestmark = pytest.mark.browser

from playwright.sync_api import Page, Request  # noqa: E402

from tests.browser_support import ARTIFACTS, drawn, replay_pixels, wait_drawn  # noqa: E402  (skips this module without chromium)
from tests.server_support import Server  # noqa: E402

ADMIN = "browser-test-admin-token-0123456789"


class _InfoServer(Server):
    """``tpq serve`` at its default log level, ``info``: uvicorn logs every request line."""

    def command(self) -> list[str]:
        cmd = super().command()
        cmd[cmd.index("--log-level") + 1] = "info"
        return cmd


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    """``tpq serve`` as a person starts it (its default 2 learner processes)."""
    data = tmp_path_factory.mktemp("tpq-browser")
    srv = _InfoServer(data / "tpq.sqlite3", data / "server.log", workers=2,
                      env={"TPQ_DATA_DIR": str(data), "TPQ_ADMIN_TOKEN": ADMIN})
    srv.start()
    try:
        yield {"base": srv.url, "db_url": f"sqlite:///{srv.db_path}", "log": srv.log}
    finally:
        srv.stop()


#: when (page clock, ms) the recording now in front finished arriving in its viser client
_RECORDING_ARRIVED = """() => {
  const w = document.querySelector('#replay iframe.current').contentWindow;
  const e = w.performance.getEntriesByType('resource')
    .filter(r => r.name.includes('replay.viser')).pop();
  return e ? w.performance.timeOrigin + e.responseEnd - performance.timeOrigin : null;
}"""

_TWO_FRAMES = """() => new Promise(done => {
  const w = document.querySelector('#replay iframe.current').contentWindow;
  w.requestAnimationFrame(() => w.requestAnimationFrame(done));
})"""


def _query_id(page: Page) -> str | None:
    return page.locator("#replay").get_attribute("data-query-id")


def _wait_new_query(page: Page, old: str | None, timeout_ms: float = 60000) -> str:
    page.wait_for_function(
        "old => { const f = document.getElementById('replay');"
        " return f.dataset.queryId && f.dataset.queryId !== old"
        " && !document.getElementById('btn-a').disabled; }",
        arg=old, timeout=timeout_ms)
    qid = _query_id(page)
    assert qid is not None
    return qid


def _stored_choice(db_url: str, query_id: str) -> str | None:
    engine = create_engine(db_url)
    try:
        with Session(engine) as db:
            row = db.scalars(select(ResponseRow).where(ResponseRow.query_id == int(query_id))).first()
            return None if row is None else row.choice
    finally:
        engine.dispose()


def test_mountain_car_session_answers_by_key_and_click(server: dict, page: Page) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server["base"] + "/")
    page.screenshot(path=str(ARTIFACTS / "start.png"), full_page=True)
    page.check("input[name=domain][value=mountain_car]")
    page.check("input[name=selector][value=qbd]")
    page.fill("input[name=max_queries]", "30")
    page.click("#start-form button[type=submit]")
    q1 = _wait_new_query(page, None)
    assert "/sessions/" in page.url and "#token=" in page.url
    # the session's K, Mountain Car's own 10 steps of 0.02 s
    assert page.locator("#task-name").text_content() == \
        "Mountain Car · qbd · runs of 10 steps (0.2 s)"
    wait_drawn(page)
    page.wait_for_timeout(300)
    page.locator("#query-view").screenshot(path=str(ARTIFACTS / "query-mountain_car.png"))

    page.keyboard.press("ArrowRight")
    q2 = _wait_new_query(page, q1)
    assert _stored_choice(server["db_url"], q1) == "B"
    assert page.inner_text("#progress").startswith("1 of 30 answered")
    wait_drawn(page)

    page.click("#btn-a")
    q3 = _wait_new_query(page, q2)
    assert _stored_choice(server["db_url"], q2) == "A"
    assert page.inner_text("#progress").startswith("2 of 30 answered")

    page.keyboard.press("ArrowDown")
    q4 = _wait_new_query(page, q3)
    assert _stored_choice(server["db_url"], q3) == "equal"
    page.click("#btn-skip")
    _wait_new_query(page, q4)
    assert _stored_choice(server["db_url"], q4) == "skip"
    assert page.locator("#error").is_hidden()

    # answer -> next replay drawn, over 5 answers (the backend prepared the next one ahead; the
    # latency over many answers is `scripts/browser_latency.py`'s, bench/results/browser-latency-*)
    times: list[float] = []
    query_times: list[float] = []
    frame_times: list[float] = []
    asked_times: list[float] = []
    arrived: list[float | None] = []
    qid = _query_id(page)
    for i in range(5):
        wait_drawn(page)
        page.wait_for_timeout(400)  # a person watches; the server speculates meanwhile
        t0 = time.monotonic()
        page.keyboard.press("ArrowLeft" if i % 2 else "ArrowRight")
        qid = _wait_new_query(page, qid)
        tq = time.monotonic()
        # two animation frames of the replay now in front: it has painted its scene
        page.evaluate(_TWO_FRAMES)
        tf = time.monotonic()
        # when its recording arrived (on a busy machine it may still be on its way)
        page.wait_for_function(f"() => ({_RECORDING_ARRIVED})() !== null", timeout=30000)
        arrived.append(page.evaluate(_RECORDING_ARRIVED))
        # and the pixels show both runs: drawn between asking for that screenshot and getting it
        t_asked, t1, _ = wait_drawn(page)
        times.append(t1 - t0)
        asked_times.append(t_asked - t0)
        query_times.append(tq - t0)
        frame_times.append(tf - t0)
    def stats(ts: list[float]) -> dict:
        p50, p95 = np.percentile(ts, [50, 95])
        return {"p50": round(float(p50), 3), "p95": round(float(p95), 3),
                "max": round(max(ts), 3), "seconds": [round(t, 3) for t in ts]}

    in_page = page.evaluate("window.tpqTimings")[-len(times):]
    # in the page's own clock: the replay plays in front once the query is shown and its
    # recording has arrived in the viser client (whichever comes last)
    assert all(a is not None for a in arrived)
    in_front = [max(t["shown"], a - t["at"]) / 1000 for t, a in zip(in_page, arrived, strict=True)]
    report = {"domain": "mountain_car", "selector": "qbd", "answers": len(times),
              "in_page_ms": in_page,
              "in_page_answer_to_replay_in_front_with_its_recording": stats(in_front),
              "answer_to_query_shown": stats(query_times),
              "answer_to_replay_painted": stats(frame_times),
              "answer_to_screenshot_showing_both_runs": stats(times),
              "answer_to_asking_for_that_screenshot": stats(asked_times),
              "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    (ARTIFACTS / "latency.json").write_text(json.dumps(report, indent=1))
    print("answer -> next replay drawn:", report)
    assert errors == []


def test_what_it_has_learned_shows_the_policy_and_a_plot(server: dict, page: Page) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    s = _create(server, "mountain_car", "random")
    page.goto(f"{server['base']}/sessions/{s['id']}#token={s['token']}")
    _wait_new_query(page, None)
    for key in ("ArrowRight", "ArrowLeft"):
        old = _query_id(page)
        page.keyboard.press(key)
        _wait_new_query(page, old)
    page.click("#learned summary")
    page.wait_for_selector("#plot svg circle.dot", timeout=60000)
    frame = page.frame_locator("#policy-frame")
    frame.locator("canvas").first.wait_for(timeout=30000)
    page.wait_for_timeout(1500)
    page.locator("#learned").screenshot(path=str(ARTIFACTS / "learned-mountain_car.png"))
    assert page.locator("#plot circle.dot").count() >= 1
    # how well it predicted each answer before it saw it: one point per A/B answer
    page.wait_for_function("() => (document.querySelector('#predictive-plot .note') || {})"
                           ".textContent?.includes('of your 2 A/B answers')", timeout=60000)
    d = page.get_attribute("#predictive-plot svg[data-kind=accuracy] path.curve", "d")
    assert d is not None and d.count("L") == 1


def test_no_secret_in_any_url_the_page_asks_for_or_in_the_server_log(
        server: dict, page: Page) -> None:
    """A whole session in the page (start, answers that show the spare "next" replay, the
    policy replay): neither the session's token nor the admin token appears in any URL a frame
    of the page requested (the fragment stripped: it never leaves the browser), in any Referer,
    or in the server's log of request lines."""
    asked: list[str] = []

    def record(req: Request) -> None:
        asked.append(req.url.split("#", 1)[0])
        asked.append(req.headers.get("referer", ""))

    page.on("request", record)  # every frame of the page, the viser iframes included
    page.on("websocket", lambda ws: asked.append(ws.url))
    page.goto(server["base"] + "/")
    page.check("input[name=domain][value=mountain_car]")
    page.check("input[name=selector][value=random]")
    page.fill("input[name=max_queries]", "10")
    page.click("#start-form button[type=submit]")
    first = qid = _wait_new_query(page, None)
    m = re.search(r"/sessions/([0-9a-f]+)#token=([^&]+)$", page.url)
    assert m is not None, page.url
    sid, token = m.group(1), unquote(m.group(2))
    wait_drawn(page)
    for key in ("ArrowRight", "ArrowLeft"):
        page.wait_for_timeout(1000)  # the spare client has asked for the next replay
        page.keyboard.press(key)
        qid = _wait_new_query(page, qid)
        wait_drawn(page)
    page.click("#learned summary")
    page.frame_locator("#policy-frame").locator("canvas").first.wait_for(timeout=30000)
    # the admin token as it should travel: in a header
    r = httpx.get(server["base"] + "/api/v1/sessions", timeout=30,
                  headers={"Authorization": f"Bearer {ADMIN}"})
    assert r.status_code == 200
    page.wait_for_timeout(500)  # the last request lines reach the log
    log = server["log"]()
    # what was searched: the replays (query, next, policy) were asked for, and logged
    for part in (f"/sessions/{sid}/queries/{first}/replay.viser",
                 f"/sessions/{sid}/policy/replay.viser"):
        assert any(part in unquote(u) for u in asked), part
    # the spare players' replays: the query after (held until it exists) or the answers' branches
    assert any("/next/replay.viser" in unquote(u) or "/branches/" in unquote(u) for u in asked)
    assert f"GET /api/v1/sessions/{sid}/query?wait=" in log
    assert "replay.viser" in log and "GET /api/v1/sessions HTTP/1.1" in log
    for name, secret in (("session token", token), ("admin token", ADMIN)):
        in_urls = [u for u in asked if secret in u or secret in unquote(unquote(u))]
        in_log = [line for line in log.splitlines() if secret in line or secret in unquote(line)]
        assert not in_urls and not in_log, (
            f"the {name} is in {len(in_urls)} URLs the page asked for, e.g. {in_urls[:2]}, "
            f"and in {len(in_log)} lines of the server's log, e.g. {in_log[:2]}")


def test_bad_links_are_explained(server: dict, page: Page) -> None:
    s = _create(server, "mountain_car", "random")
    page.goto(f"{server['base']}/sessions/{s['id']}#token=wrong")
    page.wait_for_selector("#error:not([hidden])")
    assert "does not open this session" in page.inner_text("#error")
    page.goto(f"{server['base']}/sessions/{s['id']}")
    page.wait_for_selector("#error:not([hidden])")
    assert "no key" in page.inner_text("#error")


def _create(server: dict, domain: str, selector: str) -> dict:
    r = httpx.post(server["base"] + "/api/v1/sessions", timeout=30, json={
        "domain": domain, "selector": selector, "expert": "human", "seed": 7, "max_queries": 10})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.parametrize("domain", ["cart_pole", "acrobot", "bicycle", "cart_pole_pymunk",
                                    "acrobot_pymunk"])
def test_query_view_screenshot(server: dict, page: Page, domain: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    s = _create(server, domain, "random")
    page.goto(f"{server['base']}/sessions/{s['id']}#token={s['token']}")
    _wait_new_query(page, None, timeout_ms=120000)
    wait_drawn(page)
    page.wait_for_timeout(600)
    page.locator("#query-view").screenshot(path=str(ARTIFACTS / f"query-{domain}.png"))


def _start_offered(page: Page, base: str, domain: str, origin: str, selector: str,
                   max_queries: int) -> str:
    """Open the page, check that ``domain`` is offered after the built-in tasks with its
    ``origin`` named, start a session on it from the form; returns the first query's id."""
    ARTIFACTS.mkdir(exist_ok=True)
    page.goto(base + "/")
    option = page.wait_for_selector(f'#plugin-domains input[value="{domain}"]')
    assert origin in page.inner_text("#plugin-domains")
    option.check()
    page.check(f"input[name=selector][value={selector}]")
    page.fill("input[name=max_queries]", str(max_queries))
    page.click("#start-form button[type=submit]")
    return _wait_new_query(page, None)


def test_the_page_offers_a_plugin_domain_and_draws_its_replay(server: dict, page: Page) -> None:
    """The example plugin (examples/tpq-line-world) is offered after the built-in tasks, with
    its package named; a session on it starts from the page, and both runs are drawn."""
    q1 = _start_offered(page, server["base"], "line_world", "tpq-line-world 0.1.0", "ebc", 5)
    _, _, png = wait_drawn(page)
    assert drawn(png)
    page.locator("#query-view").screenshot(path=str(ARTIFACTS / "query-line_world.png"))
    page.keyboard.press("ArrowLeft")
    _wait_new_query(page, q1)
    assert _stored_choice(server["db_url"], q1) == "A"


def _pole_pixels(png: bytes) -> tuple[int, int]:
    """Pixels of Gymnasium's CartPole pole colour (202, 152, 101) in the left and right half."""
    img = replay_pixels(png)
    tan = (np.abs(img - np.array([202, 152, 101])).max(axis=-1) < 30)
    w = img.shape[1]
    return int(tan[:, : w // 2].sum()), int(tan[:, w // 2:].sum())


def test_a_gymnasium_session_shows_both_runs_frames_side_by_side(server: dict, page: Page) -> None:
    """gymnasium:CartPole-v1 is offered with its origin; a session on it shows the
    environment's own rgb_array pictures of both runs, A framed in blue on the left and B in
    orange on the right, and they move (the pictures change as the replay plays)."""
    q1 = _start_offered(page, server["base"], "gymnasium:CartPole-v1", "from gymnasium", "random",
                        3)
    _, _, png = wait_drawn(page)
    deadline = time.monotonic() + 30
    while min(_pole_pixels(png)) < 200 and time.monotonic() < deadline:
        page.wait_for_timeout(100)
        png = page.locator("#replay").screenshot()
    left, right = _pole_pixels(png)
    (ARTIFACTS / "replay-gymnasium-cartpole.png").write_bytes(png)
    assert left >= 200 and right >= 200, (left, right)
    page.wait_for_timeout(400)
    later = page.locator("#replay").screenshot()
    assert later != png  # the pictures play
    page.locator("#query-view").screenshot(path=str(ARTIFACTS / "query-gymnasium-cartpole.png"))
    page.keyboard.press("ArrowRight")
    _wait_new_query(page, q1)
    assert _stored_choice(server["db_url"], q1) == "B"


def test_the_start_form_sets_the_steps_per_run_within_the_tasks_range(server: dict,
                                                                       page: Page) -> None:
    """The field's range and placeholder follow the chosen task (``K_range``, ``K``); a
    session started with 7 steps shows runs of 7 steps, and the stored query has them."""
    page.goto(server["base"] + "/")
    page.check("input[name=domain][value=cart_pole]")
    steps = page.locator("input[name=segment_length]")
    assert (steps.get_attribute("min"), steps.get_attribute("max"),
            steps.get_attribute("placeholder")) == ("1", "500", "20")
    page.check("input[name=domain][value=bicycle]")
    assert (steps.get_attribute("max"), steps.get_attribute("placeholder")) == ("999", "300")
    page.check("input[name=domain][value=cart_pole]")
    page.check("input[name=selector][value=random]")
    page.fill("input[name=max_queries]", "3")
    steps.fill("7")
    page.click("#start-form button[type=submit]")
    qid = _wait_new_query(page, None)
    assert page.locator("#task-name").text_content() == \
        "Cart-Pole · random · runs of 7 steps (0.1 s)"
    engine = create_engine(server["db_url"])
    try:
        with Session(engine) as db:
            row = db.get(QueryRow, int(qid))
            assert row is not None and [len(a) for a in row.actions] == [7, 7]
    finally:
        engine.dispose()
