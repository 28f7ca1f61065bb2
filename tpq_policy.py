"""Load and run a policy that a person taught tpq, with numpy alone.

A policy file (``GET /api/v1/sessions/{id}/policy/file``, ``tpq policy export``) holds all that
acting needs: the domain, its feature map φ with its parameters, θ (the MAP and a few posterior
draws), the actions and where it came from. The policy is the softmax
π(a | x) = exp(φ(x)·θ_a) / Σ_b exp(φ(x)·θ_b), or for a Box action space (``actions.kind``
``"box"``) the linear Gaussian a = θ φ(x) + σ ε, ε ~ N(0, I), clipped to the Box. In a
Gymnasium loop::

    import tpq_policy
    policy = tpq_policy.load("policy.json")
    action = policy.act(obs, rng)          # rng: a numpy.random.Generator

This module is one file that imports only numpy (and, for the rare domain whose features are
not written out, tpq's ``core``; for :func:`gymnasium_returns`, Gymnasium): copy it next to
your code, or use it from an installed tpq. The format: ``docs/domains.md``, "Policy files".
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FORMAT", "VERSION", "PolicyFileError", "Policy", "load", "from_dict",
           "gymnasium_returns"]

FORMAT = "tpq-policy"
VERSION = 1

#: the named transforms a ``"polynomial"`` variable may apply before its offset and scale
TRANSFORMS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    # the Bicycle's ψ̂: the heading measured from the other side
    "psi_hat": lambda x: np.where(x > 0.0, -np.pi - x, np.pi - x),
}


class PolicyFileError(ValueError):
    """A policy file that is not one this loader can run; the message names what is wrong."""


def _need(d: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise PolicyFileError(f"{where}: missing {key!r}")
    if not isinstance(d[key], kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise PolicyFileError(f"{where}.{key} must be {names}, got {type(d[key]).__name__}")
    return d[key]


def _matrix(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PolicyFileError(f"{where} is not an array of numbers: {exc}") from None
    if arr.shape != shape:
        raise PolicyFileError(f"{where} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PolicyFileError(f"{where} must be finite")
    return arr


class _Polynomial:
    """φ_f(x) = Π_j z_j^e_fj, z_j = (t_j(x[index_j]) − offset_j) / scale_j."""

    def __init__(self, spec: dict[str, Any]) -> None:
        variables = _need(spec, "variables", list, "features")
        terms = _need(spec, "terms", list, "features")
        self.index, self.offset, self.scale, self.transform = [], [], [], []
        for j, v in enumerate(variables):
            where = f"features.variables[{j}]"
            self.index.append(_need(v, "index", int, where))
            self.offset.append(float(_need(v, "offset", (int, float), where)))
            scale = float(_need(v, "scale", (int, float), where))
            if not np.isfinite(scale) or scale == 0.0:
                raise PolicyFileError(f"{where}.scale must be finite and non-zero, got {scale}")
            self.scale.append(scale)
            t = v.get("transform")
            if t is not None and t not in TRANSFORMS:
                raise PolicyFileError(f"{where}.transform {t!r} is unknown; known: "
                                      f"{', '.join(TRANSFORMS)}")
            self.transform.append(t)
        self.terms = np.asarray(terms, dtype=np.int64) if terms else np.zeros((0, len(variables)))
        if self.terms.ndim != 2 or self.terms.shape[1] != len(variables) or np.any(self.terms < 0):
            raise PolicyFileError(f"features.terms must be F rows of {len(variables)} "
                                  "non-negative integer exponents")
        self.n_features = len(self.terms)
        #: each feature's factors, the variables in order, each as often as its exponent
        self.factors = [[j for j, e in enumerate(row.tolist()) for _ in range(e)]
                        for row in self.terms]
        self.n_inputs = max(self.index, default=-1) + 1

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if x.shape[1] < self.n_inputs:
            raise ValueError(f"observations must have at least {self.n_inputs} entries, got "
                             f"{x.shape[1]}")
        z = []
        for i, o, s, t in zip(self.index, self.offset, self.scale, self.transform, strict=True):
            col = x[:, i] if t is None else TRANSFORMS[t](x[:, i])
            z.append((col - o) / s)
        out = np.ones((len(x), self.n_features))
        for f, factors in enumerate(self.factors):
            for j in factors:
                out[:, f] *= z[j]
        return out


def _domain_features(spec: dict[str, Any], domain: str) -> Callable[[np.ndarray], np.ndarray]:
    """The domain's own feature function, for a file whose features are not written out: a
    built-in domain's from tpq's ``core``, a plugin's from its entry point (no web import)."""
    try:
        from core.domains import BUILTIN_DOMAINS, builtin_domain
    except ModuleNotFoundError:
        raise PolicyFileError(f"the features of domain {domain!r} are its own function "
                              "(features.kind 'domain'): this needs tpq installed") from None
    if domain in BUILTIN_DOMAINS:
        d = builtin_domain(domain)
    else:
        from importlib.metadata import entry_points

        found = [ep for ep in entry_points(group="tpq.domains") if ep.name == domain]
        if not found:
            raise PolicyFileError(f"features.kind 'domain': no installed domain {domain!r}")
        made = found[0].load()
        d = made()
    return d.features


class Policy:
    """A softmax policy read from a policy file: :meth:`probs` and :meth:`act` on an
    observation (a Gymnasium observation, or a native domain's state row)."""

    def __init__(self, data: dict[str, Any]) -> None:
        if not isinstance(data, dict):
            raise PolicyFileError("a policy file is a JSON object")
        fmt = data.get("format")
        if fmt != FORMAT:
            raise PolicyFileError(f"format must be {FORMAT!r}, got {fmt!r}: not a tpq policy file")
        version = data.get("version")
        if version != VERSION:
            raise PolicyFileError(f"version {version!r} is not one this loader reads "
                                  f"(it reads {VERSION})")
        self.data = data
        domain = _need(data, "domain", dict, "file")
        self.domain: str = _need(domain, "name", str, "domain")
        actions = _need(data, "actions", dict, "file")
        self.action_names: list[str] = _need(actions, "names", list, "actions")
        n = _need(actions, "n", int, "actions")
        if n != len(self.action_names) or n < 1:
            raise PolicyFileError(f"actions.n is {n} but actions.names has "
                                  f"{len(self.action_names)}")
        #: a Box's ``(low, high, sd)``, each ``(U,)``; ``None`` for discrete actions
        self.box: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if actions.get("kind", "discrete") == "box":
            low, high, sd = (_matrix(_need(actions, k, list, "actions"), (n,), f"actions.{k}")
                             for k in ("low", "high", "sd"))
            if np.any(high <= low) or np.any(sd <= 0.0):
                raise PolicyFileError("actions: a Box needs low < high and sd > 0")
            self.box = (low, high, sd)
        elif actions.get("kind", "discrete") != "discrete":
            raise PolicyFileError(f"actions.kind {actions.get('kind')!r} is unknown "
                                  "(discrete or box)")
        spec = _need(data, "features", dict, "file")
        kind = _need(spec, "kind", str, "features")
        self._features: Callable[[np.ndarray], np.ndarray]
        if kind == "polynomial":
            poly = _Polynomial(spec)
            self._features, F = poly, poly.n_features
        elif kind == "domain":
            self._features = _domain_features(spec, self.domain)
            F = _need(spec, "n_features", int, "features")
        else:
            raise PolicyFileError(f"features.kind {kind!r} is unknown (polynomial or domain)")
        self.source: str = spec.get("source", "state")
        shape = spec.get("observation_shape")
        if shape is not None and (not isinstance(shape, list) or not shape or not all(
                isinstance(n, int) and n > 0 for n in shape)):
            raise PolicyFileError("features.observation_shape must be a list of positive "
                                  f"integers, got {shape!r}")
        #: the shape of one observation when it is not a vector (a 2-D Box: highway-env's
        #: kinematics); :meth:`features` flattens it in C order first. ``None``: a vector
        self.observation_shape: tuple[int, ...] | None = None if shape is None else tuple(shape)
        theta = _need(data, "theta", dict, "file")
        #: the MAP θ ``(A, F)``, the policy :meth:`act` follows
        self.theta = _matrix(_need(theta, "map", list, "theta"), (n, F), "theta.map")
        draws = theta.get("draws", [])
        #: a few posterior draws ``(D, A, F)``: other policies the answers allow
        self.draws = _matrix(draws, (len(draws), n, F), "theta.draws") if draws else np.zeros(
            (0, n, F))

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    def features(self, obs: Any) -> np.ndarray:
        """φ of one observation ``(O,)`` -> ``(F,)``, or of a batch ``(n, O)`` -> ``(n, F)``; for
        a file with ``features.observation_shape`` (an N-D Box), one observation of that shape
        or a batch ``(n, *shape)``, flattened in C order as tpq flattened it."""
        x = np.asarray(obs, dtype=np.float64)
        shape = self.observation_shape
        if shape is not None:  # an N-D observation: one of that shape, or a batch of them
            if x.shape == shape:
                return self._features(x.reshape(1, -1))[0]
            if x.shape[1:] != shape:
                raise ValueError(f"observations must have shape {shape} (or (n, *{shape}) for "
                                 f"a batch), got {x.shape}")
            return self._features(x.reshape(len(x), -1))
        phi = self._features(np.atleast_2d(x))
        return phi[0] if x.ndim == 1 else phi

    def mean(self, obs: Any, theta: np.ndarray | None = None) -> np.ndarray:
        """A Box policy's mean action θ φ(obs), unclipped: ``(O,)`` -> ``(U,)`` or ``(n, O)`` ->
        ``(n, U)``."""
        if self.box is None:
            raise ValueError("a softmax policy has action probabilities (probs), not a mean")
        return self.features(obs) @ (self.theta if theta is None else theta).T

    def probs(self, obs: Any, theta: np.ndarray | None = None) -> np.ndarray:
        """π(· | obs): ``(O,)`` -> ``(A,)`` or ``(n, O)`` -> ``(n, A)``; ``theta`` another
        ``(A, F)`` (such as one of :attr:`draws`) instead of the MAP."""
        if self.box is not None:
            raise ValueError("a Gaussian policy on a Box has a density, not action "
                             "probabilities: use mean (and actions.sd)")
        z = self.features(obs) @ (self.theta if theta is None else theta).T
        z = z - z.max(axis=-1, keepdims=True)
        np.exp(z, out=z)
        return z / z.sum(axis=-1, keepdims=True)

    def act(self, obs: Any, rng: np.random.Generator,
            theta: np.ndarray | None = None) -> Any:
        """An action index drawn from π(· | obs) with one ``rng.random()`` (the inverse CDF, as
        tpq's rollouts draw: the same generator gives tpq's own actions). A Box policy: the
        float64 ``(U,)`` array θ φ(obs) + σ ε clipped to the Box, ε from one
        ``rng.standard_normal(U)`` (as tpq draws it)."""
        if self.box is not None:
            low, high, sd = self.box
            m = self.mean(obs, theta)
            if m.ndim != 1:
                raise ValueError("act takes one observation; mean takes a batch")
            return np.clip(m + sd * rng.standard_normal(len(sd)), low, high)
        p = self.probs(obs, theta)
        if p.ndim != 1:
            raise ValueError("act takes one observation; probs takes a batch")
        u = rng.random()
        a, c = 0, 0.0
        for j in range(len(p) - 1):
            c += p[j]
            a += u >= c
        return a

    def greedy(self, obs: Any) -> Any:
        """The most probable action at ``obs`` (a Box policy's: its mean, clipped)."""
        if self.box is not None:
            return np.clip(self.mean(obs), self.box[0], self.box[1])
        return int(np.argmax(self.probs(obs)))


def from_dict(data: dict[str, Any]) -> Policy:
    """The :class:`Policy` of a policy file's JSON object."""
    return Policy(data)


def load(path: str | Path) -> Policy:
    """The :class:`Policy` of the file at ``path``; :class:`PolicyFileError` naming what is
    wrong with it (or ``OSError`` if it cannot be read)."""
    text = Path(path).read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PolicyFileError(f"{path} is not JSON: {exc}") from None
    return Policy(data)


def gymnasium_returns(policy: Policy, episodes: int, seed: int,
                      env_kwargs: dict[str, Any] | None = None) -> list[float]:
    """The return of ``episodes`` episodes of ``policy`` in Gymnasium itself (``gym.make`` with
    its time limit). Episode i draws from ``default_rng([seed, i])``: first its reset seed
    (``integers(0, 2**31)``), then one number per step (:meth:`Policy.act`), as tpq's
    evaluation of one episode from that generator does."""
    import gymnasium

    gym = policy.data["domain"].get("gymnasium")
    if not isinstance(gym, dict) or "env_id" not in gym:
        raise PolicyFileError(f"domain {policy.domain!r} is not a Gymnasium environment")
    kwargs = dict(gym.get("env_kwargs") or {}, **(env_kwargs or {}))
    env = gymnasium.make(gym["env_id"], **kwargs)
    out = []
    try:
        for i in range(episodes):
            rng = np.random.default_rng([seed, i])
            obs, _ = env.reset(seed=int(rng.integers(0, 2**31)))
            total, done = 0.0, False
            while not done:
                obs, r, term, trunc, _ = env.step(policy.act(obs, rng))
                total += float(r)
                done = term or trunc
            out.append(total)
    finally:
        env.close()
    return out

