"""Argument types shared by the sub-commands: argparse names the option, these name the value."""

from __future__ import annotations

import argparse

__all__ = ["positive_int", "non_negative_int"]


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
