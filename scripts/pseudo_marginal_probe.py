"""Why the pseudo-marginal engine's particles are too narrow: probes of one calibration session.

    python scripts/pseudo_marginal_probe.py --domain cart_pole --selector ebc --seed 100 \\
        --set smc_pseudo_marginal=true --set smc_independent=0.5 --set smc_moves=6

Runs the session of ``tpq calibrate``'s replicate with that seed (the truth drawn from the
prior, the automated person of the paper's model answering ``--answers`` queries) and prints:

- every third update's diagnostics (weight ESS, acceptance, refreshes, the independence
  proposals' acceptance) and the learning step's seconds (posterior and query) over the last
  five answers;
- on the final particles: their summed stored log L̂(θ, U) against the same θ on fresh random
  numbers U', and another particle's θ on a particle's own U (how tightly the keys pin θ);
- the acceptance of independence proposals of several widths and degrees of freedom;
- how far ``--more`` further moves of the same kernel, the answers fixed, spread the particles.

The learner's configuration is ``tpq calibrate``'s (``--set`` as there); nothing is written.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.commands._args import domain_name, learner_setting  # noqa: E402
from app.domains import session_domain  # noqa: E402
from app.experiments.calibration import CALIBRATION_MODELS, CalibrationSpec  # noqa: E402
from core import smc  # noqa: E402
from core.hmc import regularised_covariance  # noqa: E402
from core.likelihood import choice_targets  # noqa: E402
from core.protocol import expert_choice, learning_step  # noqa: E402
from core.pseudo_marginal import new_keys  # noqa: E402
from core.seeding import session_rng  # noqa: E402

WIDTHS = ((1.0, 0.0), (1.5, 0.0), (2.0, 0.0), (3.0, 0.0), (1.5, 3.0))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", type=domain_name, default="cart_pole")
    p.add_argument("--selector", default="ebc")
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--answers", type=int, default=30)
    p.add_argument("--more", type=int, nargs="+", default=[24, 144],
                   help="further moves after the last answer (cumulative counts)")
    p.add_argument("--set", dest="settings", action="append", type=learner_setting, default=[],
                   metavar="NAME=VALUE")
    args = p.parse_args(argv)
    spec = CalibrationSpec(args.domain, args.selector, args.answers, 1, args.seed,
                           settings=dict(args.settings))
    config = spec.config()
    if not config.smc_pseudo_marginal:
        p.error("the probes read the pseudo-marginal engine's keys: --set smc_pseudo_marginal=true")
    domain = session_domain(args.domain, config)
    model = CALIBRATION_MODELS["target"]
    truth = model.sample_truth(domain, config, session_rng(args.seed, 0, "calibrate"))
    person = model.person(domain, config, truth)

    queries, choices, post, seconds = [], [], None, []
    for n in range(args.answers + 1):
        t0 = time.perf_counter()
        post, query = learning_step(domain, config, args.selector, args.seed, queries, choices,
                                    post, args.answers)
        seconds.append(time.perf_counter() - t0)
        if n % 3 == 0 or query is None:
            shown = ("weight_ess", "acceptance", "refreshed", "independent_acceptance", "unique")
            print(f"answers {n:3d}: " + ", ".join(f"{k} {post.diagnostics[k]:.3g}" for k in shown
                                                   if k in post.diagnostics))
        if query is None:
            break
        queries.append(query)
        choices.append(expert_choice(person, query, args.seed, n))
    print(f"learning step: {np.mean(seconds[-5:]):.2f} s over the last five answers")

    keep, y = choice_targets(choices)
    used = [queries[i] for i in keep]
    white = smc._Whitening(domain, config)
    u = white.to_u(post.samples, post.noise)
    assert post.state.answer_keys is not None and post.state.answer_log_likelihoods is not None
    keys = np.asarray(post.state.answer_keys, dtype=np.uint64)
    ll = np.asarray(post.state.answer_log_likelihoods)
    rng = np.random.default_rng(args.seed)

    def summed(theta_u: np.ndarray, k: np.ndarray) -> np.ndarray:
        return smc._answer_ll(domain, config, white.to_theta(theta_u), used, y, k,
                              white.noise(theta_u), rng).sum(axis=1)

    own = ll.sum(axis=1)
    fresh = np.concatenate([summed(u, new_keys(keys.shape, rng)) for _ in range(4)])
    other = np.concatenate([summed(np.roll(u, s, axis=0), keys) - own for s in range(1, 9)])
    print(f"stored Σ log L̂(θ, U): median {np.median(own):.1f}; the same θ on fresh U': median "
          f"{np.median(fresh):.1f} (sd {fresh.std():.1f}); another particle's θ on one's own U: "
          f"median {np.median(other):+.1f} nats, accepted {np.minimum(1, np.exp(other)).mean():.3f}")

    chol = np.linalg.cholesky(regularised_covariance(u))
    mean = u.mean(axis=0)
    for width, df in WIDTHS:
        independence = smc.IndependenceProposal(mean, width * chol, df)
        draw = independence.draw(4 * len(u), rng)
        start = np.tile(u, (4, 1))
        log_alpha = (np.concatenate([summed(d, keys) for d in np.split(draw, 4)])
                     + white.log_prior(draw) - np.tile(own, 4) - white.log_prior(start)
                     + independence.log_density(start) - independence.log_density(draw))
        print(f"independence proposals, width {width:g}, df {df:g}: accepted "
              f"{np.minimum(1, np.exp(log_alpha)).mean():.3f}")

    sd0, carried, scale, done, moved = u.std(axis=0), (keys, ll), post.state.step_size, 0, u
    for total in sorted(args.more):
        moved, carried, scale, *_ = smc.rejuvenate_pseudo_marginal(
            domain, config, moved, carried, used, y, scale, total - done, rng)
        done = total
        print(f"{total} more moves: particles' sd {np.median(moved.std(axis=0) / sd0):.2f} times "
              f"the final one's (median over coordinates)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
