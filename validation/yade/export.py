"""Export a bed prepared by warpfiber (grains, the inserted fiber or disk, the floor, dt and every
model constant) into a JSON file that `yade_run.py` builds its YADE scene from, and that
`compare.py` builds warpfiber's simulation from, so that both codes start from exactly the same
state.

    python validation/yade/export.py validation/yade/bed.toml --out bed.json [--set key=value ...]

The state exported is the end of warpfiber's preparation (`warpfiber.prepare.prepare_run`, as a
run's start does): grain positions and radii, fiber node positions (a disk, `fiber.kind = "disk"`:
its two coincident nodes at the centre; the file's `kind` and `disk_diameter` D [d] say so).
Velocities and the tangential contact histories are not exported: both codes start from rest
with no tangential history, since YADE rebuilds its contacts from the positions (its shear forces
cannot be seeded from warpfiber's scalar histories without an extra mapping).
Units are warpfiber's (SPEC §1: d, m, g = 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from warpfiber.config import Config, load_config, load_config_text
from warpfiber.prepare import drag_kinematics, prepare_run
from warpfiber.plan import plan_run
from warpfiber.scene import make_scene
from warpfiber.simulation import Simulation

FORMAT = "warpfiber-yade-bed/1"


def check_supported(cfg: Config) -> None:
    """Raise ValueError naming the key for what the YADE model of `yade_run.py` does not cover."""
    if cfg.fiber.kind == "fiber" and cfg.fiber.rigid:
        raise ValueError("fiber.rigid: the YADE harness models the flexible fiber and the disk, not a rigid fiber")
    if cfg.contact.gamma is not None:
        raise ValueError("contact.gamma: YADE's FrictViscoMat damps with a ratio of critical "
                         "(betan); use contact.damping_ratio")
    if cfg.bed.top_pressure > 0:
        raise ValueError("bed.top_pressure: the YADE harness has a free surface only")


def bed_data(cfg: Config, sim: Simulation, phi: float) -> dict:
    """The JSON-ready description of the state of sim (one world) and of cfg's model, with the
    drag's time step and output intervals (floats are written by repr, so they read back exact)."""
    check_supported(cfg)
    plan = plan_run(cfg)  # the time step, the fiber's constants, the output intervals (one rule)
    fc = plan.fiber
    grain_x, node_x = sim.grain_positions(), sim.node_positions()
    c, f = cfg.contact, cfg.fiber
    disk = f.kind == "disk"
    return {
        "format": FORMAT,
        "config": cfg.to_toml(),
        "box_length": cfg.bed.length,
        "bed_height": cfg.bed.height,
        "grain_density": cfg.bed.density,
        "grain_x": np.asarray(grain_x, np.float64).tolist(),
        "grain_r": sim.grain_radii().tolist(),
        "node_x": np.asarray(node_x, np.float64).tolist(),
        "node_mass": fc.node_mass.tolist(),
        "driven_node": plan.driven_node,
        "node_kinematic": drag_kinematics(cfg, len(node_x)).tolist(),
        "kind": f.kind,  # "fiber" (flexible) or "disk" (rigid, kinematic, radius D/2)
        "disk_diameter": f.disk_diameter if disk else None,
        "fiber_radius": fc.radius,
        "fiber_length": f.disk_diameter if disk else f.length,  # a disk's lambda is D (as in run files)
        "rest_length": fc.rest_length,
        "E_f": fc.E_f,
        "k_axial": fc.k_axial,
        "k_bend": fc.k_bend,
        "young": c.young,
        "kt_ratio": c.tangential_ratio,
        "damping_ratio": c.damping_ratio,
        "mu_grain": c.friction,
        "mu_fiber": f.friction,
        "gravity": cfg.gravity.g,
        "velocity": cfg.drag.velocity,
        "distance": cfg.drag.distance,
        "steady_from": cfg.drag.steady_from,
        "dt": plan.dt,
        "critical_dt": plan.critical_dt,
        "steps_per_sample": plan.steps_per_sample,
        "n_samples": plan.n_samples,
        "sample_disp": plan.sample_disp,
        "snapshot_every": plan.snapshot_every,
        "phi": phi,
    }


def export_prepared(cfg: Config, device: str = "cpu", progress=None) -> dict:
    """Prepare cfg's bed with warpfiber (cached bed, fiber inserted and relaxed rigid) and
    return its bed_data."""
    check_supported(cfg)
    sim, bed, _ = prepare_run(cfg, device, progress)
    return bed_data(cfg, sim, bed.phi)


def write(path: str | Path, data: dict) -> None:
    Path(path).write_text(json.dumps(data, indent=0) + "\n", encoding="utf-8")


def load(path: str | Path) -> tuple[Config, dict]:
    """(config, data) of an exported bed; arrays as float64 numpy."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    if data.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    for k in ("grain_x", "grain_r", "node_x", "node_mass"):
        data[k] = np.asarray(data[k], np.float64)
    data.setdefault("kind", "fiber")  # files exported before disks were supported
    data["node_kinematic"] = np.asarray(data["node_kinematic"], np.int32)
    return load_config_text(data["config"], source=f"{path}:config"), data


def warpfiber_simulation(cfg: Config, data: dict, device: str = "cpu") -> Simulation:
    """warpfiber's Simulation in the exported state, as YADE gets it: grains and nodes at the
    exported positions, at rest, no contact history, the drive on (the kinematic nodes, the fiber's
    middle one or both of a disk's, move at v along +x), the force accumulators cleared; dt is the
    exported one."""
    scene = make_scene(cfg, data["grain_x"], data["grain_r"], data["node_x"], kinematic=data["node_kinematic"])
    sim = Simulation(scene, plan_run(cfg).drag_physics(), device=device)
    sim.set_fiber_mode(data["node_kinematic"], drive_v=(data["velocity"], 0.0))
    sim.take_segment_force_sum()
    sim.take_floor_force_sum()
    return sim


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", action="append", default=[], metavar="section.key=value")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        cfg = load_config(a.config, a.set)
        data = export_prepared(cfg)
    except ValueError as e:
        print(f"export: {e}", file=sys.stderr)
        return 2
    write(a.out, data)
    print(f"wrote {a.out}: {len(data['grain_r'])} grains, {len(data['node_x'])} nodes, dt = {data['dt']:.4g} "
          f"(critical {data['critical_dt']:.4g}), {data['n_samples']} samples of {data['steps_per_sample']} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
