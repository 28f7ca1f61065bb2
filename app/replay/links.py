"""The paths of the replays and the signed links to them that the JSON bodies hand out.

A link opens exactly one of these paths for :data:`~app.replay.signing.LINK_SECONDS`, for one
holder (:mod:`app.replay.signing`): the viser client fetches its recording itself
(``?playbackPath=<url>``) and cannot send a bearer header, so the JSON the page already reads
with its header carries the links (``replay_url`` and ``next_replay_url`` of ``GET .../query``,
``replay_url`` of ``GET .../policy``, a participant's step).
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.replay.signing import LinkKeys
from db import studies as store
from db.models import SessionRow

__all__ = ["QUERY_REPLAY", "NEXT_REPLAY", "BRANCH_REPLAY", "POLICY_REPLAY", "TRIAL_REPLAY",
           "link_holder", "query_replay_url", "next_replay_url", "branch_replay_url",
           "policy_replay_url", "trial_replay_url"]

API = "/api/v1/sessions"
QUERY_REPLAY = API + "/{session_id}/queries/{query_id}/replay.viser"
NEXT_REPLAY = API + "/{session_id}/queries/{query_id}/next/replay.viser"
BRANCH_REPLAY = API + "/{session_id}/queries/{query_id}/branches/{choice}/replay.viser"
POLICY_REPLAY = API + "/{session_id}/policy/replay.viser"
#: a study participant's trial's replay (a link bound to the participant's token hash)
TRIAL_REPLAY = "/api/v1/participants/{participant_id}/trials/{number}/replay.viser"


def link_holder(db: Session, session: SessionRow) -> str:
    """The credential hash a link to ``session``'s replays is bound to: a study participant's
    (who opens it; nobody holds such a session's own token), else the session's."""
    return store.participant_token_hash(db, session.id) or session.token_hash


def query_replay_url(links: LinkKeys, session: SessionRow, query_id: int, holder: str) -> str:
    """A signed link for ``holder`` to the replay of query ``query_id``."""
    path = QUERY_REPLAY.format(session_id=session.id, query_id=query_id)
    return links.signed_url(path, holder)


def next_replay_url(links: LinkKeys, session: SessionRow, query_id: int, holder: str) -> str:
    """A signed link to the replay of the query that follows ``query_id``."""
    path = NEXT_REPLAY.format(session_id=session.id, query_id=query_id)
    return links.signed_url(path, holder)


def branch_replay_url(links: LinkKeys, session: SessionRow, query_id: int, choice: str,
                      holder: str) -> str:
    """A signed link to the replay of the query that answering ``choice`` to ``query_id`` gives."""
    path = BRANCH_REPLAY.format(session_id=session.id, query_id=query_id, choice=choice)
    return links.signed_url(path, holder)


def policy_replay_url(links: LinkKeys, session: SessionRow, n_answers: int, holder: str) -> str:
    """A signed link to the MAP policy's replay; ``n`` (unsigned) names the posterior, so the
    browser never serves an older policy's recording from its cache."""
    path = POLICY_REPLAY.format(session_id=session.id)
    return links.signed_url(path, holder, extra={"n": str(n_answers)})


def trial_replay_url(links: LinkKeys, participant_id: str, number: int, holder: str) -> str:
    """A signed link to a study participant's trial ``number`` for their token hash ``holder``."""
    path = TRIAL_REPLAY.format(participant_id=participant_id, number=number)
    return links.signed_url(path, holder)
