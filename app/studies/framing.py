"""Which origins may frame a page: a study's ``frame_origins`` for its participant pages, and
nobody (but the app itself) for anything else.

A study's participant pages are its join link (``/studies/{id}/join``: the redirect, MTurk's
preview, the notices), a participant's page (``/participate/{participant}``), and the replay
player inside that page (``/viser-client/…?playbackPath=…`` of one of the participant's replays:
a browser checks ``frame-ancestors`` against every ancestor, so the player framed by a framed
page needs the panel's origin too). :class:`app.api.headers.SecurityHeaders` asks
:meth:`FrameOrigins.origins` for every such path and adds what it answers to the page's
``frame-ancestors`` and ``form-action`` (and leaves out ``X-Frame-Options``).

A study's origins are fixed when it is created, and a participant's study and session never
change once set, so what is read is kept (bounded) and the database is read once per study,
participant or session.
"""

from __future__ import annotations

import logging
import re
from collections import OrderedDict
from urllib.parse import parse_qs

from sqlalchemy.exc import SQLAlchemyError

from app.sessions.service import Service
from db import studies as store

__all__ = ["FrameOrigins", "may_be_framed"]

log = logging.getLogger(__name__)

#: the ids tpq makes (uuid4 hex): anything else names nothing, and is not looked up (a path
#: with a NUL reaches this middleware before the edge's 422)
_ID = r"([0-9A-Za-z_-]{1,64})"
_JOIN = re.compile(rf"^/studies/{_ID}/join/?$")
_PAGE = re.compile(rf"^/participate/{_ID}/?$")
_PLAYER = "/viser-client"
_TRIAL = re.compile(rf"^/api/v1/participants/{_ID}/")
_SESSION = re.compile(rf"^/api/v1/sessions/{_ID}/")
#: entries kept of each kind (a study's origins, a participant's or session's study)
_KEEP = 20_000


def may_be_framed(path: str) -> bool:
    """Whether ``path`` may be a study's participant page (cheap: no database)."""
    return bool(_JOIN.match(path) or _PAGE.match(path) or path.startswith(_PLAYER))


class _Kept(OrderedDict[str, str | None]):
    def keep(self, key: str, value: str | None) -> str | None:
        self[key] = value
        if len(self) > _KEEP:
            self.popitem(last=False)
        return value


class FrameOrigins:
    """The framing origins of the pages of ``service``'s studies."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self._origins: dict[str, tuple[str, ...]] = {}
        self._study_of_participant = _Kept()
        self._study_of_session = _Kept()

    def origins(self, path: str, query: str = "") -> tuple[str, ...]:
        """The origins besides the app's own that may frame the page at ``path`` (with its
        query string ``query``) and receive its forms; ``()`` for every other page, and while
        the database cannot be read (the page then keeps the app's own headers, and its own
        route answers for the outage)."""
        try:
            return self._lookup(path, query)
        except SQLAlchemyError:
            log.warning("the framing origins of %r could not be read", path, exc_info=True)
            return ()

    def _lookup(self, path: str, query: str) -> tuple[str, ...]:
        study_id = self._study_of(path, query)
        if study_id is None:
            return ()
        if study_id not in self._origins:
            with self.service.transaction(read_only=True) as db:
                found = store.frame_origins(db, study_id)
                db.commit()
            if found is None:
                return ()  # no such study (not kept: ids are anyone's to send)
            if len(self._origins) > _KEEP:
                self._origins.clear()
            self._origins[study_id] = tuple(str(o) for o in found)
        return self._origins[study_id]

    def _study_of(self, path: str, query: str) -> str | None:
        if m := _JOIN.match(path):
            return m.group(1)
        if m := _PAGE.match(path):
            return self._participant_study(m.group(1))
        if path.startswith(_PLAYER):
            played = parse_qs(query).get("playbackPath", [""])[0]
            if m := _TRIAL.match(played):
                return self._participant_study(m.group(1))
            if m := _SESSION.match(played):
                return self._session_study(m.group(1))
        return None

    def _participant_study(self, participant_id: str) -> str | None:
        if participant_id in self._study_of_participant:
            return self._study_of_participant[participant_id]
        with self.service.transaction(read_only=True) as db:
            study = store.study_of_participant(db, participant_id)
            db.commit()
        return self._study_of_participant.keep(participant_id, study) if study else None

    def _session_study(self, session_id: str) -> str | None:
        if session_id in self._study_of_session:
            return self._study_of_session[session_id]
        with self.service.transaction(read_only=True) as db:
            study = store.study_of_session(db, session_id)
            db.commit()
        # a replay link names a session that exists: one of no study stays of none
        return self._study_of_session.keep(session_id, study)
