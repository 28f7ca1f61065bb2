"""Studies: one link, participants assigned to conditions, practice pairs, attention checks.

- :mod:`app.studies.service`: the researcher's studies (create, read, pause, close) and the
  joins (enrolment, resumption, expiry): :class:`~app.studies.service.Studies`;
- :mod:`app.studies.participants`: a participant's path through the steps (consent, begin,
  the current step, its answer): :class:`~app.studies.participants.Participants`;
- :mod:`app.studies.plan`: what a participant's steps and trials are, from the study's seed
  (pure functions of the rows);
- :mod:`app.studies.outcomes`: how a path ends and what the panel is told (the outcome's
  completion code, the link back, MTurk's submit form);
- :mod:`app.studies.framing`: which origins may frame a study's participant pages;
- :mod:`app.studies.erasure`: a participant's data deleted at their request, and the log of it;
- :mod:`app.studies.results`: what the participants gave, for the researcher;
- :mod:`app.studies.predictive`: the predictive learning curves, per participant and condition
  (of :mod:`app.sessions.predictive`);
- :mod:`app.studies.questions`, :mod:`app.studies.questionnaire`: the questionnaire's items
  and a participant's answers to them;
- :mod:`app.studies.viewing`: how each step was watched (sent with the answer);
- :mod:`app.studies.screening`: screening out by the attention checks;
- :mod:`app.studies.calibration`: the shared calibration pairs' agreement (Krippendorff's α);
- :mod:`app.studies.schemas`: the API's bodies.

A participant is a person's learning session (:class:`app.sessions.service.Service` runs it as any
other) wrapped in a study's sequence of *steps*::

    [questionnaire before] | practice pairs | calibration pairs |
    for n in 0..max_queries-1: [the checks due before query n], query n | [questionnaire after]

A join writes the participant's row alone (their condition, number and check places). Their
learning session (whose first query the learner then computes) is made when they begin the
tasks, under the study's cap of participants active at once, in one transaction with the
trials of their first two steps; every other practice pair and check is made when the
participant reaches the step before it (:meth:`Studies.prepare`), so a person who stops early
costs only what they saw. A participant who has not begun within ``join_expire_s`` of joining
is ``expired`` and gives their place in the condition back; so does one past the study's
``time_limit_s`` or ``inactivity_limit_s`` (``timed_out``, their learning session stopped), or
marked ``returned`` by the researcher.

Practice pairs and checks are :class:`~db.models.TrialRow` s, a table the learner never reads,
so they never reach the likelihood. A participant's page sees steps only: the pair, its replay,
"step k of N", never the condition, the selector or whether a pair is a check.

Randomness comes from the study's seed and the participant's enrolment number
(:func:`core.seeding.session_rng` with the study's purposes): the condition's tie-break, the
participant's session seed, where the checks go, and the practice and check pairs (each trial
from a stream of its own, so that it is the same whenever it is made).
"""
