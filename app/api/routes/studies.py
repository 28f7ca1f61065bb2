"""Studies: the researcher's API (admin token), the join link, and the participant's API.

- ``/api/v1/studies`` (admin token): create, list, read, pause/resume/close (``PATCH``), the
  dashboard's results, ``answers.csv`` and the full JSON export.
- ``GET /studies/{id}/join[?pid=…]``: enrols a new participant (or resumes the one with that
  external id, from the browser that joined with it: its cookie, or the panel's session id) and
  redirects (303) to their page, ``/participate/{participant id}#token=…``. Otherwise a short
  HTML page saying why: 409 for a study that takes nobody new or an external id that started
  in another browser, 429 (``Retry-After``) beyond the join limits or the study's cap of active
  participants, 503 (``Retry-After``) when the enrolment could not be stored (nothing was), 404
  for an unknown study.
- ``/api/v1/participants/{id}`` (the participant's token, from the fragment): their stage, the
  consent and instructions, the current step and its answer, the replays of their trials.

Routes are thin: :class:`app.studies.service.Studies` and
:class:`app.studies.participants.Participants` (built in the app's lifespan) do the work; their
``NotFound``/``Conflict`` become 404/409 (:mod:`app.api.errors`).
"""

from __future__ import annotations

import logging
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, status
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.exc import SQLAlchemyError

from app.api.deps import MAX_WAIT_S, STATIC_DIR, Admin, DbDep, ReplaysDep, viser_response
from app.api.edge import notice_page as _notice
from app.api.ratelimit import TOO_MANY, JoinLimits, active_counter
from app.replay.links import TRIAL_REPLAY
from app.sessions.errors import Conflict, NotFound
from app.sessions.schemas import BranchesPublic, Preparing
from app.studies.erasure import delete_participant
from app.studies.outcomes import MTURK_PREVIEW
from app.studies.participants import Participants
from app.studies.plan import PANEL_ID_PARAMS
from app.studies.questions import QuestionnaireAnswers
from app.studies.results import answers_csv, export, questionnaire_csv, results
from app.studies.schemas import (
    ConsentCreate,
    ParticipantPublic,
    ParticipantUpdate,
    StepAnswer,
    StepAnswered,
    StepPublic,
    StudyCreate,
    StudyPublic,
    StudyResults,
    StudyUpdate,
)
from app.studies.service import Busy, NotRecognised, Studies
from db.models import ParticipantRow

__all__ = ["api_router", "participant_router", "pages_router", "RESUME_COOKIE"]

log = logging.getLogger(__name__)

#: the cookie of the browser that joined a study with an external id: a random resume secret
#: (its sha256 is stored with the participant), sent back to that study's join link only
RESUME_COOKIE = "tpq_resume"
RESUME_COOKIE_MAX_AGE_S = 90 * 24 * 3600
#: Retry-After of a join that could not be stored (a full disk, a database restart)
STORAGE_RETRY_S = 30


def get_studies(request: Request) -> Studies:
    return request.app.state.studies


StudiesDep = Annotated[Studies, Depends(get_studies)]


def get_participants(request: Request) -> Participants:
    return request.app.state.participants


ParticipantsDep = Annotated[Participants, Depends(get_participants)]
StudyId = Annotated[str, Path(max_length=64, description="the id returned by POST /studies")]
ParticipantId = Annotated[str, Path(max_length=64, description="the participant's id")]
_bearer = HTTPBearer(auto_error=False, description="the participant's token (#token= of their page)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]

# ---- the researcher ------------------------------------------------------------------------
api_router = APIRouter(prefix="/studies", tags=["studies"], dependencies=[Admin])


@api_router.post("", status_code=status.HTTP_201_CREATED)
def create_study(body: StudyCreate, db: DbDep, studies: StudiesDep) -> StudyPublic:
    """A new study, open at once; its participants join at ``join_url``."""
    return studies.create(db, body)


@api_router.get("")
def list_studies(db: DbDep, studies: StudiesDep) -> list[StudyPublic]:
    """Every study, newest first."""
    return studies.list(db)


@api_router.get("/{study_id}")
def read_study(study_id: StudyId, db: DbDep, studies: StudiesDep) -> StudyPublic:
    """The study with its per-condition enrolment (``enrolled``, ``completed``, ``target``)."""
    return studies.read(db, study_id)


@api_router.patch("/{study_id}")
def update_study(study_id: StudyId, body: StudyUpdate, db: DbDep, studies: StudiesDep) -> StudyPublic:
    """Pause (no new participants for now), resume, or close (no new participants ever); set
    the check pass rate below which participants are left out of the analysis."""
    return studies.update(db, study_id, body)


@api_router.patch("/{study_id}/participants/{participant_id}")
def update_participant(study_id: StudyId, participant_id: ParticipantId, body: ParticipantUpdate,
                       db: DbDep, studies: StudiesDep) -> StudyPublic:
    """Mark a participant ``returned`` (they gave their place back on the panel): their session
    stops and their place goes to a replacement; 409 for one who completed, declined or was
    screened out. The answer is the study with its counts."""
    return studies.mark_returned(db, study_id, participant_id)


@api_router.delete("/{study_id}/participants/{participant_id}",
                   status_code=status.HTTP_204_NO_CONTENT)
def delete_participant_data(
    study_id: StudyId, participant_id: ParticipantId, db: DbDep, studies: StudiesDep,
    requested_by: Annotated[str, Query(max_length=200, description="at whose word (logged)")] = "",
) -> Response:
    """Delete the participant's data at their request (their answers, trials and learning
    session); the study's deletion log keeps which participant, when and ``requested_by``."""
    delete_participant(studies, db, study_id, participant_id, requested_by)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@api_router.get("/{study_id}/results")
def study_results(study_id: StudyId, db: DbDep, studies: StudiesDep) -> StudyResults:
    """Every participant (stage, answers, median response time, check pass rate, curve) and
    each condition's mean ± s.e. of the learned policy's estimated return against answers."""
    return results(studies, db, study_id)


@api_router.get("/{study_id}/answers.csv", response_class=Response,
                responses={200: {"content": {"text/csv": {}}}})
def study_answers_csv(study_id: StudyId, db: DbDep, studies: StudiesDep) -> Response:
    """One row per answer (``app.studies.results.CSV_COLUMNS``)."""
    return _csv_file(answers_csv(studies, db, study_id), f"study-{study_id}-answers.csv")


@api_router.get("/{study_id}/questionnaire.csv", response_class=Response,
                responses={200: {"content": {"text/csv": {}}}})
def study_questionnaire_csv(study_id: StudyId, db: DbDep, studies: StudiesDep) -> Response:
    """One row per questionnaire answer (``app.studies.results.QUESTIONNAIRE_COLUMNS``)."""
    return _csv_file(questionnaire_csv(studies, db, study_id),
                     f"study-{study_id}-questionnaire.csv")


def _csv_file(text: str, name: str) -> Response:
    return Response(text, media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="{name}"'})


@api_router.get("/{study_id}/export")
def study_export(study_id: StudyId, db: DbDep, studies: StudiesDep) -> JSONResponse:
    """The whole study: settings, participants, their trials and their sessions' exports."""
    return JSONResponse(export(studies, db, study_id), headers={
        "Content-Disposition": f'attachment; filename="study-{study_id}.json"'})


# ---- the participant -----------------------------------------------------------------------
def authenticated_participant(participant_id: ParticipantId, participants: ParticipantsDep,
                              credentials: Credentials) -> ParticipantRow:
    """The participant whose token this is: 401 without one, 404 unknown, 403 another's."""
    if credentials is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            "missing bearer token: send 'Authorization: Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})
    try:
        return participants.authenticate(participant_id, credentials.credentials)
    except PermissionError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None


Participant = Annotated[ParticipantRow, Depends(authenticated_participant)]
participant_router = APIRouter(prefix="/participants", tags=["participants"])
_PREPARING: dict[int | str, dict[str, Any]] = {202: {"model": Preparing, "description": "being computed; poll again"}}


@participant_router.get("/{participant_id}")
def read_participant(p: Participant, db: DbDep,
                     participants: ParticipantsDep) -> ParticipantPublic:
    """Where the participant stands: ``consent``, ``instructions``, ``practice``,
    ``questions``, ``complete`` (with the completion code) or ``declined``."""
    return participants.participant(db, p)


@participant_router.post("/{participant_id}/consent")
def give_consent(p: Participant, body: ConsentCreate, db: DbDep,
                 participants: ParticipantsDep) -> ParticipantPublic:
    return participants.consent(db, p, body.agree)


@participant_router.post("/{participant_id}/questionnaire")
def answer_questionnaire(p: Participant, body: QuestionnaireAnswers, db: DbDep,
                         participants: ParticipantsDep) -> ParticipantPublic:
    """The answers to the questionnaire shown now (stage ``questionnaire``); 422 naming the
    question whose answer does not fit it; 409 when none is due."""
    return participants.questionnaire(db, p, body.answers)


@participant_router.post("/{participant_id}/begin", responses=TOO_MANY)
def begin_tasks(p: Participant, db: DbDep, participants: ParticipantsDep,
                request: Request) -> ParticipantPublic:
    """The instructions were read: the tasks begin (their learning session is made now);
    429 with ``Retry-After`` while the study or the server has its cap of active ones."""
    limits = request.app.state.creation_limits
    try:
        return participants.begin(db, p, admit=lambda: limits.check_active(
            active_counter(participants.service)))
    except Busy as exc:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(exc),
                            headers={"Retry-After": str(exc.retry_after_s)}) from None


@participant_router.get("/{participant_id}/step", response_model=StepPublic, responses=_PREPARING)
async def read_step(
    p: Participant, participants: ParticipantsDep, request: Request,
    wait: Annotated[float, Query(ge=0, le=MAX_WAIT_S, description="seconds to wait for the "
                                 "step's pair if it is still being prepared")] = 0,
) -> StepPublic | JSONResponse:
    """The pair to answer now; 202 while it is prepared; 409 outside the tasks."""
    view = await participants.wait_step(p, wait, request.is_disconnected)
    if view is None:
        return JSONResponse(Preparing(detail="the next pair is being prepared").model_dump(),
                            status_code=status.HTTP_202_ACCEPTED)
    return view


@participant_router.get("/{participant_id}/branches")
async def read_branches(
    p: Participant, participants: ParticipantsDep, request: Request,
    step: Annotated[int, Query(ge=0, le=100_000, description="the step being answered")],
    wait: Annotated[float, Query(ge=0, le=MAX_WAIT_S)] = 0,
) -> BranchesPublic:
    """The next pair prepared for each answer "A" and "B" to step ``step``, where it depends
    on the answer (a question followed by a question); all ``null`` where it does not (the
    step's ``next_replay_url`` names it) or while it is not prepared."""
    return await participants.branches(p, step, wait, request.is_disconnected)


@participant_router.post("/{participant_id}/answer")
def answer_step(p: Participant, body: StepAnswer, db: DbDep,
                participants: ParticipantsDep) -> StepAnswered:
    """Store the answer to step ``step`` (the current one); the same answer again: 200."""
    return participants.answer(db, p, body.step, body.choice, body.response_ms, body.viewing())


@participant_router.get(TRIAL_REPLAY.removeprefix("/api/v1/participants"), tags=["replays"],
                        response_class=Response,
                        responses={200: {"content": {"application/octet-stream": {}}}})
def trial_replay(
    participant_id: ParticipantId, number: Annotated[int, Path(ge=0, le=10_000)],
    request: Request, db: DbDep, replays: ReplaysDep,
    exp: Annotated[int, Query(ge=0, le=2**62)], sig: Annotated[str, Query(max_length=128)],
    kid: Annotated[str | None, Query(max_length=64)] = None,
) -> Response:
    """Both runs of the participant's trial ``number``, opened by its signed link only."""
    try:
        return viser_response(replays.trial(db, participant_id, number, request.url.path, exp,
                                            kid, sig))
    except PermissionError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None


# ---- pages ---------------------------------------------------------------------------------
pages_router = APIRouter(include_in_schema=False)


def _busy(title: str, text: str, retry_after_s: int | str, code: int = 429) -> HTMLResponse:
    page = _notice(title, text, code)
    page.headers["Retry-After"] = str(retry_after_s)
    return page


@pages_router.get("/studies/{study_id}/join")
def join_study(study_id: StudyId, request: Request, studies: StudiesDep) -> Response:
    """Enrol (or resume) and go to the participant's page; the panel's other parameters are
    stored with the participant. A new participant with an external id gets the resume
    cookie (HttpOnly, SameSite=Lax, this join link's path only)."""
    join_limits: JoinLimits = request.app.state.join_limits
    try:
        join_limits.check_address(request.client.host if request.client is not None
                                  else "unknown")
    except HTTPException as exc:
        return _busy("Too many visits", f"{exc.detail}.", (exc.headers or {})["Retry-After"])
    params = dict(request.query_params)
    if params.get("assignmentId") == MTURK_PREVIEW:  # MTurk's preview: the task, nobody enrolled
        try:
            name, instructions = studies.preview(study_id)
        except NotFound:
            return _notice("No such study", "This link does not lead to a study on this server.", 404)
        return _notice(name, "This is a preview of the task. Accept it to begin.", 200,
                       instructions)
    external = next((params[k].strip() for k in PANEL_ID_PARAMS if params.get(k, "").strip()),
                    None)
    if external is not None and len(external) > 128:
        return _notice("This link is not valid", "The participant id in it is too long.", 422)
    panel = {k: v[:256] for k, v in list(params.items())[:20] if k not in PANEL_ID_PARAMS}
    limits = request.app.state.creation_limits

    def admit() -> None:
        join_limits.check_study(study_id)
        limits.check_active(active_counter(studies.service))

    try:
        joined = studies.join(study_id, external, panel, request.cookies.get(RESUME_COOKIE),
                              admit=admit)
    except HTTPException as exc:  # the join limits, the server's cap of active sessions
        return _busy("The study is busy", f"{exc.detail}. Please try again in a minute.",
                     (exc.headers or {}).get("Retry-After", "60"), exc.status_code)
    except Busy as exc:
        return _busy("The study is busy", str(exc), exc.retry_after_s)
    except NotFound:
        return _notice("No such study", "This link does not lead to a study on this server.", 404)
    except NotRecognised:
        return _notice("This id has already started the study",
                       "This participant id has already started the study in another browser. "
                       "Return to the browser you started in, or contact the researcher.", 409)
    except Conflict as exc:
        return _notice("This study takes no new participants", str(exc), 409)
    except SQLAlchemyError:  # nothing was stored (one transaction); the log has the cause
        log.exception("a join of study %r could not be stored", study_id)
        return _busy("The study cannot take you just now",
                     "Your visit could not be stored (nothing was). Please try again in a "
                     "minute.", STORAGE_RETRY_S, status.HTTP_503_SERVICE_UNAVAILABLE)
    response = RedirectResponse(f"/participate/{joined.participant_id}#token={quote(joined.token)}",
                                status_code=status.HTTP_303_SEE_OTHER,
                                headers={"Cache-Control": "no-store"})
    if joined.resume_secret is not None:
        response.set_cookie(RESUME_COOKIE, joined.resume_secret, max_age=RESUME_COOKIE_MAX_AGE_S,
                            path=f"/studies/{study_id}/join", httponly=True, samesite="lax",
                            secure=request.url.scheme == "https")
    return response


@pages_router.get("/participate/{participant_id}")
def participant_page(participant_id: ParticipantId) -> FileResponse:
    return FileResponse(STATIC_DIR / "study.html")


@pages_router.get("/admin")
def admin_page() -> FileResponse:
    return FileResponse(STATIC_DIR / "admin.html")
