"""Argument types shared by the sub-commands: argparse names the option, these name the value."""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from app.sessions.schemas import SessionCreate

__all__ = ["domain_name", "positive_int", "non_negative_int", "run_range", "learner_setting", "session_body", "CommandFailed",
           "database_errors"]


def domain_name(text: str) -> str:
    """A domain's name: built-in, plugin or ``gymnasium:<env id>``."""
    from app.domains import check_domain

    try:
        return check_domain(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class CommandFailed(RuntimeError):
    """A command's work failed for a reason it can name (a run that failed on its worker, a
    database that cannot be reached): ``tpq`` reports it in one line, exit status 1."""


@contextlib.contextmanager
def database_errors(url: str) -> Iterator[None]:
    """Turn a database that cannot be reached (SQLAlchemy's or procrastinate's connection
    errors) into a :class:`CommandFailed` naming the URL without its password (procrastinate
    comes with the ``[postgres]`` extra: without it, SQLAlchemy's alone)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import OperationalError

    errors: tuple[type[Exception], ...] = (OperationalError,)
    try:
        from procrastinate.exceptions import ConnectorException
    except ImportError:
        pass
    else:
        errors += (ConnectorException,)
    try:
        yield
    except errors as exc:
        cause = exc.__cause__ or exc.__context__ or exc
        shown = make_url(url).render_as_string(hide_password=True)
        first = str(getattr(exc, "orig", None) or cause).strip().splitlines()
        raise CommandFailed(f"cannot use the database {shown}: "
                            f"{first[0] if first else type(cause).__name__}") from None


def _integer(text: str, minimum: int) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if n < minimum:
        raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {n}")
    return n


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: episodes, queries, runs, jobs, repeats)."""
    return _integer(text, 1)


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds)."""
    return _integer(text, 0)


def run_range(text: str) -> list[int]:
    """Run indices ``R`` or ``LO-HI`` (inclusive, LO <= HI), e.g. ``0-19`` -> [0, …, 19]."""
    lo, dash, hi = text.partition("-")
    first, last = _integer(lo, 0), _integer(hi, 0) if dash else None
    if last is None:
        return [first]
    if last < first:
        raise argparse.ArgumentTypeError(f"run range {text!r} ends before it starts")
    return list(range(first, last + 1))


def expert_noise(text: str) -> str:
    """An automated expert's answer noise, ``NAME`` or ``NAME:VALUE`` (:func:`core.expert.parse_noise`)."""
    from core.expert import parse_noise

    try:
        parse_noise(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def expert_noises(text: str) -> tuple[str, ...]:
    """A comma-separated list of :func:`expert_noise` presets, each once."""
    names = tuple(expert_noise(t.strip()) for t in text.split(","))
    if len(set(names)) < len(names):
        raise argparse.ArgumentTypeError(f"an expert noise is listed twice in {text!r}")
    return names


def learner_setting(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` with a JSON number or true/false as VALUE (a ``LearnerConfig`` override;
    the name and the value's type are checked against ``LearnerConfig`` later, per domain)."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        raise argparse.ArgumentTypeError(f"value of {name!r} is not a number or true/false: {value!r}") from None


def session_body(**fields: Any) -> SessionCreate:
    """An :class:`app.sessions.schemas.SessionCreate` of ``fields``, or a ``ValueError`` that names each
    bad field and value (the CLI prints it and exits 2 before any work)."""
    from pydantic import ValidationError

    from app.sessions.schemas import SessionCreate

    try:
        return SessionCreate(**fields)
    except ValidationError as exc:
        raise ValueError("; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())) from None
