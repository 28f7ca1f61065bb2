"""Why Bicycle does not learn: the likelihood surrogate against plain Monte Carlo.

    python scripts/bicycle_likelihood_check.py --answers 25 --seed 0 [--box-features] [--distance-unit 25]

Poses ``--answers`` Random queries on Bicycle, answered by the automated expert, and evaluates
log P(D | θ) at θ*, 0.7 θ*, θ = 0 (uniform random) and one prior draw in two ways:

- plain Monte Carlo: d(ξ, θ) from 32 fresh rollouts of θ itself (unbiased; what the model means);
- the sampler's importance-sampling surrogate (:class:`core.likelihood.ISLikelihood`, with the
  learner's reference and rollout counts), once with references drawn from the prior (as at the
  first resample) and once with references near θ* (0.8 θ* plus noise, as if the chains had
  already found it), together with the surrogate's mean Kish ESS per query at each θ.

``--box-features`` divides each of the 20 features by its size at the edge of P̂0's box (ω, ω̇, θ,
θ̇ at ±(π/150, 0.05, 0.05, 0.1), ψ at π), which brings θ*'s largest weight from 300 to 6.3;
``--distance-unit C`` multiplies the state scale of f by C (f* of Random queries has a median
of about 260 on Bicycle against 4–11 on the small domains, so log Φ(−z) reaches −10⁴ per answer).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.domains.bicycle import Bicycle  # noqa: E402
from core.learner import AutomatedExpert, LearnerConfig, prior_posterior, select_query  # noqa: E402
from core.likelihood import ISLikelihood, choice_targets, monte_carlo_log_likelihood  # noqa: E402

#: half-widths of P̂0 for ω, ω̇, θ, θ̇, and ψ's range
_BOX = (np.pi / 150, 0.05, 0.05, 0.1, np.pi)


def feature_sizes(sizes: tuple[float, ...]) -> np.ndarray:
    """Each of Bicycle's 20 features evaluated at the state sizes ``(ω, ω̇, θ, θ̇, ψ)`` -> ``(20,)``."""
    w, wd, t, td, p = sizes
    return np.array([1, w, wd, w * w, wd * wd, w * wd, t, td, t * t, td * td, t * td, w * t,
                     w * t * t, w * w * t, p, p * p, p * t, p, p * p, p * t])


class _Variant(Bicycle):
    """Bicycle with rescaled features and distance (θ* is rescaled so it is the same policy)."""

    def __init__(self, box_features: bool, distance_unit: float) -> None:
        super().__init__()
        object.__setattr__(self, "_sizes", feature_sizes(_BOX) if box_features else np.ones(20))
        object.__setattr__(self, "_unit", float(distance_unit))

    def features(self, states: np.ndarray) -> np.ndarray:
        return super().features(states) / self._sizes

    @property
    def target_theta(self) -> np.ndarray:
        return super().target_theta * self._sizes

    @property
    def state_scale(self) -> np.ndarray:
        return super().state_scale * self._unit


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--answers", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--box-features", action="store_true")
    p.add_argument("--distance-unit", type=float, default=1.0)
    args = p.parse_args(argv)
    if args.answers < 1 or args.seed < 0 or not args.distance_unit > 0:
        p.error(f"need --answers >= 1, --seed >= 0, --distance-unit > 0; got {args.answers}, "
                f"{args.seed}, {args.distance_unit}")
    dom = _Variant(args.box_features, args.distance_unit)
    cfg = LearnerConfig.for_domain(dom)
    rng = np.random.default_rng(args.seed)
    prior = prior_posterior(dom, cfg, rng)
    expert = AutomatedExpert(dom, cfg)
    queries = [select_query(dom, cfg, "random", prior, rng) for _ in range(args.answers)]
    keep, y = choice_targets([expert.answer(q, rng) for q in queries])
    used = [queries[i] for i in keep]
    target = dom.target_theta
    names = ("θ*", "0.7 θ*", "θ = 0", "a prior draw")
    points = np.stack([target, 0.7 * target, np.zeros_like(target), prior.samples[0]])

    rows = {"plain Monte Carlo (32 fresh rollouts)": monte_carlo_log_likelihood(
        dom, points, used, y, 32, cfg.sigma_r, rng, cfg.scale(dom))}
    ess = {}
    near = 0.8 * target + 0.3 * rng.standard_normal((cfg.n_references,) + target.shape)
    for label, refs in (("surrogate, prior references", prior.samples[: cfg.n_references]),
                        ("surrogate, references near θ*", near)):
        surrogate = ISLikelihood(dom, used, y, refs, cfg.n_rollouts_per_reference, cfg.sigma_r,
                                 rng, cfg.scale(dom))
        rows[label] = surrogate.log_likelihood(points)
        ess[label] = surrogate.importance_ess(points).mean(axis=1)

    print(f"Bicycle, {len(used)} Random answers, seed {args.seed}, box features "
          f"{args.box_features}, distance unit {args.distance_unit}: log P(D | θ)")
    print(f"{'':40s}" + "".join(f"{n:>14s}" for n in names))
    for label, values in rows.items():
        print(f"{label:40s}" + "".join(f"{v:14.1f}" for v in values))
    for label, values in ess.items():
        print(f"{'  its ESS per query (of ' + str(surrogate.N) + ')':40s}"
              + "".join(f"{v:14.2f}" for v in values) + f"   [{label.split(', ')[1]}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
