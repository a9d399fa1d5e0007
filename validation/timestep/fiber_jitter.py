"""Where a stiff fiber's energy sits at two time steps: the vibration of its node chain, its
springs' energy and the contact force's spectrum in the steady window, on one exported bed.

    python validation/timestep/fiber_jitter.py validation/yade/bed.toml --out OUT \
        --dt 1.1295075462626079e-04 2.8237688656565197e-05 [--realisation K] [--mass-factor F] \
        [--axial-factor F] [--set key=value ...]
    python validation/timestep/fiber_jitter.py --out OUT --summary

The bed is OUT/bed.json (exported by `validation/yade/compare.py` into the same folder, or here if
it is missing; realisation K > 0 is compare.py's copy with every grain moved by up to 1e-9 d). For
each dt the drag runs from the exported state as compare.py's does (the same trajectory: its
window means of F_d and F_l agree with compare.py's to 0.05 %, their windows' first sample
differing); --mass-factor F makes the fiber F times heavier in inertia with its weight kept (a
numerical experiment: its critical step grows by sqrt(F)); --axial-factor F multiplies its axial
springs alone (its axial modes, the highest, move by sqrt(F)); `--set time.fiber_substeps=N`
steps its chain N times a step (its own step dt / N). Over the
steady window every `--sample` time units (the same physical interval at every dt) it records
the free nodes' velocities and positions (lambda = S_x S_y / L_f and R_g, as `warpfiber.analysis`
takes them), the fiber's axial and bending energy, the force from the grains on the fiber over
the interval, and every 50 samples the grains in contact with the fiber and the bed's kinetic
energy. Writes OUT/jitter-K[-mF][-aF][-sN].json (window means per dt) and .png (the spectra of
the free nodes' velocity and of the lift, both steps overlaid). With --summary: the table over
OUT's realisations (OUT and its subfolders), per mass factor, axial factor, sub-steps and dt, of
each quantity's mean ± standard error, and every realisation's row into OUT/jitter.csv.

Units: lengths in grain diameters d, masses in grain masses m, time in sqrt(d/g); energies in
m g d, forces in m g.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import statistics
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "yade"))
import export  # noqa: E402  (the YADE comparison's exporter)
from compare import perturbed  # noqa: E402

from warpfiber.analysis import fiber_extents, gyration_radius  # noqa: E402
from warpfiber.config import load_config  # noqa: E402
from warpfiber.exact import fsum  # noqa: E402
from warpfiber.plan import chain_critical_step, plan_run  # noqa: E402
from warpfiber.scene import fiber_constants  # noqa: E402

CONTACT_EVERY = 50  # samples between two counts of the grains touching the fiber


def spring_energy(x: np.ndarray, k_axial: float, k_bend: float, rest: float) -> tuple[float, float]:
    """Axial energy sum k_a (l - l_f)^2 / 2 and bending energy sum k_b theta^2 / 2 of the chain x
    (kernels/fiber.py's springs), m g d."""
    seg = np.diff(x, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    a, b = seg[:-1], seg[1:]
    theta = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], (a * b).sum(axis=1))
    return 0.5 * k_axial * fsum((length - rest) ** 2), 0.5 * k_bend * fsum(theta**2)


def touching(grain_x: np.ndarray, grain_r: np.ndarray, node_x: np.ndarray, r_f: float, box: float) -> np.ndarray:
    """Overlaps (d) of the grains that touch some segment of the fiber (periodic in x)."""
    a, b = node_x[:-1], node_x[1:]
    ab = b - a
    p = grain_x[:, None, :] - a[None, :, :]
    p[..., 0] -= box * np.round(p[..., 0] / box)
    t = np.clip((p * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    gap = np.hypot(*np.moveaxis(p - t[..., None] * ab, -1, 0)).min(axis=1) - grain_r - r_f
    return -gap[gap < 0]


def heavier(sim, factor: float, g: float) -> None:
    """The fiber's node masses times `factor`, its weight kept: each free node carries an external
    load (factor - 1) m_k |g| upward. Its inertia alone changes, and with it the chain's highest
    frequency, by 1 / sqrt(factor)."""
    m = sim.m
    load = np.zeros((m.nworld, m.n_nodes, 2))
    kin = m.node_kinematic.numpy()
    load[..., 1] = np.where(kin != 0, 0.0, (factor - 1.0) * m.node_mass * g)
    m.node_mass = m.node_mass * factor
    m.set_kinematic(kin)
    sim.d.node_f_ext.assign(load)


def softer_axially(sim, factor: float) -> None:
    """The fiber's axial springs k_a times `factor`, its bending springs kept: the chain's axial
    modes (its highest) move by sqrt(factor); an inextensible fiber's forces should not."""
    m = sim.m
    m._scenes = [dataclasses.replace(s, k_axial=s.k_axial * factor) for s in m._scenes]
    sim.set_physics()


def jitter(cfg, data: dict, sample_dt: float, mass_factor: float = 1.0, axial_factor: float = 1.0) -> dict:
    """One drag from the exported state (the fiber `mass_factor` times heavier in inertia,
    `heavier`, its axial springs `axial_factor` times theirs, `softer_axially`); the steady
    window's record (see the module's docstring), the springs' energies those of the changed
    chain, and its critical step `crit`."""
    sim = export.warpfiber_simulation(cfg, data)
    if mass_factor != 1.0:
        heavier(sim, mass_factor, cfg.gravity.g)
    if axial_factor != 1.0:
        softer_axially(sim, axial_factor)
    dt, v = cfg.time.dt, cfg.drag.velocity
    every = max(1, round(sample_dt / dt))
    fc = fiber_constants(cfg)
    fc = dataclasses.replace(fc, k_axial=fc.k_axial * axial_factor, node_mass=fc.node_mass * mass_factor)
    kin = np.asarray(data["node_kinematic"]) != 0
    mass = np.asarray(data["node_mass"]) * mass_factor
    start = round(cfg.drag.steady_from / (v * dt) / every) * every
    total = round(cfg.drag.distance / (v * dt))
    sim.step(start)
    sim.take_segment_force_sum()
    vel, force, axial, bend, contacts, overlap, bed_ke, shapes = [], [], [], [], [], [], [], []
    for s in range((total - start) // every):
        sim.step(every)
        u = sim.node_velocities().copy()
        x = sim.node_positions()
        vel.append(u)
        shapes.append(x.copy())
        force.append(fsum(sim.take_segment_force_sum()[0], axis=0) / every * (-1.0, 1.0))
        ea, eb = spring_energy(x, fc.k_axial, fc.k_bend, fc.rest_length)
        axial.append(ea)
        bend.append(eb)
        if s % CONTACT_EVERY == 0:
            o = touching(sim.grain_positions(), sim.grain_radii(), x, fc.radius, cfg.bed.length)
            contacts.append(len(o))
            overlap.append(fsum(o) / max(len(o), 1))
            bed_ke.append(sim.kinetic_energy())
    vel, force = np.array(vel), np.array(force)
    rel = vel - np.array([v, 0.0])
    ke = 0.5 * fsum((mass[None, ~kin, None] * rel[:, ~kin] ** 2).reshape(len(rel), -1), axis=1)
    sx, sy = fiber_extents(np.array(shapes), 2.0 * fc.radius)
    return dict(dt=dt, every=every, sample_dt=every * dt, vel=vel, force=force, fiber_ke=ke, axial=np.array(axial),
                bend=np.array(bend), contacts=np.array(contacts), overlap=np.array(overlap), bed_ke=np.array(bed_ke),
                kinematic=kin, crit=chain_critical_step(fc), lam=mean(sx) * mean(sy) / cfg.fiber.length,
                rg=mean(gyration_radius(np.array(shapes))))


def spectrum(series: np.ndarray, sample_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided power spectral density per unit angular frequency of the columns of `series`
    (each mean removed), summed over columns: its integral over omega >= 0 is their variance.
    Angular frequency in 1/sqrt(d/g); Welch's average over 16 segments with a Hann window."""
    series = series.reshape(len(series), -1)
    n = len(series) // 16
    win = np.hanning(n)
    psd = 0.0
    for k in range(16):
        seg = series[k * n:(k + 1) * n]
        seg = (seg - seg.mean(axis=0)) * win[:, None]
        psd = psd + (np.abs(np.fft.rfft(seg, axis=0)) ** 2).sum(axis=1)
    omega = 2.0 * math.pi * np.fft.rfftfreq(n, sample_dt)
    return omega, psd * sample_dt / (16 * math.pi * (win**2).sum())


def mean(x: np.ndarray) -> float:
    """Exactly rounded mean (`warpfiber.exact.fsum`: the same on every CPU)."""
    return float(fsum(np.ravel(x)) / np.size(x))


def band_energy(omega: np.ndarray, psd: np.ndarray, lo: float) -> float:
    """Share of the spectrum's power at angular frequencies above lo."""
    return float(fsum(psd[omega > lo]) / fsum(psd))


QUANTITIES = ("F_d", "F_l", "lambda", "R_g", "fiber_ke", "axial", "bend", "contacts", "overlap", "bed_ke",
              "velocity_above_quarter_top", "lift_above_quarter_top")


def records(out: Path) -> list[dict]:
    """The rows of every jitter-K[-mF][-aF][-sN].json in OUT and below, each with its realisation K."""
    rows = []
    for path in sorted(out.rglob("jitter-*.json")):
        k = int(path.stem.split("-")[1])
        rows += [{"realisation": k, "mass_factor": 1.0, "axial_factor": 1.0, "substeps": 1, **r}
                 for r in json.loads(path.read_text(encoding="utf-8"))]
    return rows


def summary(rows: list[dict]) -> str:
    """Markdown table of `records`: per fiber mass factor, axial factor, chain sub-steps and time
    step, each quantity's mean over the realisations ± its standard error from their spread
    (sample standard deviation / sqrt(n))."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["mass_factor"], row["axial_factor"], row["substeps"], -row["dt"]), []).append(row)
    lines = ["| fiber mass factor | axial factor | chain sub-steps | dt | of the fiber's critical step | n | "
             + " | ".join(QUANTITIES) + " |", "|---" * (len(QUANTITIES) + 6) + "|"]
    for (factor, axial, substeps, _), group in sorted(groups.items()):
        cells = []
        for q in QUANTITIES:
            v = [r.get(q, math.nan) for r in group]  # lambda and R_g: not in the rows of older files
            known = len(v) > 1 and not any(map(math.isnan, v))
            se = statistics.stdev(v) / math.sqrt(len(v)) if known else math.nan
            cells.append(f"{math.fsum(v) / len(v):.4g} ± {se:.2g}")
        lines.append(f"| {factor:g} | {axial:g} | {substeps} | {group[0]['dt']:.4g} | {group[0]['fraction']:.3g} | "
                     f"{len(group)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", help="the bed's config (not with --summary)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--dt", type=float, nargs="+")
    ap.add_argument("--summary", action="store_true",
                    help="only the table over OUT's realisations, and every row into OUT/jitter.csv")
    ap.add_argument("--realisation", type=int, default=0)
    ap.add_argument("--mass-factor", type=float, default=1.0,
                    help="the fiber's inertia times this, its weight kept (a numerical experiment)")
    ap.add_argument("--axial-factor", type=float, default=1.0,
                    help="the fiber's axial springs times this, its bending kept (a numerical experiment)")
    ap.add_argument("--sample", type=float, default=2.259e-4, help="sampling interval (sqrt(d/g))")
    ap.add_argument("--set", action="append", default=[], metavar="section.key=value")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if a.summary:
        rows = records(out)
        with open(out / "jitter.csv", "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
            writer.writeheader()
            order = sorted(rows, key=lambda r: (r["mass_factor"], r["axial_factor"], r["substeps"], -r["dt"],
                                                r["realisation"]))
            writer.writerows(order)
        print(summary(rows))
        return 0
    if not (a.config and a.dt):
        ap.error("the config and --dt are required (unless --summary)")
    out.mkdir(parents=True, exist_ok=True)
    bed_json = out / "bed.json"
    base = load_config(a.config, a.set)
    if not bed_json.exists():
        export.write(bed_json, export.export_prepared(base))
    _, data = export.load(bed_json)
    if a.realisation:  # compare.py's copy of the bed: written, then read back, as compare.py does
        copy = out / f"bed-r{a.realisation}.json"
        if not copy.exists():
            export.write(copy, perturbed(data, a.realisation, 1e-9))
        _, data = export.load(copy)
    rows, spectra = [], []
    for dt in a.dt:
        cfg = load_config(a.config, a.set + [f"time.dt={dt!r}"])
        r = jitter(cfg, data, a.sample, a.mass_factor, a.axial_factor)
        kin, crit = r["kinematic"], r["crit"]
        w_top = 2.0 / crit  # the chain's highest angular frequency (2 / its critical step)
        wv, pv = spectrum(r["vel"][:, ~kin], r["sample_dt"])
        wf, pf = spectrum(r["force"][:, 1], r["sample_dt"])
        f = r["force"]
        n = plan_run(cfg).fiber_substeps  # time.fiber_substeps, "auto" resolved
        row = dict(dt=dt, mass_factor=a.mass_factor, axial_factor=a.axial_factor, substeps=n, fraction=dt / n / crit,
                   F_d=mean(f[:, 0]), F_l=mean(f[:, 1]), fiber_ke=mean(r["fiber_ke"]), axial=mean(r["axial"]),
                   bend=mean(r["bend"]), contacts=mean(r["contacts"]), overlap=mean(r["overlap"]),
                   bed_ke=mean(r["bed_ke"]),
                   velocity_above_quarter_top=band_energy(wv, pv, 0.25 * w_top),
                   lift_above_quarter_top=band_energy(wf, pf, 0.25 * w_top), omega_top=w_top, **{"lambda": r["lam"]},
                   R_g=r["rg"])
        rows.append(row)
        spectra.append((row, wv, pv, wf, pf))
        print(" ".join(f"{k}={v:.4g}" for k, v in row.items()), flush=True)
    tag = (f"{a.realisation}" + (f"-m{a.mass_factor:g}" if a.mass_factor != 1.0 else "")
           + (f"-a{a.axial_factor:g}" if a.axial_factor != 1.0 else "")
           + (f"-s{base.time.fiber_substeps}" if base.time.fiber_substeps != 1 else ""))
    (out / f"jitter-{tag}.json").write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for row, wv, pv, wf, pf in spectra:
        label = f"dt = {row['fraction']:.3g} of the fiber's critical step"
        ax1.loglog(wv[1:], pv[1:], lw=0.8, label=label)
        ax2.loglog(wf[1:], pf[1:], lw=0.8, label=label)
    for ax, title in ((ax1, "free nodes' velocity (x and y)"), (ax2, "lift F_l")):
        ax.axvline(spectra[0][0]["omega_top"], color="k", ls=":", lw=0.8)
        ax.set_xlabel(r"$\omega$ [$\sqrt{g/d}$]")
        ax.set_title(title, fontsize=10)
    ax1.set_ylabel("power spectral density")
    ax1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"jitter-{tag}.png", dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
