"""Rebuild the task files of a ``tpq experiment`` folder from its committed ``curves.csv``.

    python scripts/restore_experiment.py CURVES.csv DIR

``runs/`` folders are not in git, so an experiment begun on one machine cannot be resumed on
another, though its rows are committed (``docs/results/*-curves.csv``). ``curves.csv`` is the
task files ``DIR/runs/<domain>/<selector>-<run>.csv`` concatenated, character for character, so
this writes them back. Then run the experiment's own command with ``--out DIR``: it recomputes
``reference.json`` (the same seed gives the same references), skips every restored task and
runs the rest. What the rows do not record, the learner's settings, is the command's to state;
``scripts/reproduce_task.py DIR DOMAIN SELECTOR RUN`` recomputes one restored task to check
that the command is the one that made them. An existing task file that differs is an error;
nothing is overwritten.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.experiments.tasks import CSV_HEADER, task_path  # noqa: E402


def task_files(curves: Path) -> dict[tuple[str, str, int], str]:
    """The text of every task file whose rows ``curves`` holds, keyed by (domain, selector, run)."""
    with open(curves, newline="") as f:
        lines = list(csv.reader(f))
    # the header with or without its last column, outcome_probability
    headers = (CSV_HEADER, CSV_HEADER[:-1])
    if not lines or tuple(lines[0]) not in headers:
        raise ValueError(f"{curves} is not an experiment's curves.csv: its header is not "
                         f"{','.join(CSV_HEADER)}")
    width = len(lines[0])
    files: dict[tuple[str, str, int], str] = {}
    for number, row in enumerate(lines[1:], start=2):
        if len(row) != width or not row[2].isdigit():
            raise ValueError(f"{curves}, line {number}: not a row of {width} fields "
                             f"with a run number: {row}")
        key = (row[0], row[1], int(row[2]))
        files[key] = files.get(key, "") + ",".join(row) + "\n"
    return files


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("curves", type=Path, help="an experiment's curves.csv")
    p.add_argument("out", type=Path, help="the experiment folder to resume")
    args = p.parse_args(argv)
    if not args.curves.is_file():
        p.error(f"{args.curves} does not exist")
    try:
        files = task_files(args.curves)
    except ValueError as exc:
        p.error(str(exc))
    paths = {key: task_path(args.out, *key) for key in files}
    clash = [str(path) for key, path in paths.items()
             if path.exists() and path.read_text() != files[key]]
    if clash:
        p.error(f"{len(clash)} task files differ from the rows of {args.curves}, e.g. {clash[0]}; "
                "nothing was written")
    written = 0
    for key, path in paths.items():
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(files[key])
            written += 1
    print(f"{written} task files written, {len(files) - written} already there; "
          f"resume with the experiment's own command and --out {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
