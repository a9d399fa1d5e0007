"""The paper's model in YADE 2023.02a, on a bed exported by `export.py` (run by YADE's Python).

    yade -n -x [-j THREADS] validation/yade/yade_run.py BED.json OUT.npz MODE [N | damped every-step]
    yade -n -x validation/yade/yade_run.py CASES.json OUT.npz beam

MODE drag: the drag experiment; OUT.npz holds per output interval the displacement, the drag
  F_d = -sum_x and lift F_l = +sum_y of the force from grains on the fiber's nodes (or the disk),
  averaged over the interval's steps exactly as warpfiber does (SPEC §3), the node positions at
  its end, and the grain positions every snapshot interval (for floor_slip). `drag damped` adds
  warpfiber's normal dashpot to the grain-fiber contacts (FiberDashpot), which YADE's own law
  leaves undamped (a disk's contacts have it already: refused); `drag every-step` runs the
  collider every step.
MODE static N: the fiber held rigid, N steps; OUT.npz holds the mean floor force, the mean upward
  force of the grains on the fiber and the grains' weight (a check that the bed is the relaxed one).
MODE inspect: one step; OUT.npz holds, per kind of contact (a disk's shape is named "Disk"), the
  law YADE dispatched and its constants, and the node masses (the model mapping, checked by
  tests/test_yade_export.py).
MODE beam: quasi-static fibers without grains (CASES.json, written by `bending.py`: {"cases": [...]},
  each case a bed dict with no grains and gravity 0, plus per node `hold` ("clamp": position and
  rotation blocked, "pin": position blocked and rotation about z free, "free") and a constant
  `node_force` (N x 2), the NewtonIntegrator's local damping `local_damping`, `tol`, `max_steps`);
  each case is stepped until no node moves faster than tol; OUT.npz holds per case K the node
  positions nodes_K, the steps taken steps_K and the last maximum node speed speed_K.
MODE time N: the drag, 500 steps of warm-up then N timed steps, nothing recorded; OUT.npz holds
  the wall time per step, with the collider every step and with YADE's usual Verlet distance.

Model (docs/yade.md has the table against warpfiber's parameters):
- spheres in a periodic cell (x period L_x), all DOFs but x, y and the rotation about z blocked;
- FrictViscoMat / Law2_ScGeom_FrictViscoPhys_CundallStrackVisco between grains and with the
  floor: k_n = 2 E_c r_i r_j / (r_i + r_j), k_s = (2/7) k_n (poisson is k_s/k_n here),
  mu = tan(frictionAngle) = 0.6, c_n = betan 2 sqrt(k_n m_eff) with betan = damping_ratio;
- the floor: a fixed box whose top face is warpfiber's y = 0 (shifted by Y0 inside the cell),
  FLOOR_SPAN periods long, so that every grain sees its top face whatever its (unwrapped) x. YADE
  gives a sphere-box contact r_1 = r_2 = r_i, so the box's Young's modulus is FLOOR_STIFFER x E_c,
  which makes k_n = 2 E_c E_w r_i / (E_c + E_w) = 2 E_c r_i (1 - 1e-12). A body longer than the
  period needs InsertionSortCollider.allowBiggerThanPeriod, which skips the overlap test along
  such an axis; the collider's bounds of such a body are wrapped into one period, so contacts are
  found by sorting along y (sortAxis=1), where the floor is thin. (A Wall's infinite bounds hang
  the periodic collider.)
- the fiber: GridNode / GridConnection (yade.gridpfacet), node material CohFrictMat with
  young = E_f: gridConnection sets k_n = E_f A_f / l_f, k_r = E_f I_f / l_f (bending between node
  rotations), k_s = 12 E_f I_f / l_f^3; the bond never breaks (cohesion 1e300); grain-connection
  contacts by Law2_ScGridCoGeom_FrictPhys_CundallStrack (YADE has no damped law for them);
- or the disk (bed kind "disk"): one sphere of radius D/2 of the fiber-surface FrictViscoMat,
  every DOF blocked, so grain-disk contacts are sphere-sphere ones of the grains' law:
  k_n = 2 E_c r_i R / (r_i + R), k_s = (2/7) k_n, mu = min(mu_grain, mu_fiber),
  c_n = 2 zeta sqrt(k_n m_i) (a body with every DOF blocked is not dynamic, m_eff = m_i), lever
  arms r - delta/2 on both; it moves at v along +x and never turns (warpfiber's kinematic disk);
- the middle node moves at v along +x (y fixed, rotation about z free); gravity -g along y;
  NewtonIntegrator without numerical damping, O.dt = the exported dt;
- the collider with YADE's usual Verlet distance (half the smallest radius; a GridConnection's
  bounds are swept too), or every step (`drag every-step`: verletDist = 0, contacts found
  exactly when they start; the two settings give equivalent runs up to the drag's chaos).
"""

import json
import math
import sys
import time

import numpy as np
import yade
import yade.config
from yade import Matrix3, O, Vector3
from yade.gridpfacet import gridConnection, gridNode
from yade.utils import box, sphere
from yade.wrapper import (
    Bo1_Box_Aabb, Bo1_GridConnection_Aabb, Bo1_Sphere_Aabb, CohFrictMat, ForceResetter, FrictViscoMat,
    Ig2_GridNode_GridNode_GridNodeGeom6D,
    Ig2_Sphere_GridConnection_ScGridCoGeom, Ig2_Box_Sphere_ScGeom, Ig2_Sphere_Sphere_ScGeom, InsertionSortCollider, InteractionLoop,
    Ip2_CohFrictMat_CohFrictMat_CohFrictPhys, Ip2_FrictViscoMat_FrictViscoMat_FrictViscoPhys,
    Law2_ScGeom6D_CohFrictPhys_CohesionMoment,
    Law2_ScGeom_FrictViscoPhys_CundallStrackVisco, Law2_ScGridCoGeom_FrictPhys_CundallStrack, NewtonIntegrator,
    PyRunner,
)

Y0 = 2.0  # height of warpfiber's y = 0 (the floor's top face) inside the periodic cell
Z0 = 2.5  # the plane of the layer, mid-height of the cell's z period
FLOOR_STIFFER = 1e12  # the floor's Young's modulus / E_c (see the docstring)
FLOOR_SPAN = 10.0  # the floor box's half length, in periods
NEVER = 1e300  # cohesion of the fiber's node bonds: they never break
BLOWUP_SPEED = 1e3  # a fiber node faster than this many drag velocities: the run has blown up


class Scene:
    """The YADE scene of an exported bed: body ids of grains, nodes and floor."""

    def __init__(self, bed: dict, verlet: bool = True):
        self.bed = bed
        if bed["mu_fiber"] > bed["mu_grain"]:  # YADE takes the smaller of the two materials' friction
            raise SystemExit("yade_run.py: fiber.friction above contact.friction is not modelled")
        L, H = bed["box_length"], bed["bed_height"]
        O.reset()
        O.periodic = True
        O.cell.hSize = Matrix3(L, 0, 0, 0, 3.0 * H + 20.0, 0, 0, 0, 2.0 * Z0)
        E, kt, zeta, rho = bed["young"], bed["kt_ratio"], bed["damping_ratio"], bed["grain_density"]
        grain = O.materials.append(FrictViscoMat(young=E, poisson=kt, frictionAngle=math.atan(bed["mu_grain"]),
                                                 density=rho, betan=zeta, label="grain"))
        floor = O.materials.append(FrictViscoMat(young=FLOOR_STIFFER * E, poisson=kt, density=rho, betan=zeta,
                                                 frictionAngle=math.atan(bed["mu_grain"]), label="floor"))
        skin = O.materials.append(FrictViscoMat(young=E, poisson=kt, frictionAngle=math.atan(bed["mu_fiber"]),
                                                density=rho, betan=zeta, label="fiber-surface"))
        O.engines = [
            ForceResetter(),
            InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Box_Aabb(), Bo1_GridConnection_Aabb()],
                                  allowBiggerThanPeriod=True, sortAxis=1,  # the floor: see the docstring
                                  verletDist=-0.5 if verlet else 0.0),  # YADE's default, or 0: every step
            InteractionLoop(
                [Ig2_Sphere_Sphere_ScGeom(), Ig2_Box_Sphere_ScGeom(), Ig2_GridNode_GridNode_GridNodeGeom6D(),
                 Ig2_Sphere_GridConnection_ScGridCoGeom()],
                [Ip2_FrictViscoMat_FrictViscoMat_FrictViscoPhys(),
                 Ip2_CohFrictMat_CohFrictMat_CohFrictPhys(setCohesionNow=True, setCohesionOnNewContacts=False)],
                [Law2_ScGeom_FrictViscoPhys_CundallStrackVisco(), Law2_ScGeom6D_CohFrictPhys_CohesionMoment(),
                 Law2_ScGridCoGeom_FrictPhys_CundallStrack()],
                label="loop",
            ),
            NewtonIntegrator(gravity=(0.0, -bed["gravity"], 0.0), damping=0.0, label="newton"),
        ]
        O.dt = bed["dt"]
        self.floor = O.bodies.append(box(center=(0.5 * L, Y0 - 0.5, Z0), extents=(FLOOR_SPAN * L, 0.5, FLOOR_SPAN * Z0),
                                         fixed=True, material=floor))
        self.grains = []
        for (x, y), r in zip(bed["grain_x"], bed["grain_r"]):
            b = sphere((x, y + Y0, Z0), r, material=grain)
            b.state.blockedDOFs = "zXY"
            self.grains.append(O.bodies.append(b))
        self.disk = bed.get("kind", "fiber") == "disk"
        if self.disk:
            self._add_disk(skin)
        else:
            self._add_fiber(skin)
        self.bodies = list(dict.fromkeys(self.nodes))  # the fiber's bodies, each once
        self.weight = sum(O.bodies[i].state.mass for i in self.grains) * bed["gravity"]

    def _add_fiber(self, skin) -> None:
        """The flexible fiber: a GridNode per exported node (core material: E_f, unbreakable bonds),
        a GridConnection of the surface material between consecutive ones."""
        bed, rf = self.bed, self.bed["fiber_radius"]
        core = O.materials.append(CohFrictMat(young=bed["E_f"], poisson=bed["kt_ratio"], density=bed["grain_density"],
                                              frictionAngle=0.0, normalCohesion=NEVER, shearCohesion=NEVER,
                                              momentRotationLaw=True, label="fiber-core"))
        self.nodes = []
        for x, y in bed["node_x"]:
            b = gridNode((x, y + Y0, Z0), rf, material=core)
            b.state.blockedDOFs = "zXY"
            self.nodes.append(O.bodies.append(b))
        self.connections = [O.bodies.append(gridConnection(a, b, rf, material=skin))
                            for a, b in zip(self.nodes[:-1], self.nodes[1:])]

    def _add_disk(self, skin) -> None:
        """The rigid disk: one sphere of radius R = D/2 of the surface material at the exported
        centre, every DOF blocked (YADE's Body.isDynamic is then false, so a grain-disk contact's
        damping uses the grain's mass alone, m_eff = m_i, as warpfiber's kinematic nodes do);
        both exported nodes are this body."""
        (x, y), _ = self.bed["node_x"]
        b = sphere((x, y + Y0, Z0), self.bed["fiber_radius"], material=skin)
        b.state.blockedDOFs = "xyzXYZ"
        self.nodes = [O.bodies.append(b)] * len(self.bed["node_x"])
        self.connections = []

    def drive(self) -> None:
        """The drag: the exported kinematic nodes (the fiber's middle one) move at v along +x, y
        fixed, rotation about z free (a disk's: blocked, it never turns); the others are free in
        x, y and the rotation about z."""
        driven = "xyzXYZ" if self.disk else "xyzXY"
        for i, kin in zip(self.nodes, self.bed["node_kinematic"]):
            s = O.bodies[i].state
            s.blockedDOFs = driven if kin else "zXY"
            s.vel = Vector3(self.bed["velocity"] if kin else 0.0, 0.0, 0.0)

    def hold(self) -> None:
        """The fiber held rigid and at rest (preparation's state)."""
        for i in self.nodes:
            O.bodies[i].state.blockedDOFs = "xyzXYZ"
            O.bodies[i].state.vel = Vector3(0, 0, 0)
            O.bodies[i].state.angVel = Vector3(0, 0, 0)

    def fiber_force(self) -> tuple:
        """(F_x, F_y) [m g] on the fiber's nodes (or the disk) from grains: the sum over its bodies
        of their resultant (the node-node bonds cancel in it; gravity is not in O.forces)."""
        fx = fy = 0.0
        for i in self.bodies:
            f = O.forces.f(i)
            fx += f[0]
            fy += f[1]
        return fx, fy

    def node_positions(self) -> np.ndarray:
        return np.array([[O.bodies[i].state.pos[0], O.bodies[i].state.pos[1] - Y0] for i in self.nodes])

    def grain_positions(self) -> np.ndarray:
        return np.array([[O.bodies[i].state.pos[0], O.bodies[i].state.pos[1] - Y0] for i in self.grains])


class Accumulator:
    """Per-step sums of the fiber force and the floor force, read after NewtonIntegrator (the
    forces of the step just taken, synchronised over threads)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.nodes = [O.bodies[i].state for i in scene.nodes]
        self.speed_limit = BLOWUP_SPEED * scene.bed["velocity"]
        self.blown_up = False
        self.reset()

    def reset(self) -> None:
        self.fx = self.fy = self.floor = 0.0
        self.n = 0

    def __call__(self) -> None:
        fx, fy = self.scene.fiber_force()
        self.fx += fx
        self.fy += fy
        self.floor -= O.forces.f(self.scene.floor)[1]  # the grains push the floor down
        self.n += 1
        if not all(s.vel.norm() < self.speed_limit for s in self.nodes):  # NaN fails too
            self.blown_up = True
            O.pause()  # at once: with bodies flung far out of the cell YADE's collider takes hours a step


class FiberDashpot:
    """Optional (MODE drag damped): the normal dashpot warpfiber puts on grain-fiber contacts,
    added to YADE's undamped sphere-GridConnection contacts after its InteractionLoop. On the
    sphere: -c_n d(delta)/dt n, bounded so that the normal force stays >= 0 (as warpfiber's law),
    with c_n = 2 zeta sqrt(k_n m_eff), 1/m_eff = 1/m_i + (1 - t)/m_0 + t/m_1 (warpfiber's
    kernels/common.py node_inv_mass_at; a kinematic node counts as infinitely heavy); the reaction
    is shared (1 - t, t) by the segment's nodes, as YADE shares the elastic force."""

    def __init__(self, scene: Scene):
        self.two_zeta = 2.0 * scene.bed["damping_ratio"]
        self.connections = scene.connections
        self.state = {i: O.bodies[i].state for i in scene.grains + scene.nodes}
        self.inv_mass = {i: 0.0 if kin else 1.0 / O.bodies[i].state.mass
                         for i, kin in zip(scene.nodes, scene.bed["node_kinematic"])}
        self.inv_mass.update({i: 1.0 / O.bodies[i].state.mass for i in scene.grains})

    def __call__(self) -> None:
        state, inv_mass, add = self.state, self.inv_mass, O.forces.addF
        for c in self.connections:
            for i in O.interactions.withBody(c):
                g = i.geom
                if g.isDuplicate and i.id2 != g.trueInt:
                    continue  # YADE's law skips it: the contact is counted by the other connection
                a, n0, n1, t, n = i.id1, g.id3, g.id4, g.relPos, g.normal
                rate = (state[a].vel - (1.0 - t) * state[n0].vel - t * state[n1].vel).dot(n)  # d(overlap)/dt
                kn = i.phys.kn
                m_eff = 1.0 / (inv_mass[a] + (1.0 - t) * inv_mass[n0] + t * inv_mass[n1])
                fn = max(self.two_zeta * math.sqrt(kn * m_eff) * rate, -kn * g.penetrationDepth)
                add(a, -fn * n)  # n points from the sphere to the fiber
                add(n0, (1.0 - t) * fn * n)
                add(n1, t * fn * n)


def record(scene: Scene):
    acc = Accumulator(scene)
    sys.modules["__main__"].yade_harness_acc = acc  # PyRunner runs its command in __main__
    O.engines = O.engines + [PyRunner(command="yade_harness_acc()", iterPeriod=1, initRun=True, label="recorder")]
    return acc


def drag(scene: Scene) -> dict:
    bed = scene.bed
    scene.drive()
    acc = record(scene)
    n, k = bed["n_samples"], bed["steps_per_sample"]
    out = {k_: [] for k_ in ("displacement", "drag", "lift", "floor")}
    nodes, snaps, snap_t = [], [scene.grain_positions()], [0.0]
    t0 = time.perf_counter()
    for s in range(1, n + 1):
        acc.reset()
        O.run(k, True)
        disp = s * bed["sample_disp"]
        out["displacement"].append(disp)
        out["drag"].append(-acc.fx / acc.n)
        out["lift"].append(acc.fy / acc.n)
        out["floor"].append(acc.floor / acc.n)
        if acc.blown_up:
            raise SystemExit(f"yade drag: the fiber blew up at {disp:.2f} d (a node faster than "
                             f"{BLOWUP_SPEED:g} times the drag velocity, at step {O.iter})")
        nodes.append(scene.node_positions())
        if s % bed["snapshot_every"] == 0:
            snaps.append(scene.grain_positions())
            snap_t.append(disp / bed["velocity"])
        if s % 20 == 0 or s == n:
            rate = s * k / (time.perf_counter() - t0)
            print(f"yade drag: {disp:7.2f} / {bed['distance']:g} d  F_d = {out['drag'][-1]:9.2f}  "
                  f"F_l = {out['lift'][-1]:9.2f}  {rate:7.0f} steps/s", flush=True)
    res = {k_: np.array(v) for k_, v in out.items()}
    res.update(nodes=np.array(nodes), snapshots=np.array(snaps), snapshot_time=np.array(snap_t),
               weight=scene.weight, seconds=time.perf_counter() - t0)
    return res


def static(scene: Scene, steps: int) -> dict:
    scene.hold()
    acc = record(scene)
    O.run(steps, True)
    return dict(floor=acc.floor / acc.n, fiber_up=acc.fy / acc.n, weight=scene.weight, steps=acc.n)


def timing(bed: dict, steps: int, warm: int = 500) -> dict:
    """Wall seconds per step of the drag, with YADE's usual Verlet distance (-0.5: half the
    smallest radius; as the drag runs by default) and with the collider every step."""
    out = dict(steps=steps, threads=O.numThreads)
    for verlet in (False, True):
        scene = Scene(bed, verlet)
        scene.drive()
        O.run(warm, True)
        t0 = time.perf_counter()
        O.run(steps, True)
        out["seconds_per_step_verlet" if verlet else "seconds_per_step"] = (time.perf_counter() - t0) / steps
    return out


def inspect(scene: Scene) -> dict:
    """One step, then for the first contact of each kind (the two shapes' names, the disk's
    "Disk"): the law functor YADE dispatched and its constants (k_n, k_s [m g / d], c_n, k_r, the
    friction coefficient mu = tan of the contact's friction angle), the two radii (inf for the
    floor) and masses (inf where the body is not dynamic); and the fiber's node masses (a disk's
    two nodes: its sphere's mass)."""
    scene.drive()
    O.run(1, True)
    loop = O.engines[2]
    disk = scene.bodies if scene.disk else []
    seen = {}
    for i in O.interactions:
        b = [O.bodies[i.id1], O.bodies[i.id2]]
        kind = "-".join("Disk" if x.id in disk else type(x.shape).__name__ for x in b)
        if kind in seen:
            continue
        seen[kind] = dict(law=type(loop.lawDispatcher.dispFunctor(i.geom, i.phys)).__name__,
                          kn=i.phys.kn, ks=i.phys.ks, cn=getattr(i.phys, "cn", 0.0), kr=getattr(i.phys, "kr", 0.0),
                          mu=i.phys.tangensOfFrictionAngle,
                          radii=[x.shape.radius if hasattr(x.shape, "radius") else math.inf for x in b],
                          masses=[x.state.mass if x.dynamic else math.inf for x in b])
    return dict(report=json.dumps(seen), node_mass=np.array([O.bodies[i].state.mass for i in scene.nodes]))


HOLD_DOFS = {"clamp": "xyzXYZ", "pin": "xyzXY", "free": "zXY"}  # blockedDOFs of a beam case's node holds
BEAM_CHUNK = 2000  # steps between the beam mode's convergence checks


def beam(case: dict) -> dict:
    """One quasi-static beam case (MODE beam): the fiber of the case's Scene, no grains and no
    gravity, its nodes held as case["hold"] says, constant node forces (permanent forces, so
    they act every step), NewtonIntegrator's (Cundall's local) damping; stepped in chunks until
    the largest node speed is below case["tol"]."""
    scene = Scene(case)
    O.engines[-1].damping = case["local_damping"]
    for i, hold, (fx, fy) in zip(scene.nodes, case["hold"], case["node_force"]):
        O.bodies[i].state.blockedDOFs = HOLD_DOFS[hold]
        O.forces.setPermF(i, Vector3(fx, fy, 0.0))
    speed = math.inf
    while O.iter < case["max_steps"] and speed >= case["tol"]:
        O.run(BEAM_CHUNK, True)
        speed = max(O.bodies[i].state.vel.norm() for i in scene.nodes)
    return dict(nodes=scene.node_positions(), steps=O.iter, speed=speed)


def main(argv) -> None:
    bed_path, out_path, mode, rest = argv[1], argv[2], argv[3], argv[4:]
    bed = json.loads(open(bed_path, encoding="utf-8").read())
    if mode == "time":
        res = timing(bed, int(rest[0]))
    elif mode == "drag":
        scene = Scene(bed, verlet="every-step" not in rest)
        if "damped" in rest and scene.disk:
            raise SystemExit("yade_run.py: drag damped: a disk's contacts are FrictViscoPhys ones, damped already")
        if "damped" in rest:  # before NewtonIntegrator, which applies the forces
            sys.modules["__main__"].yade_harness_dashpot = FiberDashpot(scene)
            O.engines = O.engines[:-1] + [PyRunner(command="yade_harness_dashpot()", iterPeriod=1, initRun=True),
                                          O.engines[-1]]
        res = drag(scene)
    elif mode == "static":
        res = static(Scene(bed), int(rest[0]))
    elif mode == "inspect":
        res = inspect(Scene(bed))
    elif mode == "beam":
        res = {f"{k}_{n}": v for n, case in enumerate(bed["cases"]) for k, v in beam(case).items()}
    else:
        raise SystemExit(f"yade_run.py: unknown mode {mode!r} (drag [damped] [every-step] | static N | inspect | "
                         "time N | beam)")
    res["yade_version"] = yade.config.version
    res["threads"] = O.numThreads
    np.savez(out_path, **res)
    print(f"yade_run.py: wrote {out_path}", flush=True)


main(sys.argv)
