"""Small scenes for the physics tests (CPU): a few grains, optionally a fiber."""

import math

import numpy as np

from warpfiber.model import Physics, Scene
from warpfiber.simulation import Simulation

RHO = 6.0 / math.pi


def sphere_mass(r):
    return RHO * 4.0 / 3.0 * math.pi * np.asarray(r) ** 3


def parked_fiber(box_length, height=1000.0):
    """A kinematic point 'fiber' far from every grain (scenes without a fiber)."""
    return dict(node_x=np.array([[0.5 * box_length, height]] * 2), node_mass=np.ones(2), fiber_radius=0.25,
                rest_length=0.0, k_axial=0.0, k_bend=0.0, node_kinematic=np.ones(2, np.int32))


def straight_fiber(p0, direction, n_seg, l_f=0.5005, eta_young=1e5, d_f=0.5, kinematic=None):
    """Fiber of n_seg segments from p0 along direction; beam constants of SPEC §2."""
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    nodes = np.asarray(p0, float) + np.arange(n_seg + 1)[:, None] * l_f * u
    area, inertia = math.pi * d_f**2 / 4, math.pi * d_f**4 / 64
    mass = np.full(n_seg + 1, RHO * area * l_f)
    mass[[0, -1]] *= 0.5
    kin = np.zeros(n_seg + 1, np.int32) if kinematic is None else np.asarray(kinematic, np.int32)
    return dict(node_x=nodes, node_mass=mass, fiber_radius=d_f / 2, rest_length=l_f,
                k_axial=eta_young * area / l_f, k_bend=eta_young * inertia / l_f, node_kinematic=kin)


def make_sim(grain_x, grain_r, fiber=None, box_length=20.0, grain_v=None, grain_w=None, **physics):
    grain_x = np.asarray(grain_x, float)
    fiber = parked_fiber(box_length) if fiber is None else fiber
    scene = Scene(box_length=box_length, grain_x=grain_x, grain_radius=np.asarray(grain_r, float),
                  grain_density=RHO, grain_v=None if grain_v is None else np.asarray(grain_v, float),
                  grain_w=None if grain_w is None else np.asarray(grain_w, float), bed_top=20.0, **fiber)
    physics.setdefault("dt", 1e-5)
    physics.setdefault("young", 1e5)
    return Simulation(scene, Physics(**physics), device="cpu")


def drive_order(monkeypatch) -> list:
    """The order in which the driver stages an event's state ("s", `Simulation.stage`), launches
    steps ("x", `Simulation.step`) and reads the staged copies ("r"), logged into the returned
    list: "sxr" is an event recorded while the next steps run."""
    log = []
    stage, step = Simulation.stage, Simulation.step

    def staged(self, *args, **kwargs):
        finish = stage(self, *args, **kwargs)
        log.append("s")

        def read():
            log.append("r")
            return finish()

        return read

    def stepped(self, n=1):
        log.append("x")
        step(self, n)

    monkeypatch.setattr(Simulation, "stage", staged)
    monkeypatch.setattr(Simulation, "step", stepped)
    return log
