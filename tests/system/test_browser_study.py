"""A study in a real browser (Debian's chromium under Playwright) against ``tpq serve``: a
participant from the join link through consent, instructions, a practice pair, an attention
check and the questions to the completion code; automated participants through
``tpq study simulate``; then the researcher's dashboard, which must show the participant, their
condition and their curve (DOM and pixels), and the CSV it downloads.

Screenshots of the participant's pages and of the dashboard go to ``test-artifacts/``
(``docs/screenshots/study-*.png`` and ``admin-dashboard.png`` are copies).
"""

from __future__ import annotations

import csv
import io
import subprocess
import sys
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Page

from tests.browser_support import ARTIFACTS, ROOT, wait_drawn  # skips this module without chromium
from tests.server_support import Server

pytestmark = pytest.mark.browser

ADMIN = "study-browser-admin-token-0123456789"
H = {"Authorization": f"Bearer {ADMIN}"}
#: screenshots of the participant's pages and of the dashboard (docs/screenshots/ has copies)
SHOTS = ARTIFACTS
#: the dashboard's colours of conditions 0 and 1 (static/admin.js COLORS)
COLORS = [(0x28, 0x5A, 0xC8), (0xDC, 0x6E, 0x14)]
KEYS = {"A": "ArrowLeft", "B": "ArrowRight", "equal": "ArrowDown"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    data = tmp_path_factory.mktemp("tpq-study-browser")
    srv = Server(data / "tpq.sqlite3", data / "server.log", workers=2,
                 env={"TPQ_DATA_DIR": str(data), "TPQ_ADMIN_TOKEN": ADMIN})
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def study(server: Server) -> dict:
    r = httpx.post(server.url + "/api/v1/studies", headers=H, timeout=30, json={
        "name": "Cart-Pole pilot", "domain": "cart_pole",
        "conditions": [{"selector": "random"}, {"selector": "qbd"}],
        "participants_per_condition": 3, "max_queries": 3, "practice_queries": 1,
        "check_rate": 0.34, "seed": 3,
        "consent": "You will compare **short runs** of a cart and pole. Your answers are "
                   "stored without your name. Taking part takes about five minutes.",
        "instructions": "Pick the run where the pole stays **upright** and the cart stays "
                        "near the middle.",
        "completion_url": "https://example.org/done?cc={code}"})
    assert r.status_code == 201, r.text
    return r.json()


def _export(server: Server, study: dict) -> dict:
    r = httpx.get(f"{server.url}/api/v1/studies/{study['id']}/export", headers=H, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def _colour_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> int:
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(img - np.array(rgb)).max(axis=-1) < tol).sum())


def test_simulated_participants_join_over_http(server: Server, study: dict) -> None:
    """``tpq study simulate``: three automated participants (mistake noise), balanced."""
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "study", "simulate", "--url", server.url,
         "--study", study["id"], "--participants", "3", "--noise", "mistake", "--seed", "1"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("completion code") == 3, out.stdout
    view = httpx.get(f"{server.url}/api/v1/studies/{study['id']}", headers=H, timeout=30).json()
    assert sorted(c["enrolled"] for c in view["conditions"]) == [1, 2]
    assert view["completed"] == 3
    bad = subprocess.run(
        [sys.executable, "-m", "app.cli", "study", "simulate", "--url", server.url,
         "--study", "nope", "--participants", "1"], capture_output=True, text=True, timeout=60,
        cwd=ROOT)
    assert bad.returncode == 1 and "HTTP 404" in bad.stderr, bad.stderr


def test_a_participant_from_the_link_to_the_code_and_on_the_dashboard(
        server: Server, study: dict, page: Page) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    # the completion link's site (the page goes there a moment after showing the code)
    page.route("https://example.org/**", lambda route: route.fulfill(body="the panel"))
    page.goto(f"{server.url}{study['join_url']}?PROLIFIC_PID=browser-1&STUDY_ID=pilot")
    page.wait_for_selector("#consent-view:not([hidden])")
    assert page.locator("#consent-text strong").inner_text() == "short runs"
    assert page.inner_text("#study-name") == "Cart-Pole pilot"
    page.screenshot(path=str(SHOTS / "study-consent.png"))
    page.click("#agree")
    page.wait_for_selector("#instructions-view:not([hidden])")
    assert "upright" in page.inner_text("#instructions-text")
    page.click("#begin")
    page.wait_for_selector("#task-view:not([hidden])")  # begun: the session is made

    def mine() -> dict:
        return next(p for p in _export(server, study)["participants"]
                    if p["external_id"] == "browser-1")

    me = mine()
    assert len(me["check_after"]) == 1
    order: list[str] = ["practice"]
    for n in range(3):
        order += ["check"] * me["check_after"].count(n)
        order.append("query")
    assert len(order) == 5 and order.count("query") == 3
    for k, what in enumerate(order):
        page.wait_for_function(
            "k => document.getElementById('replay').dataset.step === String(k)"
            " && !document.getElementById('btn-a').disabled", arg=k, timeout=120000)
        wait_drawn(page, timeout=60.0)
        progress = page.inner_text("#progress")
        if what == "practice":
            assert progress == "Practice 1 of 1" and page.is_visible("#practice-note")
            page.screenshot(path=str(SHOTS / "study-practice.png"))
        else:
            assert progress == f"Question {k} of 4" and not page.is_visible("#practice-note")
        if k == 1:
            page.screenshot(path=str(SHOTS / "study-question.png"))
        if what == "check":  # made when reached: its known answer
            (check,) = [t for t in mine()["trials"] if t["kind"] != "practice"]
            what = check["expected"]
        choice = {"practice": "A", "query": "B"}.get(what, what)
        page.keyboard.press(KEYS[choice])
    page.wait_for_selector("#done-view:not([hidden])", timeout=60000)
    code = page.inner_text("#completion-code")
    assert code == me["completion_code"]
    assert page.get_attribute("#completion-href", "href") == f"https://example.org/done?cc={code}"
    page.screenshot(path=str(SHOTS / "study-complete.png"))

    # the researcher's dashboard
    page.goto(f"{server.url}/admin")
    page.fill("#login-form input[name=token]", ADMIN)
    page.click("#login-form button[type=submit]")
    page.click("#studies tbody tr:has-text('Cart-Pole pilot')")
    row = page.locator("#participants tbody tr:has-text('browser-1')")
    row.wait_for(timeout=30000)
    selector = study["conditions"][me["condition"]]["selector"]
    cells = row.locator("td").all_inner_texts()
    assert f"{me['condition']} ({selector})" in cells[2] and cells[3] == "complete"
    assert cells[4] == "3" and cells[6] == "1 / 1"
    # the participant's curve appears once the learner has estimated its returns
    page.wait_for_selector(f"#figure path.person[data-participant='{me['id']}']", timeout=120000)
    page.wait_for_selector(f"#figure path.mean[data-condition='{me['condition']}']")
    figure = page.locator("#figure svg[role=img]").screenshot()  # the plot, not its legend
    assert _colour_pixels(figure, COLORS[me["condition"]]) > 100
    # beside it, the predictive curve: the share of answers predicted and the mean log
    # predictive, per participant and per condition, the same numbers as the results' API
    acc = "#predictive svg[data-kind=accuracy]"
    # (attached: a flat line has no height, so Playwright never calls it visible)
    page.wait_for_selector(f"{acc} path.person[data-participant='{me['id']}']", timeout=60000,
                           state="attached")
    page.wait_for_selector(f"{acc} path.mean[data-condition='{me['condition']}']",
                           state="attached")
    page.wait_for_selector(f"#predictive svg[data-kind=mean_log] path.person"
                           f"[data-participant='{me['id']}']", state="attached")
    res = httpx.get(f"{server.url}/api/v1/studies/{study['id']}/results", headers=H,
                    timeout=30).json()
    curve = res["predictive"]["participants"][me["id"]]["curve"]
    assert 1 <= len(curve) <= 3
    d = page.get_attribute(f"{acc} path.person[data-participant='{me['id']}']", "d")
    assert d is not None and d.count("L") == len(curve) - 1  # one vertex per scored answer
    cells = page.locator("#participants tbody tr:has-text('browser-1') td").all_inner_texts()
    assert cells[8] == f"{curve[-1]['accuracy']:.2f}"
    panel = page.locator(acc).screenshot()
    assert _colour_pixels(panel, COLORS[me["condition"]]) > 50
    page.screenshot(path=str(SHOTS / "admin-dashboard.png"), full_page=True)
    with page.expect_download() as download:
        page.click("#csv")
    rows = list(csv.DictReader(io.StringIO(download.value.path().read_text())))
    mine = [r for r in rows if r["external_id"] == "browser-1"]
    assert [r["step"] for r in mine] == ["0", "1", "2", "3", "4"]
    assert [r["passed"] for r in mine if r["check"] == "1"] == ["1"]
    assert {r["condition"] for r in mine} == {str(me["condition"])}
    assert len({r["participant"] for r in rows}) == 4  # and the three simulated ones


def test_the_same_browser_resumes_and_another_is_refused(
        server: Server, study: dict, page: Page, browser) -> None:
    """The resume cookie in a real browser: reloading the join link comes back to the same
    participant; the same panel id from another browser gets the refusal page."""
    link = f"{server.url}{study['join_url']}?PROLIFIC_PID=browser-2"
    page.goto(link)
    page.wait_for_selector("#consent-view:not([hidden])")
    first = page.url
    page.click("#agree")
    page.wait_for_selector("#instructions-view:not([hidden])")
    page.goto(link)
    page.wait_for_selector("#instructions-view:not([hidden])")
    assert page.url.split("#")[0] == first.split("#")[0] and page.url != first  # a new key
    other = browser.new_context()
    try:
        stranger = other.new_page()
        r = stranger.goto(link)
        assert r is not None and r.status == 409
        assert "another browser" in stranger.inner_text("main")
    finally:
        other.close()


def test_questionnaire_answers_reach_the_csv(server: Server, page: Page) -> None:
    """A questionnaire before the tasks (a choice) and after them (a Likert item and a text),
    answered in the browser, a refused empty required answer on the way; the dashboard's
    questionnaire CSV holds the answers. The pair cannot be answered before min_view_s, and
    how it was watched reaches the answers' CSV."""
    r = httpx.post(server.url + "/api/v1/studies", headers=H, timeout=30, json={
        "name": "Questionnaire pilot", "domain": "mountain_car",
        "conditions": [{"selector": "random"}], "participants_per_condition": 1,
        "max_queries": 1, "seed": 5, "min_view_s": 3, "questions": [
            {"id": "age", "kind": "choice", "text": "Your age", "options": ["18-29", "30+"],
             "required": True, "when": "before"},
            {"id": "difficulty", "kind": "likert", "text": "How hard was it?", "scale": 5,
             "anchors": ["very easy", "very hard"], "required": True},
            {"id": "how", "kind": "text", "text": "How did you decide?"}]})
    assert r.status_code == 201, r.text
    study = r.json()
    page.goto(f"{server.url}{study['join_url']}?pid=q-1")
    page.wait_for_selector("#questionnaire-view:not([hidden])")
    page.check("fieldset[data-question=age] input[value='30+']")
    page.click("#questionnaire-form button[type=submit]")
    page.wait_for_selector("#instructions-view:not([hidden])")
    page.click("#begin")
    page.wait_for_function("() => document.getElementById('replay').dataset.step === '0'",
                           timeout=120000)
    shown = page.evaluate("() => performance.now()")
    assert page.is_disabled("#btn-a")  # min_view_s: not yet
    page.keyboard.press(KEYS["B"])  # nor by key
    page.wait_for_function("() => !document.getElementById('btn-a').disabled", timeout=30000)
    assert page.evaluate("() => performance.now()") - shown > 2500
    page.click("#btn-a")
    page.wait_for_selector("#questionnaire-view:not([hidden])", timeout=60000)
    assert page.inner_text("#questionnaire-title") == "Last: a few questions"
    page.fill("fieldset[data-question=how] textarea", "the car reached the flag")
    # the browser keeps a required item from being sent empty; past it, the server refuses
    page.evaluate("document.getElementById('questionnaire-form').noValidate = true")
    page.click("#questionnaire-form button[type=submit]")
    page.wait_for_selector("#error:not([hidden])")
    assert "'difficulty' needs an answer" in page.inner_text("#error")
    page.check("fieldset[data-question=difficulty] input[value='2']")
    page.click("#questionnaire-form button[type=submit]")
    page.wait_for_selector("#done-view:not([hidden])", timeout=30000)
    page.goto(f"{server.url}/admin#study={study['id']}")
    page.fill("#login-form input[name=token]", ADMIN)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#study-view:not([hidden])")
    with page.expect_download() as download:
        page.click("#questionnaire-csv")
    rows = list(csv.DictReader(io.StringIO(download.value.path().read_text())))
    answers = list(csv.DictReader(io.StringIO(httpx.get(
        f"{server.url}/api/v1/studies/{study['id']}/answers.csv", headers=H,
        timeout=30).text)))
    (only,) = answers
    assert only["choice"] == "A" and int(only["response_ms"]) >= 3000
    assert only["played_a"] in ("0", "1") and only["played_b"] in ("0", "1")
    assert only["replays"].isdigit() and only["hidden_ms"] == "0"  # the tab stayed visible
    assert [(r["external_id"], r["part"], r["question"], r["value"]) for r in rows] == [
        ("q-1", "after", "difficulty", "2"), ("q-1", "after", "how", "the car reached the flag"),
        ("q-1", "before", "age", "30+")]


def test_the_new_study_forms_steps_per_run_are_every_conditions(server: Server,
                                                                 page: Page) -> None:
    """The dashboard's new-study form: "Steps per run" becomes every condition's
    ``segment_length``, which the conditions' table then names."""
    page.goto(server.url + "/admin")
    page.fill("#login-form input[name=token]", ADMIN)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#study-domain option[value=cart_pole]", state="attached")
    page.click("#new-study summary")
    page.fill("#study-form input[name=name]", "Cart-Pole, six steps")
    page.select_option("#study-domain", "cart_pole")
    page.fill("#study-form input[name=segment_length]", "6")
    page.click("#study-form button[type=submit]")
    # the CSP allows no eval: a locator, not a function, waits for the table
    page.get_by_text("(segment_length=6)").first.wait_for(timeout=30000)
    studies = httpx.get(server.url + "/api/v1/studies", headers=H, timeout=30).json()
    (made,) = [s for s in studies if s["name"] == "Cart-Pole, six steps"]
    assert made["conditions"] and all(c["settings"] == {"segment_length": 6}
                                      for c in made["conditions"])
