"""The benchmark domains, selectable by name.

``get_domain("cart_pole")`` returns a fresh instance; ``DOMAIN_NAMES`` lists every name,
the pymunk-built variants (``"cart_pole_pymunk"``, ``"acrobot_pymunk"``) included.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module

from core.domains.base import Domain

__all__ = ["Domain", "DOMAIN_NAMES", "PAPER_DOMAINS", "get_domain"]

# name -> (module, class); imported lazily so that pymunk loads only when asked for
_REGISTRY: dict[str, tuple[str, str]] = {
    "mountain_car": ("core.domains.mountain_car", "MountainCar"),
    "cart_pole": ("core.domains.cart_pole", "CartPole"),
    "acrobot": ("core.domains.acrobot", "Acrobot"),
    "bicycle": ("core.domains.bicycle", "Bicycle"),
    "cart_pole_pymunk": ("core.domains.cart_pole_pymunk", "PymunkCartPole"),
    "acrobot_pymunk": ("core.domains.acrobot_pymunk", "PymunkAcrobot"),
}

DOMAIN_NAMES: tuple[str, ...] = tuple(_REGISTRY)
#: the four domains of the paper's Figure 1 (closed-form simulators)
PAPER_DOMAINS: tuple[str, ...] = ("mountain_car", "cart_pole", "acrobot", "bicycle")


def get_domain(name: str) -> Domain:
    """Return the domain called ``name`` or raise ``ValueError`` naming the known ones."""
    try:
        module, cls = _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown domain {name!r}; known domains: {', '.join(DOMAIN_NAMES)}"
        ) from None
    factory: Callable[[], Domain] = getattr(import_module(module), cls)
    return factory()
