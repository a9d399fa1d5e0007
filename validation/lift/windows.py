"""Two sets of runs of the same configs, paired by file name, compared window by window along the
drag: for each displacement window and group of runs, the mean over the pairs of the relative
difference B / A - 1 of the windows' mean drag and of the difference B - A of their mean lift (m g;
a ratio of lifts near zero says nothing), ± its standard error from their spread (sample standard
deviation / sqrt(pairs)). Whether a difference between two sets is there from the drag's
start (another start state) or grows along it (a drift, or chance in slow changes of state) shows
in how it moves from window to window. Groups: the flexible fibers (eta <= 0.1) and the stiff
ones (eta >= 1), from each run's config.

    python validation/lift/windows.py docs/study/runs docs/study/substeps --against runs/fig2_fig4
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from groups import mean_se  # noqa: E402  (this folder's means over runs)

from warpfiber.exact import fsum  # noqa: E402
from warpfiber.runfile import open_run  # noqa: E402

WINDOWS = ((0.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 60.0))  # displacement windows [d]
STIFF_ETA = 1.0  # eta from which a fiber counts as stiff (the sub-stepped plateau of the main study)


def window_means(path: Path) -> tuple[float, dict[tuple[float, float], tuple[float, float]]]:
    """A run file's eta and, for each window (lo, hi], the mean drag and lift of its samples there
    (m g; exactly rounded sums)."""
    with open_run(path) as f:
        eta = f.config().fiber.eta
        rows = slice(0, f.n_samples)
        x, drag, lift = (f.read("series/" + k, rows) for k in ("displacement", "drag", "lift"))
    out = {}
    for lo, hi in WINDOWS:
        keep = (x > lo) & (x <= hi)
        n = int(keep.sum())
        if n:
            out[lo, hi] = (fsum(drag[keep]) / n, fsum(lift[keep]) / n)
    return eta, out


def paired(a_dirs: list[Path], b_dir: Path) -> dict[str, dict[tuple[float, float], list[tuple[float, float]]]]:
    """For each group ("flexible", "stiff") and window, (drag B / A - 1, lift B - A) of the runs whose
    file name is in both (A: the first directory that has it)."""
    a_files = {}
    for d in a_dirs:
        for p in sorted(d.glob("*.h5")):
            a_files.setdefault(p.name, p)
    out: dict = {"flexible": {}, "stiff": {}}
    for p in sorted(b_dir.glob("*.h5")):
        if p.name not in a_files:
            continue
        eta, a = window_means(a_files[p.name])
        _, b = window_means(p)
        group = out["stiff" if eta >= STIFF_ETA else "flexible"]
        for w in WINDOWS:
            if w in a and w in b:
                group.setdefault(w, []).append((b[w][0] / a[w][0] - 1.0, b[w][1] - a[w][1]))
    return out


def table(pairs) -> str:
    """A markdown table: per group and window, the pairs and the means ± s.e. of `paired`."""
    lines = ["| runs | window [d] | pairs | F_d B / A − 1 | F_l B − A [m g] |", "|---|---|---|---|---|"]
    for group, windows in pairs.items():
        for (lo, hi), ratios in windows.items():
            cells = []
            for k, scale, unit in ((0, 100, " %"), (1, 1, "")):
                mean, se = mean_se([r[k] for r in ratios])
                cells.append(f"{scale * mean:+.1f} ± {scale * se:.1f}{unit}")
            lines.append(f"| {group} | {lo:g}–{hi:g} | {len(ratios)} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", nargs="+", type=Path, help="directories of the first set's run files")
    ap.add_argument("--against", required=True, type=Path, help="directory of the second set's run files")
    args = ap.parse_args(argv)
    pairs = paired(args.a, args.against)
    if not any(pairs.values()):
        print(f"windows.py: error: no run file of {args.against} has a namesake in {', '.join(map(str, args.a))}",
              file=sys.stderr)
        return 2
    print(table(pairs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
