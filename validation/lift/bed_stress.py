"""The stress state of prepared beds: solid fraction, K0 = sigma_xx / sigma_yy and the contact
fabric of each run's bed at the start of its drag (the fiber inserted and relaxed, held rigid),
away from the fiber. The stress of a band is the contact sum sigma = (1/A) sum_c f_c (x) l_c
(f_c the force on grain i from grain j: k_n delta n + F_t t with F_t = -k_t h from the tangential
history h; l_c = x_i - x_j), over the pairs whose midpoint lies in the band; the fabric
anisotropy a = 2 <cos 2 theta> of the contact normals (0: isotropic, > 0: normals mostly
horizontal, < 0: mostly vertical). Beds come from the cache, so run it after the sweep:

    python validation/lift/bed_stress.py validation/lift/deposit.toml [--seeds 6] [--out table.md]
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from warpfiber.prepare import fiber_centre, prepare_run
from warpfiber.sweep import load_sweep

BAND = (0.2, 0.8)  # of L_y: the band of the bed the stress is taken over
FIBER_CLEARANCE = 8.0  # d: pairs within this of the fiber's centre in x are left out


def bed_stress(sim, cfg) -> dict[str, float]:
    """phi, sigma_xx, sigma_yy [m g / d^2], K0 and the fabric anisotropy of world 0's band."""
    st = sim.state(0)
    x = sim.grain_positions()
    r = sim.grain_radii()
    n = len(r)
    nbr = st["nbr"][0, :n]
    hist = st["nbr_hist"][0, :n]
    L, H = cfg.bed.length, cfg.bed.height
    lo, hi = BAND[0] * H, BAND[1] * H
    xf = fiber_centre(cfg)[0]
    kt = cfg.contact.tangential_ratio
    sxx = syy = sxy = 0.0
    c2 = []
    for i in range(n):
        for k in range(nbr.shape[1]):
            j = int(nbr[i, k])
            if j < 0:
                continue
            dx = x[i] - x[j]
            dx[0] -= L * round(dx[0] / L)
            dist = math.hypot(dx[0], dx[1])
            delta = r[i] + r[j] - dist
            if delta <= 0.0:
                continue
            mid = x[j] + 0.5 * dx
            off = (mid[0] - xf) - L * round((mid[0] - xf) / L)
            if not (lo < mid[1] < hi) or abs(off) < FIBER_CLEARANCE:
                continue
            nv = dx / dist
            tv = np.array([-nv[1], nv[0]])
            kn = 2.0 * cfg.contact.young * r[i] * r[j] / (r[i] + r[j])
            f = kn * delta * nv - kt * kn * hist[i, k] * tv
            # each pair is in both grains' lists: half of each
            sxx += 0.5 * f[0] * dx[0]
            syy += 0.5 * f[1] * dx[1]
            sxy += 0.5 * f[0] * dx[1]
            c2.append(nv[0] * nv[0] - nv[1] * nv[1])
    area = (L - 2.0 * FIBER_CLEARANCE) * (hi - lo)
    inside = (x[:, 1] > lo) & (x[:, 1] < hi)
    phi = math.pi * float(np.sum(r[inside] ** 2)) / (L * (hi - lo))
    return {"phi": phi, "sxx": float(sxx) / area, "syy": float(syy) / area, "K0": float(sxx / syy),
            "fabric": 2.0 * float(np.mean(c2)), "contacts_per_grain": len(c2) / max(1, int(inside.sum()))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep")
    ap.add_argument("--seeds", type=int, help="only the runs of run.seed below this")
    ap.add_argument("--out", help="also write the table (markdown) here")
    a = ap.parse_args(argv)
    sw = load_sweep(a.sweep)
    rows = []
    for name, cfg, _ in sw.runs:
        if a.seeds is not None and cfg.run.seed >= a.seeds:
            continue
        sim, bed, _ = prepare_run(cfg.replace(**{"run.device": "cpu"}), "cpu")
        s = bed_stress(sim, cfg)
        rows.append((name, s))
        print(f"{name}: " + ", ".join(f"{k} {float(v):.4g}" for k, v in s.items()), file=sys.stderr)
    keys = ("phi", "K0", "fabric", "contacts_per_grain", "syy")
    lines = ["| run | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    lines += [f"| {n} | " + " | ".join(f"{s[k]:.4g}" for k in keys) + " |" for n, s in rows]
    print("\n".join(lines))
    if a.out:
        with open(a.out, "w") as f:
            f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
