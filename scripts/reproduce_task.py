"""Recompute one task of a ``tpq experiment`` folder and check that it reproduces its stored rows.

    python scripts/reproduce_task.py DIR DOMAIN SELECTOR RUN

Reads ``DIR/experiment.json`` and ``DIR/reference.json``, runs that one learning run again with
the current code and compares its rows with ``DIR/runs/DOMAIN/SELECTOR-RUN.csv`` character for
character. Prints ``identical`` (exit 0) or both versions (exit 1): the check that a committed
result still holds after a change to the code.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.experiments.tasks import ExperimentSpec, run_task, task_csv, task_path  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", type=Path)
    p.add_argument("domain")
    p.add_argument("selector")
    p.add_argument("run", type=int)
    args = p.parse_args(argv)
    stored_path = task_path(args.folder, args.domain, args.selector, args.run)
    for path in (args.folder / "experiment.json", args.folder / "reference.json", stored_path):
        if not path.exists():
            p.error(f"{path} does not exist")
    spec = ExperimentSpec.from_dict(json.loads((args.folder / "experiment.json").read_text()))
    refs = json.loads((args.folder / "reference.json").read_text())
    mine = task_csv(args.domain, args.selector, args.run,
                    run_task(args.domain, args.selector, args.run, spec), refs[args.domain])
    stored = stored_path.read_text()
    if mine == stored:
        print("identical")
        return 0
    print(f"DIFFERENT\n--- now\n{mine}--- stored ({stored_path})\n{stored}")
    return 1


if __name__ == "__main__":
    sys.exit(main())
