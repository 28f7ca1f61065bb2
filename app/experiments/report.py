"""An experiment's report: every task's rows in ``DIR/curves.csv``, the curves' means and
standard errors, their areas, ``DIR/summary.md`` and the plots."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from app.experiments.folders import write_atomic
from app.experiments.spreadsheet import csv_dict_writer
from app.experiments.tasks import COLUMNS_WITHOUT_PROBABILITY, CSV_HEADER, ExperimentSpec, task_path

__all__ = ["combine", "summarise", "area_under_curve", "summary_markdown", "judge_markdown",
           "plot_curves"]


def combine(out: Path, spec: ExperimentSpec) -> list[dict]:
    """Concatenate the task files in a fixed order into DIR/curves.csv; return the rows."""
    rows: list[dict] = []
    for d in spec.domains:
        for s in spec.selectors:
            for r in range(spec.runs):
                path = task_path(out, d, s, r)
                if path.exists():  # a file without the probability column gets it empty
                    rows.extend(dict(zip(CSV_HEADER, line + [""] * (len(line) == COLUMNS_WITHOUT_PROBABILITY),
                                         strict=True))
                                for line in csv.reader(path.read_text().splitlines()))
    buf = io.StringIO()
    w = csv_dict_writer(buf, CSV_HEADER, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_atomic(out / "curves.csv", buf.getvalue())
    return rows


def summarise(rows: Sequence[dict], key: str = "map_return") -> dict:
    """{(domain, selector): (n_queries (k,), mean (k,), standard error (k,), runs)}"""
    groups: dict[tuple[str, str], dict[int, list[float]]] = {}
    for row in rows:
        g = groups.setdefault((row["domain"], row["selector"]), {})
        g.setdefault(int(row["n_queries"]), []).append(float(row[key]))
    out = {}
    for k, g in groups.items():
        ns = np.array(sorted(g))
        vals = [np.array(g[n]) for n in ns]
        mean = np.array([v.mean() for v in vals])
        se = np.array([v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0 for v in vals])
        out[k] = (ns, mean, se, min(len(v) for v in vals))
    return out


def area_under_curve(ns: np.ndarray, values: np.ndarray) -> float:
    """Trapezoid area of ``values`` over ``ns``, divided by the span: the curve's mean height."""
    if len(ns) < 2:
        return float(values[0])
    area = float(np.sum(np.diff(ns) * (values[1:] + values[:-1]) / 2.0))
    return area / float(ns[-1] - ns[0])


def summary_markdown(rows: Sequence[dict], refs: dict) -> str:
    """Markdown tables: normalised score (mean ± s.e.) per domain and selector at every
    evaluated query count, and the area under the normalised-score curve."""
    stats = summarise(rows, "normalized_score")
    lines: list[str] = []
    for d in sorted({d for d, _ in stats}):
        sel = [(s, stats[(d, s)]) for dd, s in sorted(stats) if dd == d]
        ns = sel[0][1][0]
        ref = refs.get(d, {})
        lines += [f"### {d}", "",
                  f"target return {ref.get('target', float('nan')):.2f}, uniform-random return "
                  f"{ref.get('uniform', float('nan')):.2f} ({ref.get('episodes', '?')} episodes)", "",
                  "| selector | runs | " + " | ".join(f"{n} q" for n in ns) + " | AUC |",
                  "|---|---|" + "---|" * (len(ns) + 1)]
        for s, (nq, mean, se, runs) in sel:
            cells = [f"{m:.2f} ± {e:.2f}" for m, e in zip(mean, se, strict=True)]
            lines.append(f"| {s} | {runs} | " + " | ".join(cells) + f" | {area_under_curve(nq, mean):.3f} |")
        lines.append("")
        judged = [r for r in rows if r["domain"] == d and r.get("outcome_probability")]
        if judged:
            lines += judge_markdown(judged)
    return "\n".join(lines)


def judge_markdown(rows: Sequence[dict]) -> list[str]:
    """A table of the posterior probability that the person judges by outcomes: its mean over
    the runs and the share of runs above 0.9 and below 0.1, per selector and query count."""
    groups: dict[str, dict[int, list[float]]] = {}
    for row in rows:
        groups.setdefault(row["selector"], {}).setdefault(int(row["n_queries"]), []).append(
            float(row["outcome_probability"]))
    ns = sorted({n for g in groups.values() for n in g})
    lines = ["P(judges by outcomes): mean (runs ≥ 0.9 / runs ≤ 0.1)", "",
             "| selector | " + " | ".join(f"{n} q" for n in ns) + " |",
             "|---|" + "---|" * len(ns)]
    for sel, g in sorted(groups.items()):
        cells = []
        for n in ns:
            v = np.array(g.get(n, []))
            cells.append(f"{v.mean():.2f} ({int((v >= 0.9).sum())}/{int((v <= 0.1).sum())})"
                         if len(v) else "")
        lines.append(f"| {sel} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def plot_curves(rows: Sequence[dict], path: Path, refs: dict) -> None:
    """The paper's Figure 1 layout: one panel per domain, one line per selector."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = summarise(rows)
    domains = sorted({d for d, _ in stats}, key=lambda d: list(refs).index(d) if d in refs else 0)
    if not domains:
        return
    fig, axes = plt.subplots(1, len(domains), figsize=(4.5 * len(domains), 3.6), squeeze=False)
    for ax, d in zip(axes[0], domains, strict=True):
        for (dd, sel), (ns, mean, se, runs) in sorted(stats.items()):
            if dd != d:
                continue
            line, = ax.plot(ns, mean, label=f"{sel} ({runs} runs)")
            ax.fill_between(ns, mean - se, mean + se, color=line.get_color(), alpha=0.2)
        if d in refs:
            ax.axhline(refs[d]["target"], color="k", ls="--", lw=0.8, label="target")
            ax.axhline(refs[d]["uniform"], color="gray", ls=":", lw=0.8, label="uniform random")
        ax.set_title(d.replace("_", " "))
        ax.set_xlabel("queries")
        ax.set_ylabel("return of the MAP policy")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
