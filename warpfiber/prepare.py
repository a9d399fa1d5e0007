"""Preparation (paper, Methodology; SPEC §2): deposit (geometric drop-and-roll, or a random cloud
falling under gravity: prep.deposit; then dynamic relaxation at full stiffness), trim to L_y,
relax; insert the fiber at depth h, remove the grains it overlaps, relax with the fiber held rigid.

"Relaxed" means static: the supports (floor, plus the fiber once inserted, minus the top wall's
push) carry the weight within prep.weight_tolerance and the mean kinetic energy per grain is below
prep.ke_threshold. Preparation uses Cundall local damping (prep.local_damping), off in the drag.
A prepared bed depends only on Config.bed_key(): it is cached on disk (npz) so a sweep prepares
each bed once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os

import numpy as np

from .config import Config, bed_cache_path
from .exact import fsum
from .progress import Progress, stop_point
from .plan import relax_steps, time_steps
from .scene import (
    driven_node, fiber_nodes, geometric_deposit, make_scene, physics_from_config, random_cloud, remove_overlapping,
    surface_low,
)
from .model import Physics, Scene
from .simulation import Simulation, SimulationError, Staged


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
    return math.pi * fsum(r[inside] * r[inside]) / (box_length * (hi - lo))


class Relaxation:
    """The relaxation of one world of a simulation, judged every `steps` steps: static once the
    supports (floor, plus the fiber with `fiber`, minus the top wall's load) carry the weight
    within prep.weight_tolerance and the mean kinetic energy per grain is below prep.ke_threshold."""

    def __init__(self, sim: Simulation, cfg: Config, label: str, steps: int, world: int = 0, fiber: bool = False,
                 progress: Progress | None = None):
        self.sim, self.cfg, self.label, self.steps, self.world, self.fiber = sim, cfg, label, steps, world, fiber
        self.progress = progress
        self.dt = sim.m.physics[world].dt
        self.weight = fsum(sim.grain_masses(world)) * cfg.gravity.g + cfg.bed.top_pressure * cfg.bed.length
        self.t = 0.0
        sim.clear_force_sums([world])

    def check(self, staged: Staged | None = None) -> bool:
        """After `steps` more steps: whether the world is static, judged on `staged` (staged with
        motion, this world's sums taken: `Simulation.stage`), else on the state now; raises
        SimulationError past prep.max_time."""
        sim, w, n = self.sim, self.world, self.steps
        if staged is None:
            staged = sim.stage([w], motion=True)()
        self.t += n * self.dt
        support = staged.floor_force_sum(w) / n
        if self.fiber:
            support -= fsum(staged.segment_force_sum(w)[:, 1]) / n
        ke = staged.kinetic_energy(w) / sim.m.grain_counts[w]
        err = support / self.weight - 1.0  # > 0: the supports carry more than the weight (still decelerating)
        line = f"{self.label}: t = {self.t:7.2f}  KE/grain = {ke:.2e}  supports/weight - 1 = {err:+.1e}"
        if ke < self.cfg.prep.ke_threshold and abs(err) < self.cfg.prep.weight_tolerance:
            if self.progress:
                self.progress.update(line + "  relaxed", force=True)
            return True
        if self.progress:
            self.progress.update(line)
        if self.t >= self.cfg.prep.max_time:
            raise SimulationError(
                f"{self.label}: not relaxed after prep.max_time = {self.cfg.prep.max_time:g} (KE/grain = {ke:.2e}, "
                f"supports/weight - 1 = {err:+.2e}); raise prep.max_time or prep.local_damping")
        return False


def relax(sim: Simulation, cfg: Config, label: str, progress: Progress | None = None, fiber: bool = False) -> float:
    """Step a one-world simulation with local damping until static (`Relaxation`); returns the
    simulated time it took."""
    return relax_worlds(sim, [cfg], [label], progress, fiber)[0]


def relax_worlds(sim: Simulation, cfgs: list[Config], labels: list[str], progress: Progress | None = None,
                 fiber: bool = False) -> list[float]:
    """Step the worlds of a simulation (world w with cfgs[w]) with local damping until each is
    static (`Relaxation`, each judged at its own checks), each held still from then on while
    others step on, so that each ends as it would alone. Returns the simulated time each took. Raises
    SimulationError if a world's state becomes invalid."""
    rel = [Relaxation(sim, c, label, relax_steps(c, sim.m.physics[w].dt), world=w, fiber=fiber, progress=progress)
           for w, (c, label) in enumerate(zip(cfgs, labels))]
    due = [r.steps for r in rel]  # each world's own step count at its next check
    going = list(range(len(rel)))
    while going:
        sim.step(min(due[w] - sim.world_step(w) for w in going))
        stop_point()
        now = [w for w in going if sim.world_step(w) == due[w]]
        staged = sim.stage(now, motion=True)()
        sim.check(staged)
        for w in now:
            if rel[w].check(staged):
                going.remove(w)
                if going:
                    sim.hold(w)
            else:
                due[w] += rel[w].steps
    return [r.t for r in rel]


def prepare_bed(cfg: Config, device: str, progress: Progress | None = None) -> Bed:
    """Deposited, trimmed and relaxed bed for cfg (from the cache when present)."""
    return prepare_beds([cfg], device, progress)[0]


def prepare_beds(cfgs: list[Config], device: str, progress: Progress | None = None) -> list[Bed]:
    """The bed of each config (`Config.bed_key`; from the cache when present): the distinct beds
    not cached yet deposited, trimmed and relaxed together as the worlds of one simulation, each
    as it would be alone, then cached."""
    keys = [c.bed_key() for c in cfgs]
    beds = {}
    for key in keys:
        path = bed_cache_path(key)
        if key not in beds and path.exists():
            z = np.load(path)
            beds[key] = Bed(z["x"], z["r"], float(z["phi"]), float(z["wall_y"]), key, cached=True)
    todo = list({k: c for k, c in zip(keys, cfgs) if k not in beds}.values())
    if todo:
        for bed in _new_beds(todo, device, progress):
            beds[bed.key] = bed
    return [beds[k] for k in keys]


def _new_beds(cfgs: list[Config], device: str, progress: Progress | None) -> list[Bed]:
    """Deposit, trim and relax the beds of cfgs (distinct bed keys) together; cache each. One
    launch a step whatever the number of beds (`multi_step=False`; the CPU's only way): on CUDA
    the launch of several steps that one world would get is other compiled code, and a bed
    deposited alone by it came out another bed than in a batch (docs/study/README.md), where a
    bed's preparation must not depend on the beds beside it."""
    # a bed alone (its fiber parked): the fiber's settings, its sub-steps too, are not the bed's
    physics = [physics_from_config(c, time_steps(c).prep, local_damping=c.prep.local_damping, fiber_substeps=1)
               for c in cfgs]
    # a deposit with its surface a grain diameter above L_y everywhere: placed geometrically, or
    # fallen from a cloud under gravity; then dynamics until static
    scenes, settling, radii = [], [], []
    for c, p in zip(cfgs, physics):
        top = c.bed.height + 1.0 + c.bed.polydispersity
        x, r = geometric_deposit(c, top) if c.prep.deposit == "geometric" else random_cloud(c, top)
        scenes.append(make_scene(c, x, r, bed_top=float((x[:, 1] + r).max()) + 2.0))
        settling.append(p if c.prep.deposit_friction is None else dataclasses.replace(p, mu_grain=c.prep.deposit_friction))
        radii.append(r)
    # the progress lines of several beds named by their number
    name = [f" {w + 1}/{len(cfgs)}" if len(cfgs) > 1 else "" for w in range(len(cfgs))]
    sim = Simulation(scenes, settling, device=device, multi_step=False)
    relax_worlds(sim, cfgs, [f"deposit{name[w]} ({len(r)} grains)" for w, r in enumerate(radii)], progress)
    scenes = []
    for w, (c, r) in enumerate(zip(cfgs, radii)):
        x = sim.grain_positions(w)
        low = surface_low(x, r, c.bed.length)
        if low < c.bed.height:
            raise SimulationError(f"prep.deposit = {c.prep.deposit!r}: the deposit's surface dips to "
                                  f"{low:.2f} d, below bed.height = {c.bed.height:g}")
        keep = x[:, 1] + r <= c.bed.height
        if keep.sum() == len(r):
            raise SimulationError(
                f"bed.height: the deposit ({(x[:, 1] + r).max():.1f} d) is lower than bed.height = {c.bed.height:g}")
        scenes.append(make_scene(c, x[keep], r[keep]))
        radii[w] = r[keep]
    sim = Simulation(scenes, physics, device=device, multi_step=False)
    relax_worlds(sim, cfgs, [f"trimmed bed{name[w]} ({len(r)} grains)" for w, r in enumerate(radii)], progress)
    wall = sim.d.wall_y.numpy()
    beds = []
    for w, (c, r) in enumerate(zip(cfgs, radii)):
        x = sim.grain_positions(w)
        bed = Bed(x, r, solid_fraction(x, r, c.bed.length, c.bed.height), float(wall[w]), c.bed_key())
        path = bed_cache_path(bed.key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # per process: concurrent runs never clash
        np.savez(tmp, x=bed.x, r=bed.r, phi=bed.phi, wall_y=bed.wall_y, config=c.to_toml())
        os.replace(tmp, path)
        beds.append(bed)
    return beds


def fiber_centre(cfg: Config) -> tuple[float, float]:
    """Initial centre (middle node) of the fiber: x = L_x / 4, depth h below the surface L_y."""
    return 0.25 * cfg.bed.length, cfg.bed.height - cfg.fiber.depth


def insert_fiber(cfg: Config, bed: Bed) -> tuple:
    """(scene, n_removed): the bed with the straight fiber at depth h, its overlapping grains
    removed, every node kinematic (the fiber held rigid for the relaxation)."""
    nodes = fiber_nodes(cfg, fiber_centre(cfg))
    r_f = 0.5 * (cfg.fiber.disk_diameter if cfg.fiber.kind == "disk" else cfg.fiber.diameter)
    keep = remove_overlapping(bed.x, bed.r, nodes, r_f, cfg.bed.length)
    scene = make_scene(cfg, bed.x[keep], bed.r[keep], nodes, kinematic=np.ones(len(nodes), np.int32))
    if cfg.bed.top_pressure > 0:
        scene.wall_y = bed.wall_y
    return scene, int((~keep).sum())


def relaxation_key(scene: Scene, physics: Physics, cfg: Config) -> str:
    """What the relaxation of a bed with its fiber inserted and held rigid (`insert_fiber`,
    `Relaxation`) depends on: the whole scene (grains, nodes and their masses, the fiber's radius
    and rest length, the wall), the preparation's constants and criteria, but not the chain's
    springs (k_axial, k_bend) nor their sub-steps: with every node kinematic those move nothing,
    so runs that differ only in the fiber's stiffness relax bitwise alike (a test checks it) and a
    batch relaxes one of them for all."""
    h = hashlib.sha256()
    for f in dataclasses.fields(scene):
        if f.name not in ("k_axial", "k_bend"):
            v = getattr(scene, f.name)
            h.update(f.name.encode() + (np.ascontiguousarray(v).tobytes() if isinstance(v, np.ndarray) else
                                        repr(v).encode()))
    h.update(repr((dataclasses.replace(physics, fiber_substeps=1), cfg.prep)).encode())
    return h.hexdigest()


def prepare_run(cfg: Config, device: str, progress: Progress | None = None) -> tuple[Simulation, Bed, int]:
    """(sim, bed, n_removed): one run's preparation alone, as a batch does it for each of its
    worlds: the (cached) bed, the fiber inserted, relaxed with the fiber held rigid."""
    from .plan import plan_run

    bed = prepare_bed(cfg, device, progress)
    scene, n_removed = insert_fiber(cfg, bed)
    sim = Simulation(scene, plan_run(cfg).prep_physics(), device=device)
    relax(sim, cfg, "fiber inserted (held rigid)", progress, fiber=True)
    return sim, bed, n_removed


def drag_kinematics(cfg: Config, n_nodes: int) -> np.ndarray:
    """Kinematic flags for the drag: the middle node (flexible fiber) or every node (rigid, disk)."""
    kin = np.zeros(n_nodes, np.int32)
    if cfg.fiber.rigid or cfg.fiber.kind == "disk":
        kin[:] = 1
    else:
        kin[driven_node(cfg)] = 1
    return kin
