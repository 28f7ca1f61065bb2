"""Paired comparison of two arms of ``tpq experiment`` run on the same seeds.

Each arm is ``CSV:SELECTOR`` (a ``curves.csv`` and the selector's name in it). Runs are paired
by domain and run index, so both arms must have used the same ``--seed``. For every domain it
prints each arm's AUC of the normalised score (0 to the last common query count), the paired
difference B − A with its standard error, how many runs B is higher in, and both arms' mean
normalised score at ``--at`` query counts::

    python scripts/paired_compare.py runs/tune-ebc-s1000/curves.csv:ebc \\
        runs/tune-bald-screen-s1000/curves.csv:bald --at 35,50
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.experiments.report import area_under_curve  # noqa: E402


def load(arm: str) -> dict[tuple[str, int], dict[int, float]]:
    """``(domain, run) -> {n_queries: normalised score}`` of the selector in ``CSV:SELECTOR``."""
    path, _, selector = arm.rpartition(":")
    if not path or not Path(path).is_file():
        raise SystemExit(f"paired_compare: {arm!r} is not CSV:SELECTOR with an existing CSV")
    curves: dict[tuple[str, int], dict[int, float]] = defaultdict(dict)
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row["selector"] == selector:
                curves[(row["domain"], int(row["run"]))][int(row["n_queries"])] = float(
                    row["normalized_score"])
    if not curves:
        raise SystemExit(f"paired_compare: no rows of selector {selector!r} in {path}")
    return curves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", help="the baseline arm, CSV:SELECTOR")
    parser.add_argument("b", help="the arm compared with it, CSV:SELECTOR")
    parser.add_argument("--at", default="35,50", help="query counts to print scores at")
    args = parser.parse_args()
    at = [int(x) for x in args.at.split(",")]
    a, b = load(args.a), load(args.b)
    print("| domain | runs | AUC A | AUC B | B − A (± s.e.) | B higher in | "
          + " | ".join(f"A {n} q | B {n} q" for n in at) + " |")
    print("|---|---|---|---|---|---|" + "---|---|" * len(at))
    for domain in sorted({d for d, _ in a} & {d for d, _ in b}):
        runs = sorted(r for d, r in a if d == domain and (d, r) in b)
        ns = sorted(set.intersection(*(set(a[(domain, r)]) & set(b[(domain, r)]) for r in runs)))
        auc = np.array([[area_under_curve(np.array(ns), np.array([arm[(domain, r)][n] for n in ns]))
                         for arm in (a, b)] for r in runs])  # (runs, 2)
        diff = auc[:, 1] - auc[:, 0]
        se = diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else float("nan")
        cells = []
        for n in at:
            for arm in (a, b):
                vals = [arm[(domain, r)].get(n, np.nan) for r in runs]
                cells.append(f"{np.mean(vals):.3f}")
        print(f"| {domain} | {len(runs)} | {auc[:, 0].mean():.3f} | {auc[:, 1].mean():.3f} | "
              f"{diff.mean():+.3f} ± {se:.3f} | {int((diff > 0).sum())} of {len(runs)} | "
              + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
