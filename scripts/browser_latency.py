"""Answer -> next pair drawn, for a study participant in a real browser, alone or among others.

    python scripts/browser_latency.py --domain cart_pole --selector ebc --answers 20
    python scripts/browser_latency.py --domain cart_pole --selector ebc --answers 20 --others 49

Starts ``tpq serve`` (SQLite, its default 2 learner processes) in a subprocess, creates a study,
and takes one participant through it in Debian's chromium (Playwright), answering each pair
``--think`` seconds after it is drawn (a person watches the runs first). ``--others N`` runs N
automated participants over HTTP through the same study at the same time (``app.studies.simulate``,
each waiting ``--others-think`` seconds, 2-8 by default, before an answer "A" or "B" at
random: a person's answer costs the server's machine nothing, so theirs do not either), so the server serves N + 1 people.

For every answer it records, in the page's own clock: ``shown`` (``window.tpqTimings`` of
``static/study.js``), from the key press to the next pair in front; ``painted``, to the second
animation frame of the viser client now in front (it has drawn the new pair); ``confirmed``, to
the step's JSON from the server (answering is possible from then); and from this script's
clock, the time from the key press to a screenshot of the replay whose pixels show both runs
(``tests/browser_support.drawn``; taken after the new pair is painted, so it includes the
screenshot's own time, which grows with the browser's load). Before each answer it also
measures the front client's frame interval: on a machine without a GPU (WebGL in software) two
frames are most of the time to paint.. Results go to
``bench/results/browser-latency-<domain>-<selector>-<1 + others>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.browser_support import CHROMIUM, LAUNCH_ARGS, VIEWPORT, drawn  # noqa: E402
from tests.server_support import Server  # noqa: E402

ADMIN = "browser-latency-admin-token-0123456789"
#: ms from the key press (the page's ``tpqAnswerAt``) until the replay in front is another
#: pair's and its viser client has painted two frames since
#: the median time between two animation frames of the viser client in front (its frame rate)
_FRAME_MS = """() => new Promise(done => {
  const w = document.querySelector('#replay iframe.current').contentWindow, t = [];
  const tick = (now) => { t.push(now); if (t.length < 11) w.requestAnimationFrame(tick); else {
    const d = t.slice(1).map((x, i) => x - t[i]).sort((a, b) => a - b); done(d[5]); } };
  w.requestAnimationFrame(tick);
})"""
_PAINTED = """old => new Promise(done => {
  const check = () => {
    const f = document.querySelector('#replay iframe.current');
    if (f.dataset.key === old) { setTimeout(check, 1); return; }
    const w = f.contentWindow;
    w.requestAnimationFrame(() => w.requestAnimationFrame(
      () => done(performance.now() - window.tpqAnswerAt)));
  };
  check();
})"""


def _stats(xs: list[float]) -> dict:
    p50, p95 = np.percentile(xs, [50, 95])
    return {"p50": round(float(p50), 1), "p95": round(float(p95), 1),
            "max": round(float(max(xs)), 1), "n": len(xs)}


def run(args: argparse.Namespace) -> dict:
    from playwright.sync_api import sync_playwright

    from app.studies.simulate import simulate_study

    data = Path(tempfile.mkdtemp(prefix="tpq-browser-latency-"))
    srv = Server(data / "tpq.sqlite3", data / "server.log", workers=2,
                 env={"TPQ_DATA_DIR": str(data), "TPQ_ADMIN_TOKEN": ADMIN,
                      "TPQ_JOIN_RATE": "0"})  # every participant joins from this machine
    srv.start()
    headers = {"Authorization": f"Bearer {ADMIN}"}
    try:
        r = httpx.post(srv.url + "/api/v1/studies", headers=headers, timeout=60, json={
            "name": "latency", "domain": args.domain, "conditions": [{"selector": args.selector}],
            "participants_per_condition": 1000, "max_queries": args.answers + 1,
            "seed": args.seed})
        r.raise_for_status()
        study = r.json()
        others: list = []
        if args.others:
            thread = threading.Thread(target=lambda: others.extend(simulate_study(
                lambda: httpx.Client(base_url=srv.url, timeout=120.0), study["id"], args.others,
                noise="probit", seed=args.seed, concurrency=args.others,
                think_s=tuple(args.others_think), coin=True)),
                daemon=True)
            thread.start()
            time.sleep(args.warmup)  # the others are under way
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
            page = browser.new_context(viewport=VIEWPORT).new_page()
            page.goto(f"{srv.url}{study['join_url']}?pid=browser")
            page.wait_for_selector("#instructions-view:not([hidden])")
            page.click("#begin")
            pid = page.url.split("/participate/", 1)[1].split("#", 1)[0]
            script_ms: list[float] = []
            painted: list[float] = []
            frames: list[float] = []
            for k in range(args.answers):
                page.wait_for_function(
                    "k => document.getElementById('replay').dataset.step === String(k)"
                    " && !document.getElementById('btn-a').disabled", arg=k, timeout=120000)
                page.wait_for_timeout(int(args.think * 1000))
                frames.append(page.evaluate(_FRAME_MS))
                t0 = time.monotonic()
                page.keyboard.press("ArrowLeft" if k % 2 else "ArrowRight")
                # another pair in front, and two frames of its viser client painted since
                painted.append(page.evaluate(_PAINTED, f"{pid}:{k}"))
                # a screenshot whose pixels show both runs (its own time included)
                while not drawn(page.locator("#replay").screenshot()):
                    page.wait_for_timeout(10)
                script_ms.append(1000 * (time.monotonic() - t0))
            page.wait_for_function("n => window.tpqTimings.length >= n", arg=args.answers)
            page.wait_for_function("n => window.tpqPaints.length >= n", arg=args.answers,
                                   timeout=120000)
            timings = page.evaluate("window.tpqTimings")
            page_paints = page.evaluate("window.tpqPaints")
            browser.close()
        report = {
            "domain": args.domain, "selector": args.selector, "answers": args.answers,
            "participants": 1 + args.others, "think_s": args.think,
            "others_think_s": list(args.others_think),
            "answer_to_next_pair_in_front_ms": _stats([t["shown"] for t in timings]),
            "answer_to_new_pair_painted_ms": _stats(painted),
            "answer_to_new_pair_painted_in_page_ms": _stats([x["ms"] for x in page_paints]),
            "painted_in_page_ahead_of_the_server_ms":
                _stats([x["ms"] for x in page_paints if x["early"]])
                if any(x["early"] for x in page_paints) else None,
            "answer_to_step_confirmed_ms": _stats([t["confirmed"] for t in timings]),
            "frame_interval_before_the_answer_ms": _stats(frames),
            "answer_to_screenshot_showing_the_new_pair_ms": _stats(script_ms),
            "shown_ahead_of_the_server": sum(1 for t in timings if t["early"]),
            "in_page_ms": timings,
            "others_finished": len(others),
            "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
        }
        return report
    finally:
        srv.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domain", default="cart_pole")
    ap.add_argument("--selector", default="ebc")
    ap.add_argument("--answers", type=int, default=20)
    ap.add_argument("--others", type=int, default=0, help="automated participants besides")
    ap.add_argument("--think", type=float, default=2.0, help="seconds before each answer")
    ap.add_argument("--others-think", type=float, nargs=2, default=(2.0, 8.0),
                    metavar=("LOW", "HIGH"), help="the others wait uniformly this long")
    ap.add_argument("--warmup", type=float, default=10.0,
                    help="seconds the others run before the browser starts")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    report = run(args)
    out = args.out or (ROOT / "bench" / "results" /
                       f"browser-latency-{args.domain}-{args.selector}-{1 + args.others}.json")
    out.write_text(json.dumps(report, indent=1))
    summary = {k: v for k, v in report.items() if k != "in_page_ms"}
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
