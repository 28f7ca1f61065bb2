"""``GET /api/v1/domains``: every domain a session can use, built-in or a plugin's
(``app.domains``), with what a client needs to offer it: its sizes and names, where it comes
from, and what the page says of it (its title, description, replay note and what its return
adds up), all read from the domain itself. Plugins that cannot be used are listed apart, with
what is wrong with each. ``GET /api/v1/domains/{name}``: one domain (any usable name, a
Gymnasium environment's that is not listed included)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel

from app.domains import (
    check_domain,
    domain_names,
    domain_source,
    get_domain,
    is_plugin,
    plugin_errors,
)

router = APIRouter(tags=["domains"])


class DomainPublic(BaseModel):
    name: str
    #: ``built-in``, or the plugin's distribution and version
    origin: str
    #: the plugin's entry point (``module:object``); None for a built-in domain
    entry_point: str | None
    state_names: list[str]
    action_names: list[str]
    n_features: int
    #: steps of a query's runs (the domain's own; a session's ``segment_length`` may choose
    #: another within ``K_range``) and of an evaluation episode
    K: int
    T: int
    #: the query lengths ``[low, high]`` a session may choose (both included)
    K_range: list[int]
    #: seconds per step (a replay plays one frame per step in real time)
    dt: float
    #: what the page calls it: the domain's ``title``, else its name
    title: str
    #: the domain's ``description`` if it has one, else its class's docstring's first line
    description: str
    #: what to look for in a replay of its runs (the domain's ``replay_note``; may be empty)
    replay_note: str = ""
    #: what the return of its reward adds up, in words (``return_note``; may be empty)
    return_note: str = ""
    #: the domain whose task this one simulates another way (``variant_of``), else None
    variant_of: str | None = None
    #: how both runs of a query get the same start: ``"state"`` (the environment's own state
    #: setter) or ``"seed"`` (reset from the same seed) for a Gymnasium domain, else None
    start_mode: str | None = None
    #: whether it has a target policy (the automated expert, the normalised score and attention
    #: checks need one; a person teaching it does not)
    has_target: bool = True


class DomainsPublic(BaseModel):
    domains: list[DomainPublic]
    #: plugin (or Gymnasium domain) name -> why it cannot be used
    unusable: dict[str, str]


def domain_public(name: str) -> DomainPublic:
    d, src = get_domain(name), domain_source(name)
    doc = (type(d).__doc__ or "").strip().splitlines()
    if doc and doc[0].startswith(type(d).__name__ + "("):  # a dataclass's generated signature
        doc = []
    return DomainPublic(name=name, origin=src.origin, entry_point=src.entry_point,
                        state_names=list(d.state_names), action_names=list(d.action_names),
                        n_features=d.n_features, K=d.K, T=d.T, K_range=list(d.K_range),
                        dt=float(d.dt),
                        title=getattr(d, "title", "") or name,
                        description=getattr(d, "description", "") or (doc[0] if doc else ""),
                        replay_note=getattr(d, "replay_note", ""),
                        return_note=getattr(d, "return_note", ""),
                        variant_of=getattr(d, "variant_of", None),
                        start_mode=getattr(d, "start_mode", None),
                        has_target=d.has_target)


@router.get("/domains")
def list_domains() -> DomainsPublic:
    errors = plugin_errors()
    listed = []
    for n in domain_names():
        if is_plugin(n) and n in errors:
            continue
        try:
            listed.append(domain_public(n))
        except ValueError as exc:  # a Gymnasium domain whose target file is broken
            errors[n] = str(exc)
    return DomainsPublic(domains=listed, unusable=errors)


@router.get("/domains/{name:path}", responses={404: {"description": "no usable domain of "
                                                             "that name, and why"}})
def get_one_domain(name: str) -> DomainPublic:
    try:
        check_domain(name)
        return domain_public(name)
    except ValueError as exc:
        raise HTTPException(404, str(exc)) from None
