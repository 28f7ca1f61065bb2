"""Every domain tpq offers: the built-in ones (:mod:`core.domains`) and those that installed
packages register under the entry-point group :data:`ENTRY_POINT_GROUP`.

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
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points

from core import domains as builtin
from core.domains import Domain

__all__ = ["ENTRY_POINT_GROUP", "DomainSource", "domain_names", "get_domain", "domain_source",
           "plugin_errors", "is_plugin"]

ENTRY_POINT_GROUP = "tpq.domains"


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
        if ep.name not in builtin.DOMAIN_NAMES and ep.name not in found:
            found[ep.name] = ep
    return found


def _package(ep: EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return f"{dist.name} {dist.version}" if dist is not None else "an unknown package"


def domain_names() -> tuple[str, ...]:
    """The built-in domains' names, then the plugins' in name order."""
    return builtin.DOMAIN_NAMES + tuple(sorted(_plugins()))


def is_plugin(name: str) -> bool:
    return name in _plugins()


def domain_source(name: str) -> DomainSource:
    if name in builtin.DOMAIN_NAMES:
        return DomainSource(name, "built-in")
    ep = _plugins().get(name)
    if ep is None:
        raise ValueError(f"unknown domain {name!r}; known domains: {', '.join(domain_names())}")
    return DomainSource(name, _package(ep), ep.value)


@functools.cache
def _load(name: str) -> type[Domain] | object:
    ep = _plugins()[name]
    try:
        return ep.load()
    except Exception as exc:
        raise ValueError(f"domain {name!r} ({ep.value}, from {_package(ep)}) failed to load: "
                         f"{type(exc).__name__}: {exc}") from exc


def get_domain(name: str) -> Domain:
    """A fresh instance of the domain called ``name``, built-in or plugin; ``ValueError``
    naming the known ones, or the plugin and what is wrong with it."""
    if name in builtin.DOMAIN_NAMES or name not in _plugins():
        return builtin.get_domain(name)
    factory = _load(name)
    ep = _plugins()[name]
    try:
        domain = factory()  # type: ignore[operator]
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


def plugin_errors() -> dict[str, str]:
    """For every plugin that cannot be used, what is wrong with it (a built-in name taken
    by a plugin included: the built-in domain is kept)."""
    errors = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in builtin.DOMAIN_NAMES:
            errors[ep.name] = (f"domain {ep.name!r} ({ep.value}, from {_package(ep)}) is "
                               "ignored: a built-in domain has that name")
    for name in _plugins():
        try:
            get_domain(name)
        except ValueError as exc:
            errors[name] = str(exc)
    return errors
