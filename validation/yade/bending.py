"""How stiff each code's discretised fiber is, statically, for the same E_f I_f (issue 22).

    python validation/yade/bending.py --out OUT

warpfiber bends the fiber with a three-node angle spring k_b = E_f I_f / l_f at each interior
node (SPEC §2); YADE bends a GridNode / GridConnection chain through node rotations: k_r =
E_f I_f / l_f on the relative rotation of the two nodes of a connection and a shear spring
k_s = 12 E_f I_f / l_f^3 between them (`yade_run.py`'s fiber, run here in its `beam` mode). Both
codes run the same quasi-static cases (no grains, warpfiber's one grain parked far away; gravity
off; Cundall's local damping, stepped until no node moves), with the fibers of the YADE bed
(validation/yade/bed.toml: 8 segments, E_f = 3e4) and of the reference case's discretisation
(configs/reference.toml: 40 segments, with the bed's E_f: a static shape depends on the load
through q / E_f only):

1. cantilever, tip load F, small deflection: warpfiber clamped by nodes 0 and 1 (kinematic),
   which puts a full hinge at node 1: its chain is the beam clamped at the middle of segment 0,
   L = (M + 1/2) l_f (M = N - 1 free segments), to O(1/M^2); YADE clamped by node 0 (position
   and rotation: the beam of N l_f) and by nodes 0 and 1 (the beam of M l_f). No YADE clamp is
   warpfiber's beam exactly: case 2 is the clean comparison;
2. the drag's loading: the fiber held at its middle node (position fixed, rotation free), a
   uniform transverse load q per length lumped on the nodes as their masses are (q l_f, q l_f / 2
   at the ends), small deflection: end deflection against q (L/2)^4 / (8 E I);
3. the same with large loads Q = q (L/2)^3 / (E I) (the ends deflect 0.3-0.5 L/2, a U as in
   the drag): the width of the fiber across the load (node span; the drag's S_y), the
   lambda-like S_x S_y / L_f of its envelope and R_g, code against code.

Writes OUT/table.md, OUT/shapes.png (case 3) and OUT/summary.json; OUT/cases.json and
OUT/yade.npz are YADE's input and output.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare import yade_command  # noqa: E402  (this folder's YADE command line)

from warpfiber.analysis import fiber_extents, gyration_radius  # noqa: E402
from warpfiber.config import Config, load_config  # noqa: E402
from warpfiber.plan import chain_critical_step  # noqa: E402
from warpfiber.scene import fiber_constants, fiber_nodes, make_scene, physics_from_config  # noqa: E402
from warpfiber.simulation import Simulation  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
# the fibers compared: (name, config, overrides); fiber.angle = 0 lays them along x
FIBERS = (("bed", ROOT / "validation" / "yade" / "bed.toml", []),
          ("reference", ROOT / "configs" / "reference.toml", ["contact.young=1e5", "fiber.eta=0.3"]))
SMALL = 1e-3  # small-deflection loads: deflection ~1e-3 of the beam's length (nonlinearity ~1e-6)
LARGE_Q = (3.0, 5.0)  # case 3's loads q (L/2)^3 / (E I): end deflection ~0.35 and ~0.5 of L/2
LOCAL_DAMPING = 0.7  # Cundall's local damping of both codes (the static answer does not depend on it)
# dt / warpfiber's chain_critical_step (4e-3 here); YADE's node rotations (inertia 2/5 m r_f^2 per
# half segment) have a critical step of the same order (~3e-3), so dt stays well below both
SAFETY = 0.25
TOL = 1e-7  # converged when no node moves faster than TOL x (the case's deflection scale) x omega_1
CHUNK = 2000  # warpfiber steps between convergence checks (yade_run.py's BEAM_CHUNK is the same)
MAX_STEPS = 4_000_000


@dataclass(frozen=True)
class Fiber:
    """A fiber of the comparison: its config, constants and straight nodes along x."""

    name: str
    cfg: Config
    n_seg: int
    l_f: float
    EI: float
    nodes: np.ndarray  # (n_seg + 1, 2)
    dt: float
    omega_1: float  # first bending frequency of the half fiber as a cantilever [sqrt(g/d)]


def make_fiber(name: str, path: Path, overrides: list[str]) -> Fiber:
    cfg = load_config(path, overrides + ["fiber.angle=0"])
    fc = fiber_constants(cfg)
    length = fc.n_seg * fc.rest_length
    centre = (0.5 * cfg.bed.length, length + 10.0)  # far above YADE's floor box and any wrap
    EI = fc.E_f * math.pi * cfg.fiber.diameter**4 / 64.0
    rho_a = cfg.bed.density * math.pi * cfg.fiber.diameter**2 / 4.0
    omega_1 = 1.875**2 / (0.5 * length) ** 2 * math.sqrt(EI / rho_a)
    return Fiber(name, cfg, fc.n_seg, fc.rest_length, EI, fiber_nodes(cfg, centre), SAFETY * chain_critical_step(fc),
                 omega_1)


@dataclass(frozen=True)
class Case:
    """One quasi-static load case: node forces and each code's holds."""

    name: str  # "cantilever" (YADE clamped at node 0), "cantilever-01" (at nodes 0, 1) or "middle"
    Q: float  # middle: the load q (L/2)^3 / (E I); cantilever: F (N l_f)^2 / (E I)
    fiber: Fiber
    force: np.ndarray  # (n_nodes, 2) constant node forces
    kinematic: np.ndarray  # warpfiber: 1 = node held in place
    hold: list[str]  # YADE: "clamp" | "pin" | "free" per node (yade_run.py HOLD_DOFS)
    scale: float  # the deflection it produces [d]

    @property
    def small(self) -> bool:
        return self.Q < 1.0

    @property
    def tol(self) -> float:
        """Static when no node moves faster than this: what is left of the motion is ~tol / omega_1."""
        return TOL * self.scale * self.fiber.omega_1

    @property
    def label(self) -> str:
        return self.name if self.name != "middle" else f"middle, Q = {self.Q:g}"


HOLDS = {"cantilever": {"warpfiber": "nodes 0, 1 kinematic", "YADE": "node 0 clamped"},
         "cantilever-01": {"YADE": "nodes 0, 1 clamped"},  # warpfiber's clamp is the same in both
         "middle": {"warpfiber": "middle node kinematic", "YADE": "middle node pinned"}}


def tip_load(n_nodes: int, force: float) -> np.ndarray:
    f = np.zeros((n_nodes, 2))
    f[-1, 1] = -force
    return f


def uniform_load(n_nodes: int, q: float, l_f: float) -> np.ndarray:
    """q per length along -y, lumped as the node masses: q l_f per node, q l_f / 2 at the ends."""
    f = np.zeros((n_nodes, 2))
    f[:, 1] = -q * l_f
    f[[0, -1], 1] *= 0.5
    return f


def cases(fib: Fiber) -> list[Case]:
    n = fib.n_seg + 1
    mid = fib.n_seg // 2
    half = mid * fib.l_f
    free = ["free"] * n
    kin01 = np.zeros(n, np.int32)
    kin01[:2] = 1
    kin_mid = np.zeros(n, np.int32)
    kin_mid[mid] = 1
    pin = list(free)
    pin[mid] = "pin"
    length = fib.n_seg * fib.l_f
    f_tip = tip_load(n, 3.0 * SMALL * fib.EI / length**2)
    out = [Case(name, 3.0 * SMALL, fib, f_tip, kin01, hold, SMALL * length)
           for name, hold in (("cantilever", ["clamp"] + free[1:]), ("cantilever-01", ["clamp"] * 2 + free[2:]))]
    for q in (8.0 * SMALL,) + LARGE_Q:
        load = uniform_load(n, q * fib.EI / half**3, fib.l_f)
        out.append(Case("middle", q, fib, load, kin_mid, pin, min(q / 8.0, 0.5) * half))
    return out


# ----------------------------------------------------------------------------- the two codes
def warpfiber_static(case: Case) -> tuple[np.ndarray, int]:
    """warpfiber's static shape under the case's node forces (node_f_ext), its held nodes
    kinematic, one grain parked far below the fiber, gravity off: (nodes, steps)."""
    fib = case.fiber
    cfg = fib.cfg
    grain = np.array([[0.5 * cfg.bed.length, 1.0]])
    scene = make_scene(cfg, grain, np.array([0.5]), fib.nodes, kinematic=case.kinematic)
    physics = replace(physics_from_config(cfg, fib.dt, LOCAL_DAMPING), gravity=(0.0, 0.0))
    sim = Simulation(scene, physics, device="cpu")
    sim.d.node_f_ext.assign(case.force[None])
    steps = 0
    while steps < MAX_STEPS:
        sim.step(CHUNK)
        steps += CHUNK
        speed = float(np.abs(sim.node_velocities()).max())
        if not math.isfinite(speed):
            raise RuntimeError(f"warpfiber: {fib.name} {case.label} blew up")
        if speed < case.tol:
            return sim.node_positions(), steps
    raise RuntimeError(f"warpfiber: {fib.name} {case.label} not static after {MAX_STEPS} steps")


def yade_case(case: Case) -> dict:
    """The case as yade_run.py's beam mode reads it: a bed dict without grains, gravity 0."""
    fib, cfg = case.fiber, case.fiber.cfg
    c = cfg.contact
    return dict(box_length=cfg.bed.length, bed_height=2.0 * float(fib.nodes[:, 1].max()), grain_density=cfg.bed.density,
                grain_x=[], grain_r=[], node_x=fib.nodes.tolist(), fiber_radius=0.5 * cfg.fiber.diameter,
                E_f=cfg.fiber.eta * c.young, young=c.young, kt_ratio=c.tangential_ratio, damping_ratio=c.damping_ratio,
                mu_grain=c.friction, mu_fiber=cfg.fiber.friction, gravity=0.0, dt=fib.dt, hold=case.hold,
                node_force=case.force.tolist(), local_damping=LOCAL_DAMPING,
                tol=case.tol, max_steps=MAX_STEPS)


def run_yade(all_cases: list[Case], out: Path) -> subprocess.Popen:
    path = out / "cases.json"
    path.write_text(json.dumps({"cases": [yade_case(c) for c in all_cases]}))
    with open(out / "yade.log", "w") as log:  # the child keeps its own descriptor
        return subprocess.Popen(yade_command(1, path, out / "yade.npz", "beam"), stdout=log,
                                stderr=subprocess.STDOUT)


# ----------------------------------------------------------------------------- beam theory
def hinge_chain_tip(forces: np.ndarray, stiffness: np.ndarray, l_f: float) -> float:
    """Tip deflection of a chain of rigid links l_f joined by rotational springs, small
    deflection: joint i (i = 0 .. M-1, at x_i = i l_f) carries M_i = sum_{j>i} P_j (j - i) l_f
    of the transverse node forces P_j (j = 1 .. M) and turns by M_i / K_i, which moves the tip
    by (M_i / K_i)(M - i) l_f."""
    m = len(stiffness)
    moment = [math.fsum(forces[j - 1] * (j - i) * l_f for j in range(i + 1, m + 1)) for i in range(m)]
    return math.fsum(moment[i] / stiffness[i] * (m - i) * l_f for i in range(m))


def beam_point_loads(forces: np.ndarray, l_f: float, EI: float) -> float:
    """Tip deflection of a continuous cantilever (Euler-Bernoulli) under point loads P_j at
    x_j = j l_f, j = 1 .. M: sum P_j x_j^2 (3 L - x_j) / (6 E I). YADE's connection (k_r = E I / l,
    k_s = 12 E I / l^3 with lever arms l / 2) is the cubic beam element, exact for node loads."""
    m = len(forces)
    x = l_f * np.arange(1, m + 1)
    return math.fsum(forces * x * x * (3.0 * m * l_f - x) / (6.0 * EI))


def predictions(case: Case) -> dict:
    """Small-deflection tip / end deflections [d] per code: (its discrete answer, beam theory of
    the continuous beam it stands for, that formula). warpfiber: the hinge chain; YADE: the
    continuous beam under the node loads (its elements are exact for them)."""
    fib = case.fiber
    k_b = fib.EI / fib.l_f
    p = -case.force[:, 1]
    if case.name != "middle":  # cantilever; warpfiber: nodes 0, 1 held, M = N - 1 free segments
        f, m = p[-1], fib.n_seg - 1
        free = fib.n_seg if case.hold[1] == "free" else m  # YADE's free segments: clamp at node 0, or 0 and 1
        # warpfiber's first hinge (node 1) lumps the curvature of [x_1 - l_f/2, x_1 + l_f/2]: its
        # chain is the beam clamped at the middle of segment 0, L = (M + 1/2) l_f, to O(1/M^2)
        return {"warpfiber": (hinge_chain_tip(p[2:], np.full(m, k_b), fib.l_f),
                              f * ((m + 0.5) * fib.l_f) ** 3 / (3.0 * fib.EI), "F L³/3EI, L = (M + ½) l_f"),
                "YADE": (f * (free * fib.l_f) ** 3 / (3.0 * fib.EI),) * 2
                + (f"F L³/3EI, L = {'N' if free == fib.n_seg else 'M'} l_f",)}
    mid = fib.n_seg // 2
    half = p[mid + 1:]  # the right half's node loads, j = 1 .. M
    k = np.full(mid, k_b)
    k[0] = 2.0 * k_b  # the middle joint turns by twice a half's slope: 2 k_b per half
    q = p[mid + 1] / fib.l_f
    theory = q * (mid * fib.l_f) ** 4 / (8.0 * fib.EI)
    return {"warpfiber": (hinge_chain_tip(half, k, fib.l_f), theory, "q (L/2)⁴/8EI"),
            "YADE": (beam_point_loads(half, fib.l_f, fib.EI), theory, "q (L/2)⁴/8EI")}


def deflection(case: Case, nodes: np.ndarray) -> float:
    """The tip's (cantilever) or the mean of both ends' (middle-held) deflection along -y [d]."""
    d = case.fiber.nodes[:, 1] - nodes[:, 1]
    return float(d[-1]) if case.name != "middle" else 0.5 * float(d[0] + d[-1])


def shape(case: Case, nodes: np.ndarray) -> dict:
    """Case 3's measures, as warpfiber's analysis takes them from a drag (SPEC §3): the width
    across the load (node span in x, the drag's S_y less d_f), lambda = S_x S_y / L_f of the
    envelope, R_g over the nodes; all in d."""
    d_f, length = case.fiber.cfg.fiber.diameter, case.fiber.cfg.fiber.length
    sx, sy = fiber_extents(nodes, d_f)
    return dict(end=deflection(case, nodes), width=float(sx - d_f), lam=float(sx * sy / length),
                Rg=float(gyration_radius(nodes)))


# ----------------------------------------------------------------------------- report
def table(rows: list[dict]) -> str:
    lines = ["Small deflection, tip / end deflection [d] (Δ: code / its discrete formula − 1; N segments, "
             "M = N − 1 beyond warpfiber's clamp, L/2 = (N/2) l_f):", "",
             "| fiber | case | code | measured | discrete formula | Δ [%] | beam theory | "
             "code / beam theory − 1 [%] |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "pred" not in r:
            continue
        for code, hold in r["holds"].items():
            meas, (disc, cont, note) = r[code]["end"], r["pred"][code]
            lines.append(f"| {r['fiber']} (N = {r['n_seg']}) | {r['case']} | {code}: {hold} | "
                         f"{meas:.6e} | "
                         f"{disc:.6e} | {100 * (meas / disc - 1):+.3f} | {cont:.6e} ({note}) | "
                         f"{100 * (meas / cont - 1):+.2f} |")
    lines += ["", "Large deflection, the fiber held at its middle node, uniform load Q = q (L/2)^3 / (E I) "
              "(Δ = YADE / warpfiber − 1):", "",
              "| fiber | Q | end defl. / (L/2) wf | YADE | width wf [d] | YADE | Δ width [%] | λ wf | YADE | "
              "Δ λ [%] | R_g wf | YADE | Δ R_g [%] |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "pred" in r:
            continue
        w, y, half = r["warpfiber"], r["YADE"], r["half"]
        cells = [f"{w['end'] / half:.4f}", f"{y['end'] / half:.4f}"]
        for k in ("width", "lam", "Rg"):
            cells += [f"{w[k]:.4f}", f"{y[k]:.4f}", f"{100 * (y[k] / w[k] - 1):+.2f}"]
        lines.append(f"| {r['fiber']} (N = {r['n_seg']}) | {r['Q']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(shapes: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(shapes), figsize=(6.0 * len(shapes), 3.0), squeeze=False)
    style = {"warpfiber": dict(color="C0", marker="o", ms=3, lw=1.2),
             "YADE": dict(color="C1", marker="x", ms=4, lw=0.8, ls="--")}
    for ax, (name, curves) in zip(axes[0], shapes.items()):
        for q, code, nodes, ref in curves:
            half = 0.5 * (ref[-1, 0] - ref[0, 0])
            c = ref[len(ref) // 2]
            ax.plot((nodes[:, 0] - c[0]) / half, (nodes[:, 1] - c[1]) / half, label=f"{code}, Q = {q:g}", **style[code])
        ax.set_title(f"{name} fiber ({len(ref) - 1} segments): middle node held, uniform load along −y", fontsize=9)
        ax.set_xlabel("x / (L/2)")
        ax.set_ylabel("y / (L/2)")
        ax.set_aspect("equal")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fibers = [make_fiber(*f) for f in FIBERS]
    all_cases = [c for f in fibers for c in cases(f)]
    yade = run_yade(all_cases, out)  # beside warpfiber: two cores
    wf, done = [], {}
    for c in all_cases:  # the two cantilevers are one warpfiber case (its clamp is nodes 0, 1 in both)
        key = (c.fiber.name, c.kinematic.tobytes(), c.force.tobytes())
        if key not in done:
            done[key] = warpfiber_static(c)
            print(f"warpfiber: {c.fiber.name} {c.label}: static after {done[key][1]} steps", flush=True)
        wf.append(done[key][0])
    if yade.wait() != 0:
        print(f"bending: YADE failed (exit {yade.returncode}); see {out / 'yade.log'}", file=sys.stderr)
        return 1
    z = np.load(out / "yade.npz")
    rows, shapes = [], {}
    for k, (c, wf_nodes) in enumerate(zip(all_cases, wf)):
        yd_nodes = z[f"nodes_{k}"]
        if not float(z[f"speed_{k}"]) < c.tol:
            print(f"bending: YADE's {c.fiber.name} {c.label} did not converge", file=sys.stderr)
            return 1
        half = c.fiber.n_seg // 2 * c.fiber.l_f
        r = dict(fiber=c.fiber.name, n_seg=c.fiber.n_seg, case=c.label, Q=c.Q, half=half,
                 yade_steps=int(z[f"steps_{k}"]), warpfiber=shape(c, wf_nodes), YADE=shape(c, yd_nodes))
        if c.small:
            r.update(pred=predictions(c), holds=HOLDS[c.name])
        else:
            shapes.setdefault(c.fiber.name, []).extend([(c.Q, "warpfiber", wf_nodes, c.fiber.nodes),
                                                        (c.Q, "YADE", yd_nodes, c.fiber.nodes)])
        rows.append(r)
    text = table(rows)
    (out / "table.md").write_text(text)
    (out / "summary.json").write_text(json.dumps(rows, indent=1))
    plot(shapes, out / "shapes.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
