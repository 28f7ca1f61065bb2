"""``GET /api/v1/selectors``: every query selector a session or a study's condition can use,
read from the registry :data:`core.selector_registry.SELECTORS`: its name, what the page calls
it and says it does, and the learner settings it reads with their ranges."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from app.sessions.schemas import SessionCreate
from core.model import SETTING_RANGES
from core.selector_registry import SELECTORS, SelectorEntry

router = APIRouter(tags=["domains"])

#: the conditions the dashboard's new-study form starts with: the baseline and the paper's
#: selector
STUDY_CONDITIONS = ("random", "ebc")


class SettingPublic(BaseModel):
    #: a field of the learner's settings (``settings`` of ``POST /api/v1/sessions``)
    name: str
    minimum: float
    maximum: float
    description: str


class SelectorPublic(BaseModel):
    name: str
    title: str
    description: str
    #: the learner settings it reads (its own, then those it shares with another selector)
    settings: list[SettingPublic]


class SelectorsPublic(BaseModel):
    selectors: list[SelectorPublic]
    #: the selector of a session whose body names none
    default: str
    #: the selectors of the conditions the dashboard's new-study form suggests
    study_default: list[str]


def selector_public(entry: SelectorEntry) -> SelectorPublic:
    settings = [SettingPublic(name=n, minimum=SETTING_RANGES[n][0], maximum=SETTING_RANGES[n][1],
                              description=SETTING_RANGES[n][2]) for n in entry.reads]
    return SelectorPublic(name=entry.name, title=entry.title, description=entry.description,
                          settings=settings)


@router.get("/selectors")
def list_selectors() -> SelectorsPublic:
    default = SessionCreate.model_fields["selector"].default
    return SelectorsPublic(selectors=[selector_public(e) for e in SELECTORS.values()],
                           default=default,
                           study_default=[s for s in STUDY_CONDITIONS if s in SELECTORS])
