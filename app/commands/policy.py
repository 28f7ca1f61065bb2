"""``tpq policy export --session ID [--db URL] [--out FILE]``, ``tpq policy run FILE
[--episodes N] [--seed S]``: a taught policy taken out of tpq, and run.

``tpq policy onnx FILE --out MODEL``: a file whose features are linear in the observation as an
ONNX model (:mod:`app.policy_onnx`).

``export`` writes the newest posterior's policy file (what ``GET
/api/v1/sessions/{id}/policy/file`` returns; the format: ``docs/domains.md``, "Policy
files") to ``FILE`` (default: standard output). ``run`` loads a file with ``tpq_policy`` (numpy
only) and runs ``N`` episodes: in Gymnasium itself (``gym.make`` with its time limit) for a
Gymnasium domain, in tpq's simulator for a native one, and prints ``mean return X``. Episode i
draws every random number from ``default_rng([S, i])``, as tpq's own evaluation of one episode
from that generator does (``core.rollout.episode_returns(domain, θ, 1, rng)``), so both give the
same returns.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from app.commands._args import CommandFailed, positive_int

__all__ = ["register", "native_returns"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("policy", help="export a session's policy file, or run one",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="policy_command", required=True, metavar="ACTION")
    e = sub.add_parser("export", help="write a session's policy file")
    e.add_argument("--session", required=True, metavar="ID", help="the session's id")
    e.add_argument("--db", metavar="URL", default=None,
                   help="SQLAlchemy database URL (default: as tpq serve)")
    e.add_argument("--out", metavar="FILE", default=None, help="where to write (default: stdout)")
    e.set_defaults(func=_export)
    r = sub.add_parser("run", help="run a policy file and print its mean return")
    r.add_argument("file", metavar="FILE", help="a policy file (tpq policy export)")
    r.add_argument("--episodes", type=positive_int, default=20, metavar="N")
    r.add_argument("--seed", type=int, default=0, metavar="S")
    r.set_defaults(func=_run)
    o = sub.add_parser("onnx", help="write a policy file with linear features as an ONNX model")
    o.add_argument("file", metavar="FILE", help="a policy file (tpq policy export)")
    o.add_argument("--out", metavar="MODEL", required=True, help="the .onnx file to write")
    o.set_defaults(func=_onnx)


def _export(args: argparse.Namespace) -> int:
    from app.commands._args import database_errors
    from app.sessions.policy_file import session_policy_file
    from app.settings import Settings
    from db import crud
    from db.engine import make_engine, make_sessionmaker
    from db.migrate import upgrade

    url = Settings.from_env(database_url=args.db).database_url
    with database_errors(url):
        engine = make_engine(url)
        try:
            upgrade(engine)
            with make_sessionmaker(engine)() as db:
                row = crud.get_session(db, args.session)
                if row is None:
                    raise CommandFailed(f"no session {args.session!r} in the database")
                data = session_policy_file(db, row)
                db.commit()
        finally:
            engine.dispose()
    if data is None:
        raise CommandFailed(f"session {args.session} has no posterior yet (its first is being "
                            "sampled)")
    text = json.dumps(data, indent=1) + "\n"
    if args.out is None:
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"tpq policy export: {args.out} ({data['domain']['name']}, "
              f"{data['provenance']['n_answers']} answers)", file=sys.stderr)
    return 0


def native_returns(policy: Any, domain: Any, episodes: int, seed: int) -> list[float]:
    """The return of ``episodes`` episodes of the loaded ``policy`` in tpq's simulator of
    ``domain`` (a native domain: its observation is the state row), with
    :func:`core.rollout.episode_returns`' accounting (``T`` steps; a step spent absorbed earns
    ``terminal_reward``) and, episode i, its random numbers from ``default_rng([seed, i])``."""
    out = []
    for i in range(episodes):
        rng = np.random.default_rng([seed, i])
        s = np.ascontiguousarray(domain.sample_start(1, rng), dtype=np.float64)
        sim = domain.simulator(s)
        total, live = 0.0, not bool(domain.terminal(s)[0])
        for _ in range(domain.T):
            if not live:  # absorbed: its reward every step left (tpq draws no more for it)
                total += float(domain.terminal_reward(s)[0])
                continue
            a = policy.act(s[0], rng)
            s_next = np.ascontiguousarray(sim.step(s, np.array([a]), rng), dtype=np.float64)
            total += float(domain.reward(s, s_next)[0])
            s = s_next
            live = not bool(domain.terminal(s)[0])
        out.append(total)
    return out


def _load(file: str) -> Any:
    import tpq_policy

    try:
        return tpq_policy.load(file)
    except OSError as exc:
        raise ValueError(f"cannot read {file}: {exc.strerror or exc}") from None
    except tpq_policy.PolicyFileError as exc:
        raise ValueError(f"{file}: {exc}") from None


def _onnx(args: argparse.Namespace) -> int:
    policy = _load(args.file)
    try:
        from app.policy_onnx import onnx_model

        model = onnx_model(policy.data)
    except ModuleNotFoundError as exc:
        raise CommandFailed(f"ONNX export needs the onnx package (pip install 'tpq[onnx]'): "
                            f"{exc}") from None
    except ValueError as exc:
        raise ValueError(f"{args.file}: {exc}") from None
    Path(args.out).write_bytes(model)
    outputs = "probs and logits" if policy.box is None else "action (clipped mean) and mean"
    print(f"tpq policy onnx: {args.out} (input obs (n, O) float64; outputs {outputs} "
          f"(n, {policy.n_actions}))")
    return 0


def _run(args: argparse.Namespace) -> int:
    import tpq_policy

    policy = _load(args.file)
    if policy.source == "observation":
        try:
            returns = tpq_policy.gymnasium_returns(policy, args.episodes, args.seed)
        except ModuleNotFoundError as exc:
            raise CommandFailed(f"{policy.domain} runs in Gymnasium: {exc}") from None
        where = f"Gymnasium {policy.data['domain']['gymnasium']['env_id']}"
    else:
        from app.domains import get_domain

        domain = get_domain(policy.domain)
        if domain.theta_shape != policy.theta.shape:
            raise ValueError(f"{args.file}: theta.map is {policy.theta.shape} but domain "
                             f"{policy.domain} here takes {domain.theta_shape}")
        returns = native_returns(policy, domain, args.episodes, args.seed)
        where = f"tpq's {policy.domain}"
    r = np.asarray(returns)
    sd = float(r.std(ddof=1)) if len(r) > 1 else 0.0
    print(f"{policy.domain}: {args.episodes} episodes in {where}, seed {args.seed}")
    print(f"mean return {r.mean():.4f}  (sd {sd:.4f}, min {r.min():.4f}, max {r.max():.4f})")
    return 0
