"""How a participant's path ends, and what the panel is told: the outcome of each final stage,
its completion code (the study's code for that outcome, else the participant's own random
code), the link back to the panel, and MTurk's submit form.

Pure functions of the study's and the participant's rows.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal, get_args
from urllib.parse import quote, urlsplit

from db.models import ParticipantRow, StudyRow
from db.studies import PLACELESS

__all__ = ["Outcome", "OUTCOMES", "ENDED", "PLACELESS", "outcome", "completion_code",
           "completion_link", "CompletionForm", "completion_form", "MTURK_SUBMIT_PATH", "MTURK_PREVIEW",
           "origin_of"]

_HOST = re.compile(r"^(?:[a-z0-9](?:[a-z0-9-]*[a-z0-9])?(?:\.[a-z0-9](?:[a-z0-9-]*[a-z0-9])?)*"
                   r"|\[[0-9a-f:.]+\])$")

#: the ways a path ends that a panel distinguishes, each with a code of its own
Outcome = Literal["completed", "declined", "screened_out", "timed_out"]
OUTCOMES: tuple[str, ...] = get_args(Outcome)

#: stage -> its outcome; ``expired`` (did not begin in time) is a time-out to the panel;
#: ``returned`` has none (the person gave the place back on the panel: there is nothing to send)
_OUTCOME_OF_STAGE: dict[str, Outcome] = {
    "complete": "completed", "declined": "declined", "screened_out": "screened_out",
    "timed_out": "timed_out", "expired": "timed_out",
}
#: the stages where a participant's path has ended
ENDED = ("complete", "declined", "expired", "timed_out", "returned", "screened_out")
#: MTurk's ``assignmentId`` while a worker previews a HIT (not accepted: nobody to enrol)
MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
#: where MTurk's ExternalQuestion posts the result, under its ``turkSubmitTo``
MTURK_SUBMIT_PATH = "/mturk/externalSubmit"


def outcome(stage: str) -> Outcome | None:
    """The outcome of a final ``stage``; ``None`` while the path goes on, and for ``returned``."""
    return _OUTCOME_OF_STAGE.get(stage)


def completion_code(study: StudyRow, p: ParticipantRow, stage: str) -> str | None:
    """The code the participant is given at ``stage``: the study's code for its outcome, or
    their own random code where the study names none; ``None`` while the path goes on."""
    ended = outcome(stage)
    if ended is None:
        return None
    code = (study.completion_codes or {}).get(ended)
    return str(code) if code else p.completion_code


def completion_link(study: StudyRow, code: str | None) -> str | None:
    """The study's ``completion_url`` with ``{code}`` replaced (URL-quoted); ``None`` without
    either."""
    if code is None or not study.completion_url:
        return None
    return study.completion_url.replace("{code}", quote(code, safe=""))


def origin_of(url: str) -> str | None:
    """``scheme://host[:port]`` of an http(s) URL, lower-cased; ``None`` for anything else."""
    try:
        parts = urlsplit(url.strip())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme.lower() not in ("http", "https") or not parts.hostname:
        return None
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    if not _HOST.match(host):  # nothing a header or a policy could read as more
        return None
    return f"{parts.scheme.lower()}://{host}" + (f":{port}" if port is not None else "")


@dataclass(frozen=True)
class CompletionForm:
    """A form the page submits at the end (MTurk's ExternalQuestion): ``POST`` to ``action``."""

    action: str
    fields: dict[str, str]


def completion_form(study: StudyRow, p: ParticipantRow, code: str | None) -> CompletionForm | None:
    """MTurk's submit form for a participant who came with an accepted assignment
    (``assignmentId`` and ``turkSubmitTo`` among their panel parameters), once their path has
    ended with a code; only to one of the study's ``frame_origins`` (the page's
    ``form-action`` allows no other)."""
    panel = p.panel or {}
    assignment, submit_to = panel.get("assignmentId"), panel.get("turkSubmitTo")
    if (code is None or not isinstance(assignment, str) or not isinstance(submit_to, str)
            or assignment in ("", MTURK_PREVIEW)):
        return None
    origin = origin_of(submit_to)
    if origin is None or origin not in (study.frame_origins or []):
        return None
    return CompletionForm(action=origin + MTURK_SUBMIT_PATH,
                          fields={"assignmentId": assignment, "code": code})
