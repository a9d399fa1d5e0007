"""Means over realisations, per variant, from a sweep's sweep.csv: each quantity's mean ± the
standard error of the mean from the spread between runs (sample standard deviation / sqrt(n)),
and each variant's difference from the first, in % and in combined standard errors
(sqrt(se_a^2 + se_b^2)). A variant is a combination of the `--by` columns; the runs of a variant
differ in the rest (seeds).

    python validation/lift/groups.py runs/lift_deposit/sweep.csv --by prep.deposit,prep.deposit_friction

With --against B.csv instead: the same runs (by name, or with --on COLS by their values in those
columns, for sweeps that name their runs differently) of two sweeps, paired: each quantity's
relative difference B / A - 1 per run, and its mean ± standard error over the pairs (only those
whose lever arm lambda^2 / R_g in A is at least --min-arm d; runs finished in both); several A
tables: one sweep in parts; --plot PNG: each run's drag and lift in B against A.

    python validation/lift/groups.py docs/study-half/sweep.csv --against runs/half_scale_study_gravity/sweep.csv --min-arm 3
    python validation/lift/groups.py docs/study/runs/sweep.csv --against runs/fig2_fig4_stiff_substeps/sweep.csv \
        --on fiber.length,fiber.eta

With --fit: the flexible fibers' laws (Eqs. 3, 4, 6, 7, and Eq. 4 for each eta apart) refitted by
warpfiber.fits to the table's finished runs, as `warpfiber report` fits them to the run files: for
a study whose run files are gone and whose sweep.csv is kept; of several tables, their runs
together (a run of two tables counts twice: two realisations). --only PATTERN (repeatable): only
the runs whose names match.

    python validation/lift/groups.py docs/study-half-gravity/sweep.csv --fit
    python validation/lift/groups.py docs/study/substeps/sweep.csv docs/study/rerun/sweep.csv --fit --only 'eta=*'
"""
from __future__ import annotations

import argparse
import csv
import fnmatch
import math
import statistics
import sys

# a sweep.csv's statuses of a run with results: finished now, finished after a resume, or
# finished by an earlier call of the sweep
DONE = ("finished", "resumed", "skipped")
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
        if r["status"] in DONE:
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


def _done(rows: list[dict], on: list[str] | None = None) -> dict:
    """The finished runs by name, or with `on` by their values in those columns (numbers as
    numbers: 1 and 1.0 are one value); ValueError if two runs share a key."""
    out = {}
    for r in rows:
        if r["status"] not in DONE:
            continue
        try:
            key = r["name"] if on is None else tuple(_number(r[c]) for c in on)
        except KeyError as e:
            raise ValueError(f"--on: no column {e} in the sweep.csv") from None
        if key in out:
            raise ValueError(f"two runs named {key}" if on is None else
                             f"--on: runs {out[key]['name']} and {r['name']} share {dict(zip(on, key))}")
        out[key] = r
    return out


def _pairs(rows_a: list[dict], rows_b: list[dict], min_arm: float, on: list[str] | None):
    """The finished runs of both sweeps by key (`_done`) and the keys of those in both with
    lambda^2 / R_g >= min_arm in A, in A's order."""
    a, b = _done(rows_a, on), _done(rows_b, on)
    return a, b, [k for k in a if k in b and float(a[k]["lambda"]) ** 2 / float(a[k]["Rg"]) >= min_arm]


def paired(rows_a: list[dict], rows_b: list[dict], min_arm: float = 0.0, on: list[str] | None = None) -> str:
    """The markdown table of the runs of both sweeps (paired by name, or by their values in the
    columns `on`; finished in both, lambda^2 / R_g >= min_arm in A): chi and each quantity's
    B / A - 1 in %, then their mean ± standard error; a run named as in A. Where the tables hold
    the forces' standard errors, then the mean and rms over the runs of z = (B - A) / sqrt(s_A^2 +
    s_B^2) of drag and lift: rms 1 where the runs' errors describe the spread of two realisations."""
    a, b, keys = _pairs(rows_a, rows_b, min_arm, on)
    if not keys:
        return f"no run finished in both with lambda^2 / R_g >= {min_arm:g}"
    names = [a[k]["name"] for k in keys]
    a, b = {a[k]["name"]: a[k] for k in keys}, {a[k]["name"]: b[k] for k in keys}
    rel = {n: {q: float(b[n][q]) / float(a[n][q]) - 1.0 for q, _ in QUANTITIES} for n in names}
    head = "| run | χ | " + " | ".join(f"{label}: B / A − 1" for _, label in QUANTITIES) + " |"
    lines = [head, "|---" * (len(QUANTITIES) + 2) + "|"]
    for n in names:
        lines.append(f"| {n} | {float(a[n]['chi']):.3g} | " + " | ".join(f"{100 * rel[n][q]:+.1f}%" for q, _ in QUANTITIES)
                     + " |")
    stats = [mean_se([rel[n][q] for n in names]) for q, _ in QUANTITIES]
    lines.append(f"| mean ± s.e. ({len(names)} runs) | | " + " | ".join(f"{100 * m:+.1f} ± {100 * se:.1f}%"
                                                                     for m, se in stats) + " |")
    z = []
    for q in (q for q in ("drag", "lift") if all(f"{q}_sem" in r[n] for r in (a, b) for n in names)):
        zs = [(float(b[n][f"{q}_mean"]) - float(a[n][f"{q}_mean"]))
              / math.hypot(float(a[n][f"{q}_sem"]), float(b[n][f"{q}_sem"])) for n in names]
        z.append(f"F_{q[0]} mean {math.fsum(zs) / len(zs):+.2f}, rms {math.sqrt(math.fsum(v * v for v in zs) / len(zs)):.2f}")
    if z:  # the tables hold the runs' standard errors
        lines.append(f"\nz = (B − A) / √(s_A² + s_B²) over the {len(names)} runs: {'; '.join(z)} "
                     f"(rms 1 ± {1 / math.sqrt(2 * len(names)):.2f} where the runs' standard errors hold)")
    return "\n".join(lines)


def plot_pairs(rows_a: list[dict], rows_b: list[dict], path: str, title: str = "", min_arm: float = 0.0,
               on: list[str] | None = None) -> int:
    """The runs `paired` pairs (finished in both, lambda^2 / R_g >= min_arm): each one's steady drag
    and lift in B against A [m g], with both standard errors as bars, coloured by χ, beside the
    line B = A; a PNG at path. Returns the number of runs drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    a, b, keys = _pairs(rows_a, rows_b, min_arm, on)
    if not keys:
        raise ValueError(f"no run finished in both with lambda^2 / R_g >= {min_arm:g}")
    chi = [float(a[k]["chi"]) for k in keys]
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.6), layout="constrained")
    for ax, q, label in zip(axes, ("drag", "lift"), ("F_d", "F_l")):
        x, y = ([float(t[k][f"{q}_mean"]) for k in keys] for t in (a, b))
        ax.errorbar(x, y, xerr=[float(a[k][f"{q}_sem"]) for k in keys], yerr=[float(b[k][f"{q}_sem"]) for k in keys],
                    fmt="none", ecolor="0.65", lw=0.8)
        dots = ax.scatter(x, y, c=chi, norm=LogNorm(min(chi), max(chi)), cmap="viridis", s=22, zorder=3)
        lo, hi = min(x + y), max(x + y)
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="B = A")
        ax.set(xlabel=f"${label}$ in A [m g]", ylabel=f"${label}$ in B [m g]")
        ax.legend(loc="upper left")
    fig.colorbar(dots, ax=axes, label="χ")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return len(keys)


def _number(text: str):
    """A sweep.csv cell as fits reads it from a run: a float where it is one, True/False as
    booleans, else the text."""
    if text in ("True", "False"):
        return text == "True"
    try:
        return float(text)
    except ValueError:
        return text


def records(rows: list[dict]) -> list[dict]:
    """warpfiber.fits records of the finished runs of a sweep.csv that varies fiber.length: the
    columns as numbers, L_f the fiber length [d], the pressure at the fiber rho g h [m g / d^2]
    from the run's C_d = F_d / (rho g h lambda d), and the run's name as its file."""
    out = []
    for r in _done(rows).values():
        rec = {k: _number(v) for k, v in r.items()}
        rec.update(path=f"{r['name']}.h5", L_f=rec["fiber.length"],
                   rho_g_h=rec["drag_mean"] / (rec["Cd"] * rec["lambda"]))
        out.append(rec)
    return out


def refit(rows: list[dict]) -> str:
    """The flexible fibers' laws refitted to the table's runs (warpfiber.fits), as markdown."""
    from warpfiber import fits
    recs = records(rows)
    laws = [fits.fit_drag_cd(recs), fits.fit_lift_cl(recs), fits.fit_lambda_chi(recs), fits.fit_rg_chi(recs)]
    return fits.markdown(laws) + "\n" + fits.markdown_by_eta(fits.fit_lift_cl_by_eta(recs)).rstrip()


def _rows(path: str, only: list[str] | None = None) -> list[dict]:
    """The rows of a sweep.csv; with `only` those whose name matches one of the shell patterns."""
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if not only or any(fnmatch.fnmatchcase(r["name"], p) for p in only)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", nargs="+", help="a sweep's sweep.csv (several: with --fit one study from several "
                    "tables, with --against one sweep in parts)")
    ap.add_argument("--only", action="append", metavar="PATTERN",
                    help="only the runs whose names match this shell pattern (repeatable)")
    ap.add_argument("--by", help="comma-separated sweep.csv columns that make a variant")
    ap.add_argument("--against", metavar="B.csv", help="another sweep's sweep.csv: its runs paired with these (by name; --on)")
    ap.add_argument("--min-arm", type=float, default=0.0, help="with --against: only runs with lambda^2 / R_g >= this (d)")
    ap.add_argument("--on", help="with --against: comma-separated columns that pair the runs (default: their names)")
    ap.add_argument("--fit", action="store_true", help="the flexible fibers' laws refitted to the table's runs")
    ap.add_argument("--plot", metavar="PNG", help="with --against: also each run's drag and lift in B against A")
    a = ap.parse_args(argv)
    if sum((a.by is not None, a.against is not None, a.fit)) != 1:
        ap.error("give one of --by, --against, --fit")
    if len(a.csv) > 1 and not (a.fit or a.against):
        ap.error("several tables only with --fit or --against")
    if a.plot and not a.against:
        ap.error("--plot draws the runs of --against")
    try:
        tables, against = [_rows(p, a.only) for p in a.csv], (_rows(a.against, a.only) if a.against else None)
    except OSError as e:
        ap.error(f"{e.filename}: {e.strerror}")
    for path, rows in zip(a.csv, tables):
        if a.fit and "fiber.length" not in (rows[0] if rows else {}):
            ap.error(f"{path}: no fiber.length column or no run (--fit needs a sweep that varies the fiber length)")
    # the runs of several tables to fit named by table too: two realisations of one run are two
    # runs; against another sweep's, one sweep in parts
    rows = [dict(r, name=f"{p}:{r['name']}") if a.fit and len(tables) > 1 else r for p, t in zip(a.csv, tables) for r in t]
    if a.on and not a.against:
        ap.error("--on pairs the runs of --against")
    try:
        on = a.on.split(",") if a.on else None
        print(refit(rows) if a.fit else table(rows, a.by.split(",")) if a.by else paired(rows, against, a.min_arm, on))
        if a.plot:
            n = plot_pairs(rows, against, a.plot, f"A: {', '.join(a.csv)}   B: {a.against}", a.min_arm, on)
            print(f"\n{a.plot}: {n} runs")
    except ValueError as e:
        ap.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
