"""Argument types shared by the sub-commands: argparse names the option, these name the value."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from app.schemas import SessionCreate

__all__ = ["positive_int", "non_negative_int", "learner_setting", "session_body"]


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
    """An :class:`app.schemas.SessionCreate` of ``fields``, or a ``ValueError`` that names each
    bad field and value (the CLI prints it and exits 2 before any work)."""
    from pydantic import ValidationError

    from app.schemas import SessionCreate

    try:
        return SessionCreate(**fields)
    except ValidationError as exc:
        raise ValueError("; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())) from None
