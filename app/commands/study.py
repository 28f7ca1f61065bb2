"""``tpq study simulate --url URL --study ID --participants N``: rehearse a study without people.

N automated participants join through the study's link and answer every pair over HTTP, as a
person's browser would (:mod:`app.studies.simulate`): the server assigns their conditions, shows them
practice pairs and attention checks, and the dashboard (``/admin``) fills as for people.
``--noise`` picks the automated expert's answers (``core.expert.NOISE_PRESETS``: e.g.
``mistake`` flips 10 % of them). The external ids are ``sim-<seed>-<i>``: the same command
again resumes those participants instead of enrolling new ones. ``--abandon 0.2``: a fifth of
them leave after a few answers and never come back; each is followed by a replacement
(``sim-<seed>-<N>``, ``<N+1>``, …) that waits for the place the study frees once the one who
left is past its time limit or inactivity limit.
"""

from __future__ import annotations

import argparse
import sys

from app.commands._args import CommandFailed, expert_noise, non_negative_int, positive_int

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    from core.learner import NOISE_PRESETS

    p = subparsers.add_parser("study", help="studies with participants (a rehearsal without people)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="study_command", required=True, metavar="ACTION")
    s = sub.add_parser("simulate", help="run automated participants through a study over HTTP",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--url", default="http://127.0.0.1:8000", help="the server (tpq serve)")
    s.add_argument("--study", required=True, help="the study's id (POST /api/v1/studies)")
    s.add_argument("--participants", type=positive_int, required=True)
    s.add_argument("--noise", default="probit", type=expert_noise, metavar="PRESET",
                   help=f"the automated participants' answer noise ({', '.join(NOISE_PRESETS)}; "
                        "or with its parameter, e.g. mistake:0.2)")
    s.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of the answers (and of the external ids)")
    s.add_argument("--concurrency", type=positive_int, default=4,
                   help="participants at once")
    s.add_argument("--think", type=_think_range, default=(0.0, 0.0), metavar="LOW,HIGH",
                   help="seconds each participant waits before an answer, drawn uniformly "
                        "(e.g. 2,8; default 0,0: at once)")
    s.add_argument("--abandon", type=_rate, default=0.0, metavar="RATE",
                   help="share of participants who leave after 0-3 answers, each followed by "
                        "a replacement (default 0)")
    s.set_defaults(func=simulate)


def _rate(text: str) -> float:
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a rate in [0, 1), got {text!r}") from None
    if not 0 <= rate < 1:
        raise argparse.ArgumentTypeError(f"expected a rate in [0, 1), got {text!r}")
    return rate


def _think_range(text: str) -> tuple[float, float]:
    try:
        low, high = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH in seconds, got {text!r}") from None
    if not 0 <= low <= high <= 600:
        raise argparse.ArgumentTypeError(f"expected 0 <= LOW <= HIGH <= 600, got {text!r}")
    return low, high


def simulate(args: argparse.Namespace) -> int:
    import httpx

    from app.studies.simulate import SimulatedParticipant, simulate_study

    def report(p: SimulatedParticipant) -> None:
        if p.abandoned:
            print(f"{p.external_id}: left after {p.steps} answers", flush=True)
            return
        print(f"{p.external_id}: {p.steps} answers in {p.seconds:.1f} s, completion code "
              f"{p.completion_code}", flush=True)

    try:
        done = simulate_study(lambda: httpx.Client(base_url=args.url, timeout=60.0), args.study,
                              args.participants, noise=args.noise, seed=args.seed,
                              concurrency=args.concurrency, think_s=args.think,
                              abandon=args.abandon, on_done=report)
    except (httpx.HTTPError, RuntimeError) as exc:
        raise CommandFailed(str(exc)) from None
    left = sum(p.abandoned for p in done)
    print(f"{len(done) - left} participants finished study {args.study}"
          + (f", {left} left and were replaced" if left else ""), file=sys.stderr)
    return 0
