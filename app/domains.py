"""Every domain tpq offers: the built-in ones (the registry :data:`core.domains.BUILTIN_DOMAINS`)
and those that installed packages register under the entry-point group
:data:`ENTRY_POINT_GROUP`. :func:`get_domain` is the one way to a domain by its name, for the
commands, the scripts, the REST API and the replays alike.

Any Gymnasium environment with a discrete action space and a vector observation is the domain
``gymnasium:<env id>`` (:mod:`core.domains.gym_adapter`, the extra ``tpq[gymnasium]``); those
with a target policy (bundled in ``app/gymnasium_targets/`` or in the folder that
``TPQ_GYMNASIUM_TARGETS`` names, one ``<env id>.json`` each) are listed and offered, and
``TPQ_GYMNASIUM_ENVS`` (comma-separated ids) offers more.

A package adds a domain with, in its ``pyproject.toml``::

    [project.entry-points."tpq.domains"]
    line_world = "tpq_line_world:LineWorld"

The entry point names the domain and loads a :class:`core.domains.Domain` subclass (or any
callable returning a ``Domain`` instance) whose ``name`` is that entry point's name. The
contract it must meet is in ``docs/domains.md``, "Adding your own task". ``tpq domains``, ``tpq
run``, ``tpq experiment``, the REST API and the page then use it like a built-in domain. A
built-in name cannot be taken over; a plugin that fails to load, or loads something that is not
a domain, is an error naming the entry point and its package when it is asked for, and is
listed by :func:`plugin_errors` (``tpq domains`` prints them) without breaking the others.
"""

from __future__ import annotations

import functools
import importlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points, version
from pathlib import Path

import numpy as np

from core import domains as builtin
from core.domains import Domain
from core.domains.gym_adapter import GYMNASIUM_PREFIX, GymnasiumDomain
from core.model import LearnerConfig

__all__ = ["ENTRY_POINT_GROUP", "DomainSource", "domain_names", "get_domain", "domain_source",
           "plugin_errors", "is_plugin", "is_domain", "check_domain", "gymnasium_target",
           "GYMNASIUM_TARGETS", "has_target", "session_domain"]

ENTRY_POINT_GROUP = "tpq.domains"
#: the targets tpq ships for Gymnasium environments, ``<env id>.json``
GYMNASIUM_TARGETS = Path(__file__).with_name("gymnasium_targets")


def gymnasium_target(env_id: str) -> tuple[np.ndarray, Path] | None:
    """The target weights ``(A, 1 + O)`` on ``[1, obs]`` for ``env_id`` and the file they came
    from: ``$TPQ_GYMNASIUM_TARGETS/<env id>.json`` first, then tpq's own; ``None`` if neither
    has one. A file is ``{"weights": [[...], ...]}`` (other keys are notes)."""
    folders = [Path(p) for p in os.environ.get("TPQ_GYMNASIUM_TARGETS", "").split(os.pathsep) if p]
    for folder in [*folders, GYMNASIUM_TARGETS]:
        path = folder / f"{env_id}.json"
        if path.is_file():
            try:
                weights = np.asarray(json.loads(path.read_text())["weights"], dtype=np.float64)
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"target file {path} is not {{\"weights\": [[...], ...]}}: "
                                 f"{exc}") from exc
            return weights, path
    return None


@functools.cache
def _gymnasium(name: str) -> GymnasiumDomain:
    """The domain ``gymnasium:<env id>``, built once per process (it keeps a pool of
    environments per thread, which a start resets completely)."""
    env_id = name[len(GYMNASIUM_PREFIX):]
    # pictures are drawn off-screen: no display, and SDL would complain of a missing one
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    target = gymnasium_target(env_id)
    try:
        return GymnasiumDomain(env_id, target_weights=None if target is None else target[0])
    except ValueError:  # no such environment, or not one tpq can teach: says so itself
        raise
    except Exception as exc:  # a missing Box2D, a broken environment
        hint = " (for tpq: pip install 'tpq[box2d]')" if "Box2D" in str(exc) else ""
        raise ValueError(f"domain {name!r} could not be created: {type(exc).__name__}: {exc}"
                         f"{hint}") from exc


def _offered_gymnasium() -> tuple[str, ...]:
    """The Gymnasium domains listed: those with a target, and ``TPQ_GYMNASIUM_ENVS``'s, that
    can be built here (none without the gymnasium package)."""
    ids = {p.stem for p in GYMNASIUM_TARGETS.glob("*.json")}
    for folder in os.environ.get("TPQ_GYMNASIUM_TARGETS", "").split(os.pathsep):
        if folder and Path(folder).is_dir():
            ids |= {p.stem for p in Path(folder).glob("*.json")}
    ids |= {i.strip() for i in os.environ.get("TPQ_GYMNASIUM_ENVS", "").split(",") if i.strip()}
    return tuple(GYMNASIUM_PREFIX + i for i in sorted(ids) if _can_make(i))


def _can_make(env_id: str) -> bool:
    """Whether Gymnasium and the module of ``env_id``'s entry point import here (a cheap test:
    building the domain measures its features over 256 starts)."""
    try:
        import gymnasium

        if ":" in env_id:  # "module:EnvId": the module registers the environment on import
            importlib.import_module(env_id.split(":")[0])
        entry = gymnasium.spec(env_id.split(":")[-1]).entry_point
        if isinstance(entry, str):
            importlib.import_module(entry.split(":")[0])
    except Exception:  # no gymnasium, no such id, a missing Box2D
        return False
    return True


@dataclass(frozen=True)
class DomainSource:
    """Where a domain comes from: ``"built-in"``, or the distribution and object of a plugin."""

    name: str
    origin: str
    entry_point: str | None = None


@functools.cache
def _plugins() -> dict[str, EntryPoint]:
    """The group's entry points by name, built-in names left out (read once per process)."""
    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in builtin.BUILTIN_DOMAINS and ep.name not in found:
            found[ep.name] = ep
    return found


def _package(ep: EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return f"{dist.name} {dist.version}" if dist is not None else "an unknown package"


def domain_names() -> tuple[str, ...]:
    """The built-in domains' names, the plugins' in name order, then the Gymnasium domains
    offered (any other ``gymnasium:<env id>`` is usable too: :func:`is_domain`)."""
    return tuple(builtin.BUILTIN_DOMAINS) + tuple(sorted(_plugins())) + _offered_gymnasium()


def check_domain(name: str) -> str:
    """``name`` if it names a usable domain, else ``ValueError`` saying why (the known names,
    a plugin's defect, or what a Gymnasium id lacks)."""
    if name.startswith(GYMNASIUM_PREFIX):
        _gymnasium(name)
        return name
    if name not in builtin.BUILTIN_DOMAINS and name not in _plugins():
        raise ValueError(f"unknown domain {name!r}; known domains: {', '.join(domain_names())}"
                         f", or {GYMNASIUM_PREFIX}<env id> for a Gymnasium environment")
    return name


def has_target(name: str) -> bool:
    """Whether domain ``name`` has a target policy θ* (:attr:`core.domains.Domain.has_target`:
    every built-in domain does, a Gymnasium domain only with target weights)."""
    return get_domain(name).has_target


def is_domain(name: str) -> bool:
    try:
        check_domain(name)
    except ValueError:
        return False
    return True


def is_plugin(name: str) -> bool:
    return name in _plugins()


def domain_source(name: str) -> DomainSource:
    if name in builtin.BUILTIN_DOMAINS:
        return DomainSource(name, "built-in")
    if name.startswith(GYMNASIUM_PREFIX):
        d = _gymnasium(name)
        return DomainSource(name, f"gymnasium {version('gymnasium')}", str(d.spec.entry_point))
    ep = _plugins().get(name)
    if ep is None:
        raise ValueError(f"unknown domain {name!r}; known domains: {', '.join(domain_names())}")
    return DomainSource(name, _package(ep), ep.value)


@functools.cache
def _load(name: str) -> Callable[[], object]:
    """What the entry point ``name`` names: a Domain subclass, or anything that makes one when
    called (what it returns, and whether it can be called at all, :func:`get_domain` checks)."""
    ep = _plugins()[name]
    try:
        return ep.load()
    except Exception as exc:
        raise ValueError(f"domain {name!r} ({ep.value}, from {_package(ep)}) failed to load: "
                         f"{type(exc).__name__}: {exc}") from exc


def get_domain(name: str) -> Domain:
    """A fresh instance of the domain called ``name``, built-in or plugin; ``ValueError``
    naming the known ones, or the plugin and what is wrong with it. A Gymnasium domain is the
    process's one instance."""
    if name in builtin.BUILTIN_DOMAINS:
        return builtin.builtin_domain(name)
    if name not in _plugins():
        check_domain(name)  # a Gymnasium domain, or a ValueError naming the known ones
        return _gymnasium(name)
    factory = _load(name)
    ep = _plugins()[name]
    try:
        domain = factory()
    except Exception as exc:
        raise ValueError(f"domain {name!r} ({ep.value}) could not be created: "
                         f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(domain, Domain):
        raise ValueError(f"domain {name!r} ({ep.value}, from {_package(ep)}) is not a "
                         f"core.domains.Domain but {type(domain).__name__}")
    if domain.name != name:
        raise ValueError(f"domain {name!r} ({ep.value}) calls itself {domain.name!r}: its "
                         "class attribute name must be the entry point's name")
    return domain


def session_domain(name: str, config: LearnerConfig) -> Domain:
    """The domain ``name`` as a session of ``config`` sees it: with its query length
    (``config.segment_length``, :meth:`core.model.LearnerConfig.domain_view`), what the
    learner, the automated expert, the checks, the replays and the cost estimates of the
    session read K from: the domain itself (:func:`get_domain`) at its own K, else one view
    per process and length (whose reward basis scale, measured again, is measured once)."""
    if not config.segment_length:
        return get_domain(name)
    return _view(name, config.segment_length)


@functools.cache
def _view(name: str, k: int) -> Domain:
    return get_domain(name).with_segment_length(k)


def plugin_errors() -> dict[str, str]:
    """For every plugin that cannot be used, what is wrong with it (a built-in name taken
    by a plugin included: the built-in domain is kept)."""
    errors = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in builtin.BUILTIN_DOMAINS:
            errors[ep.name] = (f"domain {ep.name!r} ({ep.value}, from {_package(ep)}) is "
                               "ignored: a built-in domain has that name")
    for name in _plugins():
        try:
            get_domain(name)
        except ValueError as exc:
            errors[name] = str(exc)
    return errors
