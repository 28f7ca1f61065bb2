"""CSV that a spreadsheet opens without running anything: every CSV file tpq writes goes through
:func:`csv_writer` or :func:`csv_dict_writer`.

A cell that a spreadsheet would read as a formula (CSV or formula injection: a participant's
id of ``=HYPERLINK("https://…","click")`` in ``answers.csv``) is written with a single quote
``'`` in front, as OWASP recommends: a text cell that begins with ``=``, ``+``, ``-``, ``@``,
a tab or a carriage return, also after leading whitespace (:func:`safe_cell`). Numbers are
left as they are, so that ``-1.5`` stays a number: a cell written as a number, and a text cell
that is nothing but a decimal number (``-1.5``, ``+3``, ``2e-05``: a spreadsheet reads it as
that number and can run nothing from it). Read back, a quoted cell keeps its ``'``: strip it to
recover what was given.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

__all__ = ["FORMULA_STARTS", "safe_cell", "csv_writer", "csv_dict_writer"]

#: what a cell that a spreadsheet would read as a formula begins with (OWASP, CSV Injection)
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


def safe_cell(value: Any) -> Any:
    """``value`` as a CSV cell that no spreadsheet reads as a formula (see the module docstring)."""
    if not isinstance(value, str) or _NUMBER.fullmatch(value):
        return value
    if value.startswith(FORMULA_STARTS) or value.lstrip().startswith(FORMULA_STARTS):
        return "'" + value
    return value


class _SafeWriter:
    """``csv.writer`` whose every cell goes through :func:`safe_cell`."""

    def __init__(self, f: Any, **kwargs: Any) -> None:
        self._writer = csv.writer(f, **kwargs)

    def writerow(self, row: Iterable[Any]) -> Any:
        return self._writer.writerow([safe_cell(v) for v in row])

    def writerows(self, rows: Iterable[Iterable[Any]]) -> None:
        for row in rows:
            self.writerow(row)


class _SafeDictWriter(csv.DictWriter):
    """``csv.DictWriter`` whose every cell (the header's too) goes through :func:`safe_cell`."""

    def writerow(self, rowdict: Mapping[str, Any]) -> Any:
        return super().writerow({k: safe_cell(v) for k, v in rowdict.items()})

    def writerows(self, rowdicts: Iterable[Mapping[str, Any]]) -> None:
        for row in rowdicts:
            self.writerow(row)


def csv_writer(f: Any, **kwargs: Any) -> _SafeWriter:
    """``csv.writer(f, **kwargs)`` with every cell made safe (:func:`safe_cell`)."""
    return _SafeWriter(f, **kwargs)


def csv_dict_writer(f: Any, fieldnames: Sequence[str], **kwargs: Any) -> _SafeDictWriter:
    """``csv.DictWriter(f, fieldnames, **kwargs)`` with every cell made safe (:func:`safe_cell`)."""
    return _SafeDictWriter(f, fieldnames, **kwargs)
