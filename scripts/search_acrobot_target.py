"""Find the Acrobot target policy θ* by a cross-entropy search on the true reward.

The search runs over all 12 parameters of the 3 × 4 softmax policy on the raw state features
(the softmax is invariant to adding one vector to every row, so one direction is redundant; the
search does not mind). Each generation draws ``--population`` candidates from a diagonal
Gaussian, scores each by its mean return over ``--episodes`` episodes from P0
(core.rollout.episode_returns) and refits the Gaussian to the best ``--elite`` fraction, with a
small extra variance that keeps the search from collapsing early (Szita & Lőrincz 2006).
Finally the final mean and every generation's best candidate are re-scored on fresh episodes,
and the best of them is printed as a Python constant for core/domains/acrobot.py.

Usage: python scripts/search_acrobot_target.py --seed 0      (about 2-3 minutes on one core)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from core.domains.acrobot import Acrobot
from core.rollout import episode_returns


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--population", type=int, default=160)
    p.add_argument("--episodes", type=int, default=20, help="episodes per candidate")
    p.add_argument("--elite", type=float, default=0.1, help="elite fraction")
    p.add_argument("--init-std", type=float, default=3.0)
    p.add_argument("--extra-std", type=float, default=0.5, help="added noise, decays linearly")
    p.add_argument("--final-episodes", type=int, default=1000)
    args = p.parse_args()

    domain = Acrobot()
    rng = np.random.default_rng(args.seed)
    shape = domain.theta_shape
    mean = np.zeros(shape)
    std = np.full(shape, args.init_std)
    n_elite = max(2, int(round(args.elite * args.population)))
    best_per_gen: list[np.ndarray] = []
    t0 = time.time()
    for it in range(args.iterations):
        cands = mean + std * rng.standard_normal((args.population, *shape))
        score = episode_returns(domain, cands, args.episodes, rng).mean(axis=1)
        elite = cands[np.argsort(score)[-n_elite:]]
        extra = args.extra_std * max(0.0, 1.0 - it / (0.8 * args.iterations))
        mean = elite.mean(axis=0)
        std = np.sqrt(elite.var(axis=0) + extra**2)
        best_per_gen.append(elite[-1])
        print(f"it {it:3d}  best {score.max():8.1f}  elite mean {np.sort(score)[-n_elite:].mean():8.1f}"
              f"  std {std.mean():.3f}  {time.time() - t0:5.0f}s", flush=True)

    finalists = np.stack([mean] + best_per_gen[-10:])
    final = episode_returns(domain, finalists, args.final_episodes, rng)
    i = int(np.argmax(final.mean(axis=1)))
    r = final[i]
    print(f"finalists' mean returns: {np.round(final.mean(axis=1), 1).tolist()}")
    print(f"chosen finalist {i}: return {r.mean():.1f} ± {r.std() / np.sqrt(len(r)):.1f} (s.e.) over "
          f"{len(r)} episodes of {domain.T} steps, mean foot distance {-r.mean() / domain.T:.3f}")
    print("TARGET_THETA = np.array(")
    print("    " + np.array2string(finalists[i], precision=4, separator=", ",
                                   floatmode="fixed").replace("\n", "\n    "))
    print(")")


if __name__ == "__main__":
    main()
