"""Preparation (paper, Methodology; SPEC §2): deposit (geometric drop-and-roll, then dynamic
relaxation at full stiffness), trim to L_y, relax; insert the fiber at depth h, remove the grains
it overlaps, relax with the fiber held rigid.

"Relaxed" means static: the supports (floor, plus the fiber once inserted, minus the top wall's
push) carry the weight within prep.weight_tolerance and the mean kinetic energy per grain is below
prep.ke_threshold. Preparation uses Cundall local damping (prep.local_damping), off in the drag.
A prepared bed depends only on Config.bed_key(): it is cached on disk (npz) so a sweep prepares
each bed once.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from .config import Config, bed_cache_path
from .progress import Progress, stop_point
from .scene import (
    critical_steps,
    driven_node,
    fiber_nodes,
    geometric_deposit,
    make_scene,
    physics_from_config,
    remove_overlapping,
)
from .simulation import Simulation, SimulationError


def prep_dt(cfg: Config) -> float:
    """Preparation time step: time.safety x the smallest (damped) critical step of the grain
    contacts (`critical_steps`). The fiber is held rigid (kinematic, infinite mass) during
    preparation, so neither its springs nor its light end nodes count: a grain against it is
    softer than against another grain."""
    crit = critical_steps(cfg)
    return cfg.time.safety * min(crit["grain-grain"], crit["grain-wall"])


@dataclasses.dataclass
class Bed:
    """A relaxed, trimmed bed: positions, radii, solid fraction, top wall height."""

    x: np.ndarray
    r: np.ndarray
    phi: float
    wall_y: float
    key: str
    cached: bool = False


def solid_fraction(x: np.ndarray, r: np.ndarray, box_length: float, height: float) -> float:
    """Area fraction of the grain sections with centres in the bulk band 0.1 L_y < y < 0.9 L_y."""
    lo, hi = 0.1 * height, 0.9 * height
    inside = (x[:, 1] > lo) & (x[:, 1] < hi)
    return float(np.pi * (r[inside] ** 2).sum() / (box_length * (hi - lo)))


def relax(sim: Simulation, cfg: Config, label: str, progress: Progress | None = None, fiber: bool = False) -> float:
    """Step with local damping until static (SPEC §2); returns the simulated time it took."""
    dt = sim.m.physics[0].dt
    n = max(1, int(round(cfg.prep.check_every / dt)))
    mass = 1.0 / sim.m.grain_inv_mass.numpy()[0]
    weight = float(mass.sum() * cfg.gravity.g) + cfg.bed.top_pressure * cfg.bed.length
    sim.take_floor_force_sum()
    sim.take_segment_force_sum()
    t, t_max = 0.0, cfg.prep.max_time
    while True:
        sim.step(n)
        stop_point()
        t += n * dt
        sim.check()
        support = sim.take_floor_force_sum()[0] / n
        if fiber:
            support -= sim.take_segment_force_sum()[0, :, 1].sum() / n
        ke = sim.kinetic_energy() / sim.m.n_grains
        err = support / weight - 1.0  # > 0: the supports carry more than the weight (still decelerating)
        line = f"{label}: t = {t:7.2f}  KE/grain = {ke:.2e}  supports/weight - 1 = {err:+.1e}"
        if ke < cfg.prep.ke_threshold and abs(err) < cfg.prep.weight_tolerance:
            if progress:
                progress.update(line + "  relaxed", force=True)
            return t
        if progress:
            progress.update(line)
        if t >= t_max:
            raise SimulationError(
                f"{label}: not relaxed after prep.max_time = {t_max:g} (KE/grain = {ke:.2e}, "
                f"supports/weight - 1 = {err:+.2e}); raise prep.max_time or prep.local_damping")


def prepare_bed(cfg: Config, device: str, progress: Progress | None = None) -> Bed:
    """Deposited, trimmed and relaxed bed for cfg (from the cache when present)."""
    key = cfg.bed_key()
    path = bed_cache_path(key)
    if path.exists():
        z = np.load(path)
        return Bed(z["x"], z["r"], float(z["phi"]), float(z["wall_y"]), key, cached=True)
    dt = prep_dt(cfg)
    physics = physics_from_config(cfg, dt, local_damping=cfg.prep.local_damping)
    # geometric deposit with its surface a grain diameter above L_y everywhere, then dynamics
    x, r = geometric_deposit(cfg, cfg.bed.height + 1.0 + cfg.bed.polydispersity)
    sim = Simulation(make_scene(cfg, x, r, bed_top=float((x[:, 1] + r).max()) + 2.0), physics, device=device)
    relax(sim, cfg, f"deposit ({len(r)} grains)", progress)
    x = sim.grain_positions()
    keep = x[:, 1] + r <= cfg.bed.height
    if keep.sum() == len(r):
        raise SimulationError(
            f"bed.height: the deposit ({(x[:, 1] + r).max():.1f} d) is lower than bed.height = {cfg.bed.height:g}")
    x, r = x[keep], r[keep]
    sim = Simulation(make_scene(cfg, x, r), physics, device=device)
    relax(sim, cfg, f"trimmed bed ({len(r)} grains)", progress)
    x = sim.grain_positions()
    wall_y = float(sim.d.wall_y.numpy()[0])
    bed = Bed(x, r, solid_fraction(x, r, cfg.bed.length, cfg.bed.height), wall_y, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # per process: concurrent runs never clash
    np.savez(tmp, x=bed.x, r=bed.r, phi=bed.phi, wall_y=bed.wall_y, config=cfg.to_toml())
    os.replace(tmp, path)
    return bed


@dataclasses.dataclass
class Prepared:
    """A simulation ready for the drag: bed relaxed around the rigid fiber."""

    sim: Simulation
    bed: Bed
    n_removed: int
    prep_seconds: float


def fiber_centre(cfg: Config) -> tuple[float, float]:
    """Initial centre (middle node) of the fiber: x = L_x / 4, depth h below the surface L_y."""
    return 0.25 * cfg.bed.length, cfg.bed.height - cfg.fiber.depth


def prepare_run(cfg: Config, device: str, progress: Progress | None = None) -> Prepared:
    """Bed (cached), fiber insertion, removal of overlapping grains, rigid-fiber relaxation."""
    t0 = time.perf_counter()
    bed = prepare_bed(cfg, device, progress)
    if progress:
        progress.note(f"bed {'from cache' if bed.cached else 'prepared'}: {len(bed.r)} grains, phi = {bed.phi:.3f}")
    nodes = fiber_nodes(cfg, fiber_centre(cfg))
    r_f = 0.5 * (cfg.fiber.disk_diameter if cfg.fiber.kind == "disk" else cfg.fiber.diameter)
    keep = remove_overlapping(bed.x, bed.r, nodes, r_f, cfg.bed.length)
    scene = make_scene(cfg, bed.x[keep], bed.r[keep], nodes, kinematic=np.ones(len(nodes), np.int32))
    if cfg.bed.top_pressure > 0:
        scene.wall_y = bed.wall_y
    sim = Simulation(scene, physics_from_config(cfg, prep_dt(cfg), local_damping=cfg.prep.local_damping),
                     device=device)
    relax(sim, cfg, "fiber inserted (held rigid)", progress, fiber=True)
    return Prepared(sim, bed, int((~keep).sum()), time.perf_counter() - t0)


def drag_kinematics(cfg: Config, n_nodes: int) -> np.ndarray:
    """Kinematic flags for the drag: the middle node (flexible fiber) or every node (rigid, disk)."""
    kin = np.zeros(n_nodes, np.int32)
    if cfg.fiber.rigid or cfg.fiber.kind == "disk":
        kin[:] = 1
    else:
        kin[driven_node(cfg)] = 1
    return kin
