"""``tpq domains``: sizes of every domain and the returns of its target and of uniform random.

``tpq domains [--json] [--episodes N] [--seed S] [--domain NAME ...]``; ``--json`` prints a list
of objects with the keys :data:`KEYS`, otherwise a table that adds the standard errors.

Each domain's episodes from P0 are rolled out by :func:`core.protocol.target_and_uniform_returns`, target θ*
and uniform random (θ = 0) in one batch, with the generator ``session_rng(seed, 0, "evaluate")``
so that every domain's figures depend only on the seed and the number of episodes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from app.commands._args import domain_name, positive_int
from app.domains import domain_names, get_domain, has_target, is_plugin, plugin_errors
from core.protocol import target_and_uniform_returns
from core.rollout import episode_returns
from core.seeding import session_rng

__all__ = ["register", "summarise", "run"]

#: the keys of each object of ``--json``, in order
KEYS = ("name", "state_dim", "n_actions", "n_features", "K", "K_range", "T", "target_return",
        "uniform_return")


def summarise(name: str, n_episodes: int, seed: int) -> tuple[dict[str, Any], dict[str, float | None]]:
    """Sizes and mean returns of domain ``name`` over ``n_episodes`` episodes from P0.

    Returns the row (the :data:`KEYS`) and the standard errors of its two means
    (``target_se``, ``uniform_se``; 0 for a single episode).
    """
    domain = get_domain(name)
    rng = session_rng(seed, 0, "evaluate")
    if has_target(name):
        returns = target_and_uniform_returns(domain, n_episodes, rng)
    else:  # uniform random only (the same episodes as its row of the pair would be)
        uniform = episode_returns(domain, np.zeros(domain.theta_shape), n_episodes, rng,
                                  uniform=np.array([True]))[0]
        returns = np.stack([np.full(n_episodes, np.nan), uniform])
    mean = returns.mean(axis=1)
    se = returns.std(axis=1, ddof=1) / math.sqrt(n_episodes) if n_episodes > 1 else np.zeros(2)
    row = {
        "name": name,
        "state_dim": domain.state_dim,
        "n_actions": domain.n_actions,
        "n_features": domain.n_features,
        "K": domain.K,
        "K_range": list(domain.K_range),
        "T": domain.T,
        "target_return": None if np.isnan(mean[0]) else float(mean[0]),
        "uniform_return": float(mean[1]),
    }
    return row, {"target_se": None if np.isnan(se[0]) else float(se[0]),
                 "uniform_se": float(se[1])}


def _table(rows: list[tuple[dict[str, Any], dict[str, float | None]]], n_episodes: int, seed: int) -> str:
    head = (f"{'domain':<26}{'S':>3}{'A':>3}{'F':>4}{'K':>5}{'K range':>11}{'T':>7}"
            f"  {'target return':>22}  {'uniform return':>22}")
    lines = [head, "-" * len(head)]
    for row, se in rows:
        target = ("no target" if row["target_return"] is None
                  else f"{row['target_return']:.2f} ± {se['target_se']:.2f}")
        uniform = f"{row['uniform_return']:.2f} ± {se['uniform_se']:.2f}"
        lines.append(f"{row['name']:<26}{row['state_dim']:>3}{row['n_actions']:>3}{row['n_features']:>4}"
                     f"{row['K']:>5}{'{}..{}'.format(*row['K_range']):>11}{row['T']:>7}"
                     f"  {target:>22}  {uniform:>22}")
    lines.append(f"mean ± standard error over {n_episodes} episodes from P0, seed {seed}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    errors = plugin_errors()
    rows = []
    for name in args.domain or [n for n in domain_names() if not (is_plugin(n) and n in errors)]:
        try:
            get_domain(name)
        except ValueError as exc:  # a Gymnasium domain whose target file is broken
            errors[name] = str(exc)
            continue
        rows.append(summarise(name, args.episodes, args.seed))
    if args.json:
        print(json.dumps([row for row, _ in rows], indent=2))
    else:
        print(_table(rows, args.episodes, args.seed))
    for why in errors.values():  # installed plugins that cannot be used, and why
        print(f"tpq domains: {why}", file=sys.stderr)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "domains", help="list the domains with their sizes and target / uniform-random returns",
        description=__doc__.splitlines()[0].split(": ", 1)[1],
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list of objects")
    parser.add_argument("--episodes", type=positive_int, default=100, metavar="N",
                        help="episodes from P0 per policy and domain (default 100)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    parser.add_argument("--domain", action="append", type=domain_name, metavar="NAME",
                        help="only this domain (repeatable; default: every domain)")
    parser.set_defaults(func=run)
