"""The fibers' tilt through the drag and their lift against the paper's whole prediction, from a
directory of run files (docs/study/README.md, "The stiff fibers' tilt").

    python validation/lift/tilt.py docs/study/substeps --min-eta 1 --every 10

One row per flexible fiber of --min-eta <= fiber.eta <= --max-eta (by eta, then L_f): chi; its tilt
(`warpfiber.analysis.tilt`: degrees from the vertical, positive where the upper end leads) in
windows of --every d of displacement and over the steady window; 2 lambda / L_f; lambda against
Eq. 6 at the run's chi; and F_l against the paper's prediction at that chi, 2 rho g h lambda(chi)^2
/ R_g(chi) d (Eqs. 4, 6, 7). Last, the means ± standard errors of those two ratios over the rows.
"""
from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from groups import mean_se  # noqa: E402  (this folder's means over runs)

from warpfiber import analysis as an  # noqa: E402
from warpfiber.fits import is_flexible  # noqa: E402
from warpfiber.runfile import open_run  # noqa: E402


def window_tilts(displacement, nodes, every: float, end: float) -> list[float]:
    """`analysis.tilt` of the samples in each window [a, a + every) of displacement [d], a = 0,
    every, ... below end."""
    x = np.asarray(displacement, dtype=float)
    return [an.tilt(nodes[(x >= a) & (x < a + every)]) for a in np.arange(0.0, end, every)]


def table(directory, min_eta: float, every: float, max_eta: float = math.inf) -> str:
    """The markdown table of the module doc."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unfinished runs: collect_runs names them, here they are left out
        recs = [r for r in an.collect_runs(directory) if is_flexible(r) and min_eta <= r["fiber.eta"] <= max_eta]
    if not recs:
        return f"no finished flexible fiber of {min_eta:g} <= eta <= {max_eta:g} under {directory}"
    end = max(float(r["drag.distance"]) for r in recs)
    edges = np.arange(0.0, end, every)
    lines = ["| run | χ | " + " | ".join(f"tilt {a:g}–{a + every:g} d" for a in edges)
             + " | tilt, steady window | 2λ/L_f | λ / Eq. 6 | F_l / paper |",
             "|---" * (len(edges) + 6) + "|"]
    lam_ratio, lift_ratio = [], []
    for r in sorted(recs, key=lambda r: (r["fiber.eta"], r["L_f"], r["path"])):
        with open_run(r["path"]) as f:
            n = f.n_samples
            tilts = window_tilts(f.read("series/displacement", slice(0, n)), f.read("fiber/nodes", slice(0, n)),
                                 every, end)
        lam, rg = an.lambda_of_chi(r["chi"], r["L_f"]), an.rg_of_chi(r["chi"], r["L_f"])
        lam_ratio.append(r["lambda"] / float(lam))
        lift_ratio.append(r["lift_mean"] / float(an.lift_law(lam, rg, r["rho"], r["g"], r["h"])))
        cells = [f"{t:.1f}" if math.isfinite(t) else "–" for t in tilts]
        lines.append(f"| `{Path(r['path']).stem}` | {r['chi']:.3g} | " + " | ".join(cells)
                     + f" | {r['tilt']:.1f} | {2 * r['lambda'] / r['L_f']:.3f} | {lam_ratio[-1]:.3f} "
                       f"| {lift_ratio[-1]:.3f} |")
    (ml, sl), (mf, sf) = mean_se(lam_ratio), mean_se(lift_ratio)
    lines.append(f"| mean ± s.e. ({len(recs)} runs) | " + "| " * (len(edges) + 3) + f"{ml:.3f} ± {sl:.3f} "
                 f"| {mf:.3f} ± {sf:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("directory")
    ap.add_argument("--min-eta", type=float, default=0.0, help="only fibers of fiber.eta >= this")
    ap.add_argument("--max-eta", type=float, default=math.inf, help="only fibers of fiber.eta <= this")
    ap.add_argument("--every", type=float, default=10.0, help="window of the tilt's course (d of displacement)")
    a = ap.parse_args(argv)
    if not Path(a.directory).is_dir():
        ap.error(f"{a.directory}: no such directory")
    if a.every <= 0:
        ap.error("--every must be > 0")
    print(table(a.directory, a.min_eta, a.every, a.max_eta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
