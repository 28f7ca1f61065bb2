"""The words a session is made of, defined once: the answers a person can give, a session's
statuses and who answers it. ``app/sessions/schemas.py`` (the API), ``db/models.py`` (the table
constraints) and ``core/likelihood.py`` (what each answer means) all take them from here."""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["Choice", "CHOICES", "SessionStatus", "SESSION_STATUSES", "ExpertKind", "EXPERT_KINDS",
           "StudyStatus", "STUDY_STATUSES", "ParticipantStage", "PARTICIPANT_STAGES",
           "TrialKind", "TRIAL_KINDS"]

#: A better, B better, can't tell (y = ½), skip (no data)
Choice = Literal["A", "B", "equal", "skip"]
CHOICES: tuple[str, ...] = get_args(Choice)
#: active: queries are being asked (or prepared); finished: max_queries answered;
#: failed: the learner's own computation raised twice, ``error`` says why; stopped: ended
#: before max_queries because its person left (a study's participant timed out or returned)
SessionStatus = Literal["active", "finished", "failed", "stopped"]
SESSION_STATUSES: tuple[str, ...] = get_args(SessionStatus)
#: a person (the page, the REST API) or the automated expert of ``core.expert``
ExpertKind = Literal["human", "automated"]
EXPERT_KINDS: tuple[str, ...] = get_args(ExpertKind)
#: open: takes new participants; paused: takes none for now; closed: takes none ever again.
#: Participants already enrolled go on to the end in all three.
StudyStatus = Literal["open", "paused", "closed"]
STUDY_STATUSES: tuple[str, ...] = get_args(StudyStatus)
#: where a study's participant stands: consent, instructions, then the tasks (practice pairs,
#: then the questions), then complete; declined: said no to the consent; expired: did not begin
#: the tasks in time (``TPQ_JOIN_EXPIRE_S``); timed_out: past the study's time limit or
#: inactivity limit; returned: marked by the researcher as having given the place back on the
#: panel; screened_out: their attention-check pass rate fell below the study's
#: ``min_check_pass`` (``screen_out``). The last five hold no place in a condition.
ParticipantStage = Literal["consent", "instructions", "tasks", "complete", "declined", "expired",
                           "timed_out", "returned", "screened_out"]
PARTICIPANT_STAGES: tuple[str, ...] = get_args(ParticipantStage)
#: the pairs a participant answers outside the learning (``core.checks``)
#: (instructed: a pair shown with an instruction of the answer to give, "Can't tell";
#: calibration: one of a study's shared pairs, the same for every participant)
TrialKind = Literal["practice", "target_vs_uniform", "identical", "instructed", "calibration"]
TRIAL_KINDS: tuple[str, ...] = get_args(TrialKind)
