"""LineWorld: a sled on a line that a person wants brought to rest at the mark x = 0.

Everything tpq needs of a domain is the :class:`core.domains.Domain` interface, vectorised over
a batch of states (``docs/domains.md``, "Adding your own task"); ``replay_drawing`` is the
optional drawing of the browser's replays (``core/drawing.py``) and ``replay_note`` and
``return_note`` what the page says of it.
"""

from __future__ import annotations

import numpy as np

from core.domains import Domain
from core.domains.base import check_actions, check_states
from core.drawing import Drawing, Part

__all__ = ["LineWorld"]


class LineWorld(Domain):
    """A sled on a line, pushed left, not at all or right, to be brought to rest at x = 0."""

    name = "line_world"
    state_names = ("x", "v")
    action_names = ("push left", "coast", "push right")
    K = 12
    T = 200
    dt = 0.1
    #: m/s² of a push, and the spread of the push's actual strength (the only randomness)
    push = 1.0
    push_noise = 0.1
    #: |x| beyond this (m) is off the track: the run ends there
    track = 3.0
    #: what the page says beside each query and with the learned policy's return
    replay_note = "The sled should come to rest on the green mark."
    return_note = "minus the sled's distance from the mark and half its speed, every step"

    @property
    def action_values(self) -> np.ndarray:
        return np.array([[-1.0], [0.0], [1.0]])

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([1.0, 1.0])

    @property
    def target_theta(self) -> np.ndarray:
        # a PD controller as softmax logits: push against x + v (features 1, x, v)
        gain = 4.0
        return np.array([[0.0, gain, gain], [0.0, 0.0, 0.0], [0.0, -gain, -gain]])

    def features(self, states: np.ndarray) -> np.ndarray:
        s = check_states(self, states)
        return np.column_stack([np.ones(len(s)), s[:, 0], s[:, 1]])

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        s = check_states(self, states)
        a = check_actions(self, actions, len(s))
        force = self.action_values[a, 0] * self.push * (1.0 + self.push_noise * rng.standard_normal(len(s)))
        v = s[:, 1] + self.dt * force
        x = s[:, 0] + self.dt * v
        return np.column_stack([x, v])

    def terminal(self, states: np.ndarray) -> np.ndarray:
        return np.abs(check_states(self, states)[:, 0]) > self.track

    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        # the distance from rest at the mark
        return -np.abs(next_states[:, 0]) - 0.5 * np.abs(next_states[:, 1])

    def terminal_reward(self, states: np.ndarray) -> np.ndarray:
        return np.full(len(states), -2.0 * self.track)  # off the track: as bad as it gets

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.column_stack([rng.uniform(-2.0, 2.0, n), rng.uniform(-0.5, 0.5, n)])

    def replay_drawing(self, states: np.ndarray, color: tuple[int, int, int]) -> Drawing:
        """The replay: the sled on its track, the mark at 0."""
        s = np.asarray(states, dtype=np.float64)
        pos = np.column_stack([s[:, 0], np.full(len(s), 0.15)])
        track = np.array([[-self.track, 0.0], [self.track, 0.0]])
        mark = np.array([[0.0, 0.0], [0.0, 0.6]])
        sled = Part("sled", "box", (0.5, 0.3), color, pos, np.zeros(len(s)))
        return Drawing([sled], [(track, (60, 60, 60), 3.0), (mark, (40, 150, 60), 3.0)],
                       [("the mark", (0.1, 0.7))], trail=pos,
                       extent=(-self.track - 0.3, self.track + 0.3, -1.0, 1.5))
