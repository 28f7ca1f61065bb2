"""What both databases can store, the same on SQLite and on PostgreSQL.

PostgreSQL refuses a NUL character in text and in JSON (``\\u0000``) that SQLite accepts, and
neither driver can write a lone surrogate (``"\\ud800"``, valid JSON but not a character), nor
can a 64-bit column hold a larger integer. So that the two backends store the same things, the
edge refuses such values before anything is stored (422, naming where the value was): in the
request's path, query string and headers (:class:`app.api.edge.StorableRequests`) and in every
request body (:class:`app.sessions.schemas.RequestBody`). Non-finite numbers are the body schemas' own
concern (their ``FiniteNumber`` fields).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["INT64_MIN", "INT64_MAX", "text_problem", "value_problem"]

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def text_problem(text: str) -> str | None:
    """Why ``text`` cannot be stored, or ``None`` if it can."""
    if "\x00" in text:
        return "contains a NUL character (\\u0000), which the database cannot store"
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return "contains a lone surrogate (\\ud800-\\udfff), which is not a character"
    return None


def value_problem(value: Any, where: str = "") -> str | None:
    """Why the JSON-like ``value`` (strings, integers, lists, objects and their keys, at any
    depth) cannot be stored, prefixed by where in it the bad part is; ``None`` if it can."""
    if isinstance(value, str):
        problem = text_problem(value)
        return None if problem is None else _at(where, problem)
    if isinstance(value, int) and not isinstance(value, bool):
        if INT64_MIN <= value <= INT64_MAX:
            return None
        return _at(where, f"is beyond 64 bits ({INT64_MIN} … {INT64_MAX})")
    if isinstance(value, Mapping):
        for key, item in value.items():
            if isinstance(key, str) and (problem := text_problem(key)) is not None:
                return _at(where, f"has a key ({_shown(key)}) that {problem}")
            found = value_problem(item, f"{where}[{_shown(key)}]" if where else _shown(key))
            if found is not None:
                return found
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            found = value_problem(item, f"{where}[{i}]" if where else f"[{i}]")
            if found is not None:
                return found
    return None


def _at(where: str, problem: str) -> str:
    return f"{where} {problem}" if where else problem


def _shown(key: Any) -> str:
    return repr(key).encode("utf-8", "backslashreplace").decode("utf-8")
