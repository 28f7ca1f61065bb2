"""Studies as recruitment panels run them, in a real browser (Debian's chromium under
Playwright) against ``tpq serve``: a Prolific participant who completes and one who declines,
each sent back to the study's completion link with the code of their outcome (Prolific's page
is a stand-in routed by the browser); an MTurk worker who sees the task inside an iframe of
another site (a page served by this test on another port), first in preview, then after
accepting, whose page submits to a stand-in of MTurk's ``/mturk/externalSubmit`` that this
test serves (what arrived is asserted); and the same frame of a study without that origin,
which the browser refuses to show.
"""

from __future__ import annotations

import html
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlencode, urlsplit

import httpx
import pytest
from playwright.sync_api import FrameLocator, Page

from tests.browser_support import ARTIFACTS, drawn, replay_pixels  # noqa: F401  (skips without chromium)
from tests.server_support import Server, free_port
from tests.sessions_support import TINY

pytestmark = pytest.mark.browser

ADMIN = "panel-browser-admin-token-0123456789"
H = {"Authorization": f"Bearer {ADMIN}"}
PROLIFIC = "https://app.prolific.com/submissions/complete?cc={code}"
CODES = {"completed": "C1DONE", "declined": "C2NOCONSENT", "screened_out": "C3SCREEN",
         "timed_out": "C4LATE"}


class _Panel(BaseHTTPRequestHandler):
    """The stand-in panel: ``GET /hit?src=…`` is a page that frames ``src`` (as MTurk's worker
    page frames an ExternalQuestion); ``POST /mturk/externalSubmit`` keeps what it is sent."""

    submitted: list[dict[str, list[str]]] = []

    def do_GET(self) -> None:  # noqa: N802  (http.server's name)
        src = parse_qs(urlsplit(self.path).query).get("src", [""])[0]
        body = (f'<!doctype html><title>HIT</title><h1>A HIT</h1><iframe id="task" '
                f'src="{html.escape(src)}" style="width:1150px;height:900px"></iframe>').encode()
        self._reply(body)

    def do_POST(self) -> None:  # noqa: N802
        n = int(self.headers.get("content-length", "0"))
        if urlsplit(self.path).path == "/mturk/externalSubmit":
            self.submitted.append(parse_qs(self.rfile.read(n).decode()))
        self._reply(b"<!doctype html><title>submitted</title><p id=ok>HIT submitted</p>")

    def _reply(self, body: bytes) -> None:
        self.send_response(200)
        self.send_header("content-type", "text/html; charset=utf-8")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: Any) -> None:
        pass


@pytest.fixture(scope="module")
def panel() -> Iterator[str]:
    """The stand-in panel's origin: another site than the server's (localhost, not 127.0.0.1)."""
    httpd = ThreadingHTTPServer(("127.0.0.1", free_port()), _Panel)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        yield f"http://localhost:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    data = tmp_path_factory.mktemp("tpq-panels-browser")
    srv = Server(data / "tpq.sqlite3", data / "server.log", workers=1,
                 env={"TPQ_DATA_DIR": str(data), "TPQ_ADMIN_TOKEN": ADMIN})
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


def _study(server: Server, **body: Any) -> dict[str, Any]:
    r = httpx.post(server.url + "/api/v1/studies", headers=H, timeout=30, json={
        "name": "Mountain Car on a panel", "domain": "mountain_car",
        "conditions": [{"selector": "random", "settings": TINY}],
        "participants_per_condition": 10, "max_queries": 1,
        "consent": "You will compare **short runs** of a car.",
        "instructions": "Pick the run that gets the car **up the hill**."} | body)
    assert r.status_code == 201, r.text
    return r.json()


def _participants(server: Server, study: dict[str, Any]) -> list[dict[str, Any]]:
    r = httpx.get(f"{server.url}/api/v1/studies/{study['id']}/export", headers=H, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()["participants"]


def _answer_the_question(view: Page | FrameLocator) -> None:
    view.locator("#agree").click()
    view.locator("#begin").click()
    view.locator("#btn-b:not([disabled])").wait_for(timeout=60000)
    view.locator("#btn-b").click()


@pytest.fixture(scope="module")
def prolific(server: Server) -> dict[str, Any]:
    return _study(server, completion_url=PROLIFIC, completion_codes=CODES)


def _stand_in_prolific(page: Page) -> list[str]:
    """Prolific's completion page, answered by the browser itself: the URLs it was sent to."""
    seen: list[str] = []

    def fulfil(route: Any) -> None:
        seen.append(route.request.url)
        route.fulfill(status=200, content_type="text/html",
                      body="<!doctype html><title>Prolific</title><p id=prolific>done</p>")

    page.route("https://app.prolific.com/**", fulfil)
    return seen


def test_a_prolific_participant_completes_and_is_sent_back_with_the_code(
        server: Server, prolific: dict[str, Any], page: Page) -> None:
    seen = _stand_in_prolific(page)
    page.goto(f"{server.url}{prolific['join_url']}?"
              + urlencode({"PROLIFIC_PID": "pro-1", "STUDY_ID": "st-9", "SESSION_ID": "se-1"}))
    _answer_the_question(page)
    page.wait_for_selector("#done-view:not([hidden])", timeout=60000)
    assert page.inner_text("#completion-code") == "C1DONE"
    page.wait_for_url("https://app.prolific.com/**", timeout=15000)
    assert seen == ["https://app.prolific.com/submissions/complete?cc=C1DONE"]
    (me,) = [p for p in _participants(server, prolific) if p["external_id"] == "pro-1"]
    assert me["stage"] == "complete" and me["panel"] == {"STUDY_ID": "st-9", "SESSION_ID": "se-1"}


def test_a_prolific_participant_who_declines_gets_the_decline_code(
        server: Server, prolific: dict[str, Any], page: Page) -> None:
    seen = _stand_in_prolific(page)
    page.goto(f"{server.url}{prolific['join_url']}?"
              + urlencode({"PROLIFIC_PID": "pro-2", "STUDY_ID": "st-9", "SESSION_ID": "se-2"}))
    page.click("#decline")
    page.wait_for_selector("#declined-view:not([hidden])")
    assert page.inner_text("#completion-code") == "C2NOCONSENT"
    page.wait_for_url("https://app.prolific.com/**", timeout=15000)
    assert seen == ["https://app.prolific.com/submissions/complete?cc=C2NOCONSENT"]


def test_an_mturk_worker_in_a_frame_previews_accepts_and_submits(
        server: Server, panel: str, page: Page) -> None:
    study = _study(server, frame_origins=[panel], completion_codes={"completed": "MTDONE"})
    join = f"{server.url}{study['join_url']}?"
    hit = {"hitId": "HIT-1", "turkSubmitTo": panel}
    # the preview: the task described, nobody enrolled
    preview = join + urlencode({"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"} | hit)
    page.goto(f"{panel}/hit?" + urlencode({"src": preview}))
    task = page.frame_locator("#task")
    assert task.locator("strong").inner_text(timeout=15000) == "up the hill"
    assert "preview" in task.locator("main").inner_text().lower()
    assert _participants(server, study) == []
    # accepted: the worker does the task in the frame, and the page submits to the panel
    accepted = join + urlencode({"assignmentId": "ASG-1", "workerId": "WORKER-1"} | hit)
    page.goto(f"{panel}/hit?" + urlencode({"src": accepted}))
    task.locator("#consent-view:not([hidden])").wait_for(timeout=15000)
    task.locator("#agree").click()
    task.locator("#begin").click()
    task.locator("#btn-b:not([disabled])").wait_for(timeout=60000)
    # the replay player inside the framed page may be framed too (every ancestor is checked)
    for _ in range(300):
        if drawn(task.locator("#replay").screenshot()):
            break
        page.wait_for_timeout(100)
    else:
        raise AssertionError("the replay inside the frame never drew")
    task.locator("#btn-b").click()
    task.locator("#done-view:not([hidden])").wait_for(timeout=60000)
    assert task.locator("#completion-code").inner_text() == "MTDONE"
    task.locator("#ok").wait_for(timeout=15000)  # the panel's answer, in the frame
    assert _Panel.submitted == [{"assignmentId": ["ASG-1"], "code": ["MTDONE"]}]
    (me,) = _participants(server, study)
    assert me["external_id"] == "WORKER-1" and me["stage"] == "complete"


def test_a_study_without_the_panels_origin_is_not_shown_in_its_frame(
        server: Server, panel: str, page: Page) -> None:
    study = _study(server)
    page.goto(f"{panel}/hit?" + urlencode({"src": f"{server.url}{study['join_url']}?pid=x"}))
    page.wait_for_timeout(1500)
    (frame,) = [f for f in page.frames if f != page.main_frame]
    assert frame.url.startswith("chrome-error:")  # refused: frame-ancestors 'self'


def test_the_researcher_marks_a_participant_returned_on_the_dashboard(
        server: Server, page: Page) -> None:
    study = _study(server, name="Returns", participants_per_condition=1)
    r = httpx.get(f"{server.url}{study['join_url']}", params={"PROLIFIC_PID": "gone-1"},
                  timeout=30)
    assert r.status_code == 303  # to the participant's page: enrolled
    full = httpx.get(f"{server.url}{study['join_url']}", params={"PROLIFIC_PID": "next-1"},
                     timeout=30)
    assert full.status_code == 409  # the one place is held
    page.goto(f"{server.url}/admin")
    page.fill("#login-form input[name=token]", ADMIN)
    page.click("#login-form button[type=submit]")
    page.click("#studies tbody tr:has-text('Returns')")
    row = page.locator("#participants tbody tr:has-text('gone-1')")
    page.once("dialog", lambda dialog: dialog.accept())
    row.locator("button.mark-returned").click()
    page.wait_for_function("() => [...document.querySelectorAll('#participants tbody tr')].some("
                           "r => r.textContent.includes('gone-1') && "
                           "r.cells[3].textContent === 'returned')", timeout=15000)
    assert row.locator("button.mark-returned").count() == 0
    assert page.inner_text("#conditions tbody tr td:nth-child(3)") == "0 / 1"
    again = httpx.get(f"{server.url}{study['join_url']}", params={"PROLIFIC_PID": "next-1"},
                      timeout=30)
    assert again.status_code == 303  # the replacement takes the place
    # the one who left asks for their data to be deleted
    (gone,) = [p for p in _participants(server, study) if p["external_id"] == "gone-1"]
    page.once("dialog", lambda dialog: dialog.accept("email of 24 Dec"))
    row.locator("button.delete-data").click()
    row.wait_for(state="detached", timeout=15000)
    r = httpx.get(f"{server.url}/api/v1/studies/{study['id']}/export", headers=H, timeout=30)
    assert [p["external_id"] for p in r.json()["participants"]] == ["next-1"]
    assert [(d["participant"], d["requested_by"]) for d in r.json()["deletions"]] == [
        (gone["id"], "email of 24 Dec")]


def test_a_participant_past_the_time_limit_gets_the_time_out_code(
        server: Server, page: Page) -> None:
    """Their answer after the limit is refused; the page says the time is up and sends them
    to the panel with the time-out code."""
    study = _study(server, time_limit_s=6, completion_url=PROLIFIC, completion_codes=CODES)
    seen = _stand_in_prolific(page)
    page.goto(f"{server.url}{study['join_url']}?PROLIFIC_PID=slow-1")
    joined = time.monotonic()
    page.click("#agree")
    page.click("#begin")
    page.wait_for_selector("#btn-b:not([disabled])", timeout=60000)
    time.sleep(max(0.0, joined + 6.5 - time.monotonic()))
    page.click("#btn-b")
    page.wait_for_selector("#ended-view:not([hidden])", timeout=15000)
    assert page.inner_text("#ended-title") == "Time is up"
    assert page.inner_text("#completion-code") == "C4LATE"
    page.wait_for_url("https://app.prolific.com/**", timeout=15000)
    assert seen == ["https://app.prolific.com/submissions/complete?cc=C4LATE"]
    (me,) = _participants(server, study)
    assert me["stage"] == "timed_out" and me["session"]["session"]["status"] == "stopped"
