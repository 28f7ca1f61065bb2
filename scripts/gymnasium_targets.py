"""Write the target policies tpq ships for Gymnasium environments (``app/gymnasium_targets/``)
and print their mean returns beside the uniform-random policy's::

    python scripts/gymnasium_targets.py [--episodes 40] [--seed 0]

- ``CartPole-v1``: tpq's own Cart-Pole target (``core.domains.cart_pole``) mapped to
  Gymnasium's two actions and raw observation.
- ``LunarLander-v3``: hand-written from Gymnasium's heuristic lander
  (``gymnasium.envs.box2d.lunar_lander.heuristic``). It fires the engine whose control signal
  is largest among "none" (0.05), main (the hover signal h = −0.5 y − 0.5 ẏ) and left / right
  (± the angle signal g = 0.25 x + 0.5 ẋ − 0.5 φ − φ̇), which is the heuristic's decision
  written as an argmax of linear functions of the observation, without its |x| term in the
  hover target and its override once a leg touches (neither is linear). Softened to a softmax
  with β = 100.
- ``Pendulum-v1`` (a Box of one torque, Gaussian policies): the mean torque
  u = −7 + 7 cos θ − 8 sin θ − 1.8 θ̇ on the observation [cos θ, sin θ, θ̇]. Near the top
  (cos θ ≈ 1) it is a PD controller, −8 sin θ − 1.8 θ̇; hanging down (cos θ ≈ −1) its offset
  −14 saturates the torque, which swings the pendulum up one way. Hand-rounded from a
  cross-entropy search over the four weights (with the Box's σ = 0.4 on top).
- ``MountainCarContinuous-v0`` (a Box of one force): u = 100 v, the force along the car's
  velocity, saturated: it pumps energy into the swing until the car reaches the flag.
- ``InvertedPendulum-v5`` (MuJoCo, ``gymnasium[mujoco]``; a Box of one force): the
  hand-written linear controller u = x + 10 φ + ẋ + φ̇ on [x, φ, ẋ, φ̇] (cart position, pole
  angle, their velocities): push the cart under the way the pole falls.

A file holds ``weights``: (A, 1 + O) on ``[1, obs]`` in the environment's units; other keys are
notes. Users put their own in the folder ``TPQ_GYMNASIUM_TARGETS`` names (docs/domains.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.domains import GYMNASIUM_TARGETS  # noqa: E402
from core.domains.cart_pole import gymnasium_target_weights  # noqa: E402
from core.domains.gym_adapter import GymnasiumDomain  # noqa: E402
from core.rollout import episode_returns  # noqa: E402

LANDER_BETA = 100.0


def lunar_lander_weights() -> np.ndarray:
    """(4, 9) on [1, x, y, ẋ, ẏ, φ, φ̇, leg_1, leg_2]: actions none, left, main, right."""
    g = np.array([0.0, 0.25, 0.0, 0.5, 0.0, -0.5, -1.0, 0.0, 0.0])
    h = np.array([0.0, 0.0, -0.5, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0])
    none = np.zeros(9)
    none[0] = 0.05
    return LANDER_BETA * np.stack([none, g, h, -g])


TARGETS = {
    "CartPole-v1": (gymnasium_target_weights, "core.domains.cart_pole.gymnasium_target_weights():"
                    " tpq's Cart-Pole target mapped to CartPole-v1's two actions"),
    "LunarLander-v3": (lunar_lander_weights, "scripts/gymnasium_targets.py: Gymnasium's heuristic "
                       "lander as a softmax of linear signals, beta = 100"),
    "Pendulum-v1": (lambda: np.array([[-7.0, 7.0, -8.0, -1.8]]),
                    "scripts/gymnasium_targets.py: the Gaussian policy's mean torque "
                    "-7 + 7 cos - 8 sin - 1.8 thetadot, a PD controller at the top that "
                    "saturates hanging down"),
    "MountainCarContinuous-v0": (lambda: np.array([[0.0, 0.0, 100.0]]),
                                 "scripts/gymnasium_targets.py: the Gaussian policy's mean force "
                                 "100 v, pushing along the velocity"),
    "InvertedPendulum-v5": (lambda: np.array([[0.0, 1.0, 10.0, 1.0, 1.0]]),
                            "scripts/gymnasium_targets.py: the Gaussian policy's mean force "
                            "x + 10 phi + xdot + phidot"),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", nargs="*", help="these environment ids only (default: all)")
    a = p.parse_args()
    for env_id, (weights, source) in TARGETS.items():
        if a.only and env_id not in a.only:
            continue
        w = weights()
        d = GymnasiumDomain(env_id, target_weights=w)
        rng = np.random.default_rng(a.seed)
        target = episode_returns(d, d.target_theta, a.episodes, rng)[0]
        uniform = episode_returns(d, np.zeros(d.theta_shape), a.episodes, rng,
                                  uniform=np.array([True]))[0]  # on a Box: uniform over it
        note = {"env_id": env_id, "features": "[1, obs] in the environment's units",
                "weights": w.tolist(), "source": source,
                "returns": f"target {target.mean():.1f} (median {np.median(target):.1f}), "
                           f"uniform {uniform.mean():.1f}; {a.episodes} episodes, seed {a.seed}"}
        (GYMNASIUM_TARGETS / f"{env_id}.json").write_text(json.dumps(note, indent=1) + "\n")
        print(f"{env_id}: {note['returns']}")


if __name__ == "__main__":
    main()
