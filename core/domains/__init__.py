"""The built-in domains: the registry :data:`BUILTIN_DOMAINS` and :func:`builtin_domain`.

Every domain tpq offers, built-in, a plugin's or a Gymnasium environment, is resolved by
:func:`app.domains.get_domain` (which reads this registry for the built-in ones); core itself
needs only this registry and the :class:`Domain` interface.

A new built-in domain is one module of ``core/domains/`` that declares everything tpq uses or
shows of it on its class, as a plugin does (``docs/domains.md``, "Adding your own task"): the
dynamics, its ``title``, ``description``, ``replay_note`` and ``return_note``, and its
``replay_drawing``; and its line in :data:`BUILTIN_DOMAINS`. The registry, ``tpq domains``, the
REST API, the page and the replays then read them from the domain.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module

from core.domains.base import Domain

__all__ = ["Domain", "BUILTIN_DOMAINS", "PAPER_DOMAINS", "builtin_domain"]

#: name -> ``"module:Class"`` of every built-in domain, in the order they are listed (imported
#: lazily, so that pymunk loads only when asked for)
BUILTIN_DOMAINS: dict[str, str] = {
    "mountain_car": "core.domains.mountain_car:MountainCar",
    "cart_pole": "core.domains.cart_pole:CartPole",
    "acrobot": "core.domains.acrobot:Acrobot",
    "bicycle": "core.domains.bicycle:Bicycle",
    "cart_pole_pymunk": "core.domains.cart_pole_pymunk:PymunkCartPole",
    "acrobot_pymunk": "core.domains.acrobot_pymunk:PymunkAcrobot",
}

#: the four domains of the paper's Figure 1 (closed-form simulators)
PAPER_DOMAINS: tuple[str, ...] = ("mountain_car", "cart_pole", "acrobot", "bicycle")


def builtin_domain(name: str) -> Domain:
    """A fresh instance of the built-in domain ``name``, else ``ValueError`` naming the
    built-in ones (any domain at all: :func:`app.domains.get_domain`)."""
    try:
        module, cls = BUILTIN_DOMAINS[name].split(":")
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown domain {name!r}; built-in domains: {', '.join(BUILTIN_DOMAINS)}"
        ) from None
    factory: Callable[[], Domain] = getattr(import_module(module), cls)
    return factory()
