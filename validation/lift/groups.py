"""Means over realisations, per variant, from a sweep's sweep.csv: each quantity's mean ± the
standard error of the mean from the spread between runs (sample standard deviation / sqrt(n)),
and each variant's difference from the first, in % and in combined standard errors
(sqrt(se_a^2 + se_b^2)). A variant is a combination of the `--by` columns; the runs of a variant
differ in the rest (seeds).

    python validation/lift/groups.py runs/lift_deposit/sweep.csv --by prep.deposit,prep.deposit_friction
"""
from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys

QUANTITIES = (("drag_mean", "F_d [m g]"), ("lift_mean", "F_l [m g]"), ("lambda", "λ [d]"), ("Rg", "R_g [d]"),
              ("Cd", "C_d"), ("Cl", "C_l"))


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and its standard error (sample standard deviation / sqrt(n); nan for one value)."""
    m = math.fsum(values) / len(values)
    return m, (statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else math.nan)


def table(rows: list[dict], by: list[str]) -> str:
    """The markdown table: one line per variant (in order of first appearance)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["status"] in ("finished", "skipped"):  # skipped: finished by an earlier call of the sweep
            groups.setdefault(tuple(r[k] for k in by), []).append(r)
    stats = {g: {q: mean_se([float(r[q]) for r in rs]) for q, _ in QUANTITIES} for g, rs in groups.items()}
    first = next(iter(stats))
    head = "| " + ", ".join(by) + " | n | " + " | ".join(label for _, label in QUANTITIES) + " |"
    lines = [head, "|---" * (len(QUANTITIES) + 2) + "|"]
    for g, st in stats.items():
        cells = []
        for q, _ in QUANTITIES:
            m, se = st[q]
            cell = f"{m:.4g} ± {se:.2g}"
            if g != first:
                m0, se0 = stats[first][q]
                cell += f" ({100 * (m / m0 - 1):+.1f}%, {(m - m0) / math.hypot(se, se0):+.1f} σ)"
            cells.append(cell)
        name = ", ".join(v or "unset" for v in g)
        lines.append(f"| {name} | {len(groups[g])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv")
    ap.add_argument("--by", required=True, help="comma-separated sweep.csv columns that make a variant")
    a = ap.parse_args(argv)
    with open(a.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    print(table(rows, a.by.split(",")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
