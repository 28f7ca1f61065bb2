"""Episode lengths of the target and the uniform-random policy, for docs/domains.md.

For each domain: how many steps an episode from P0 lives before it reaches an absorbing state
(Mountain Car: the goal; Cart-Pole, Bicycle: a failure) within the horizon T, and the fraction
of episodes that reach one. Rollouts go through :func:`core.rollout.rollout` in chunks of
``--chunk`` steps, each chunk starting where the last one stopped (absorbing states stay
absorbing), so that a 30000-step Bicycle episode never holds more than one chunk of states.

    python scripts/episode_lengths.py --episodes 100 --seed 0 [--domain NAME ...]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from app.commands._args import domain_name
from app.domains import get_domain
from core.domains import BUILTIN_DOMAINS
from core.rollout import rollout
from core.seeding import session_rng


def lengths(name: str, n_episodes: int, seed: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Steps taken from a live state ``(2, n_episodes)`` int and whether the episode ended
    ``(2, n_episodes)`` bool; target in row 0, uniform random in row 1 (θ = 0 for a softmax
    policy, uniform over the Box for continuous actions, as the normalised score's baseline)."""
    domain = get_domain(name)
    rng = session_rng(seed, 0, "evaluate")
    thetas = np.stack([domain.target_theta, np.zeros(domain.theta_shape)])
    s = np.broadcast_to(domain.sample_start(n_episodes, rng), (2, n_episodes, domain.state_dim))
    alive = np.zeros((2, n_episodes), dtype=np.int64)
    done = 0
    while done < domain.T:
        k = min(chunk, domain.T - done)
        r = rollout(domain, thetas, s, 1, k, rng, uniform=np.array([False, True]))
        alive += r.alive[:, :, 0].sum(axis=-1)
        s = r.states[:, :, 0, -1]
        done += k
    ended = domain.terminal(s.reshape(-1, domain.state_dim)).reshape(2, n_episodes)
    return alive, ended


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=1000)
    parser.add_argument("--domain", action="append", type=domain_name, metavar="NAME",
                        help="a domain (repeatable; default: every built-in one)")
    args = parser.parse_args()
    n = args.episodes
    print(f"{n} episodes from P0, seed {args.seed}; steps lived (mean ± s.e., min, max) "
          "and fraction of episodes that end (goal or failure) within T")
    for name in args.domain or BUILTIN_DOMAINS:
        t0 = time.perf_counter()
        alive, ended = lengths(name, n, args.seed, args.chunk)
        for label, steps, end in zip(("target", "uniform"), alive, ended, strict=True):
            se = steps.std(ddof=1) / math.sqrt(n) if n > 1 else 0.0
            print(f"{name:<18}{label:<8} steps {steps.mean():9.1f} ± {se:7.1f} "
                  f"[{steps.min()}, {steps.max()}]  ended {end.mean():.3f}")
        print(f"{'':<18}({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
