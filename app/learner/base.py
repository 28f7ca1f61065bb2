"""What the service asks of a learner, whichever backend carries it out."""

from __future__ import annotations

from typing import Literal, Protocol

from core.learner import Query

__all__ = ["Learner"]


class Learner(Protocol):
    """The learner of a service: :class:`app.learner.embedded.EmbeddedLearner` (in this
    process) or :class:`app.learner.jobs.JobLearner` (jobs of ``tpq worker`` processes). Both
    carry out :func:`app.learner.decide.next_actions` through one interpreter
    (:func:`app.learner.advance.advance`)."""

    @property
    def where(self) -> Literal["embedded", "workers"]:
        """Who computes: this process, or ``tpq worker`` processes."""
        ...

    def start(self, resume: bool = True) -> None:
        """Start; with ``resume``, continue every active session where it stood."""
        ...

    def stop(self, timeout: float | None = 60.0) -> None:
        """End the running work, drop the rest (they are recomputed on the next start);
        nothing that fails from here on marks a session failed."""
        ...

    def alive(self) -> int:
        """How many learners are alive: 1 or 0 for the learner thread of this process, the
        number of ``tpq worker`` processes with a recent heartbeat."""
        ...

    def schedule_advance(self, session_id: str, expert: str) -> None:
        """Move the session on from where the database says it stands (after an answer, a new
        session or a retry)."""
        ...

    def forget_errors(self, session_id: str) -> None:
        """Count the session's failed computations afresh (a retry)."""
        ...

    def branch_query(self, session_id: str, n: int, choice: str) -> Query | None:
        """Query n+1 as prepared for the answer ``choice`` to query n, once that speculation
        has finished; ``None`` before, or for the last query. Call it from a thread."""
        ...

    def speculated(self, session_id: str) -> set[tuple[int, str]]:
        """The (n answers, last choice) steps of a session prepared ahead of the answer."""
        ...

    def reference_returns(self, domain: str) -> dict[str, float] | None:
        """Mean returns of the domain's target and of uniform random (the plot's scale), or
        ``None`` while not known (or for a domain without a target)."""
        ...
