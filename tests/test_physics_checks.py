"""Physics checks of the time step and of whole small runs (SPEC §2, §5): the damped critical
step against the symplectic-Euler update, and its refusal; a top wall's load on the floor;
drag and lift on a rigid fiber against the paper's hydrostatic laws; the prescribed motion of
rigid fibers and disks; momentum in a grain-fiber collision."""

import math
import warnings

import h5py
import numpy as np
import pytest

from warpfiber.config import ConfigError, load_config
from warpfiber.experiment import run
from warpfiber.prepare import fiber_centre
from warpfiber.plan import critical_steps, damped_critical_step, time_steps
from warpfiber.scene import fiber_nodes
from simkit import make_sim, sphere_mass, straight_fiber


@pytest.fixture(scope="module", autouse=True)
def bed_cache(tmp_path_factory):
    """One prepared-bed cache for the module (each small bed is prepared once)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WARPFIBER_CACHE", str(tmp_path_factory.mktemp("beds")))
        yield

SOFT = ["contact.young=1e5", "bed.polydispersity=0"]  # grains of d = 1, m = 1: k_wall = 2 E_c r = 1e5


def update_matrix(a, zeta):
    """One symplectic-Euler step of x'' = -x - 2 zeta x' (omega = 1) at a = omega dt, on (x, v):
    v' = v + a (-x - 2 zeta v), x' = x + a v' (the engine's kick, then drift)."""
    return np.array([[1 - a * a, a * (1 - 2 * zeta * a)], [-a, 1 - 2 * zeta * a]])


def spectral_radius(a, zeta):
    return float(np.abs(np.linalg.eigvals(update_matrix(a, zeta))).max())


@pytest.mark.parametrize("zeta", [0.0, 0.1, 0.3, 0.7, 1.2])
def test_damped_critical_step_is_the_spectral_limit(zeta):
    """damped_critical_step x omega is where the update's spectral radius crosses 1: below it
    within 1e-6 of the limit the radius is <= 1, above it > 1 (bisection on the matrix itself;
    at zeta = 0 the radius is exactly 1 below the limit, hence the round-off slack)."""
    cfg = load_config(None, [f"contact.damping_ratio={zeta}"])
    a_c = damped_critical_step(4.0, 1.0, cfg) * 2.0  # k = 4, m = 1: omega = 2
    lo, hi = 0.5 * a_c, 2.0 * a_c
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spectral_radius(mid, zeta) <= 1 + 1e-12 else (lo, mid)
    assert lo == pytest.approx(a_c, rel=1e-6)
    if zeta == 0.3:
        assert a_c / 2 == pytest.approx(0.744, abs=1e-3)  # the 0.744 x 2/omega


def test_damped_critical_step_with_absolute_gamma():
    """With contact.gamma the ratio is zeta = c_n / (2 sqrt(k m_eff)) of each spring."""
    k, m, c = 1e5, 0.3, 20.0
    zeta = c / (2 * math.sqrt(k * m))
    ratio = damped_critical_step(k, m, load_config(None, [f"contact.damping_ratio={zeta}"]))
    assert damped_critical_step(k, m, load_config(None, [f"contact.gamma={c}"])) == pytest.approx(ratio, rel=1e-14)


def test_dt_above_the_fibers_safe_fraction_is_warned():
    """A fixed dt above time.safety x the fiber's own critical step (where a stiff fiber's forces
    come out ~8 % low at 0.2, docs/timestep.md) warns and names the fraction; at that fraction, and
    with dt = "auto", nothing is said; a soft fiber's springs at the same dt are far from it."""
    stiff = ["fiber.eta=1.0", "fiber.length=20.5"]
    crit = critical_steps(load_config(None, stiff + ["time.dt=auto"]))["fiber"]
    with pytest.warns(UserWarning, match=r"time\.dt = .* is 0\.20 of the fiber's critical step"):
        time_steps(load_config(None, stiff + [f"time.dt={0.2 * crit!r}"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        time_steps(load_config(None, stiff + [f"time.dt={0.1 * crit!r}"]))
        time_steps(load_config(None, stiff + ["time.dt=auto"]))
        time_steps(load_config(None, ["fiber.eta=0.1", f"time.dt={0.2 * crit!r}"]))


def test_fiber_substeps_stretch_the_fibers_critical_step():
    """With time.fiber_substeps = n the chain's springs step at dt / n: its critical step counts n
    times (the contacts' do not), so the stiff fiber at 0.2 of its own step is at 0.05 with n = 4
    and no longer warned about; bad values are refused naming the key."""
    stiff = ["fiber.eta=1.0", "fiber.length=20.5"]
    one = critical_steps(load_config(None, stiff))
    four = critical_steps(load_config(None, stiff + ["time.fiber_substeps=4"]))
    assert four["fiber"] == 4 * one["fiber"]
    assert {k: v for k, v in four.items() if k != "fiber"} == {k: v for k, v in one.items() if k != "fiber"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        time_steps(load_config(None, stiff + ["time.fiber_substeps=4", f"time.dt={0.2 * one['fiber']!r}"]))
    for bad in ("0", "65", "2.5", "true", "fast"):
        with pytest.raises(ConfigError, match="time.fiber_substeps"):
            load_config(None, [f"time.fiber_substeps={bad}"])


@pytest.mark.parametrize("dt", ["2e-5", "auto"])
def test_auto_fiber_substeps_are_the_fewest_that_reach_the_safe_fraction(dt):
    """time.fiber_substeps = "auto": the fewest n with dt / n <= time.safety x the chain's critical
    step (n - 1 would not do), 1 for a soft fiber, no warning; with dt = "auto" the step is the
    other springs' safe one, not the chain's; a physics built straight from such a config is
    refused (only the plan resolves n)."""
    from warpfiber.plan import chain_critical_step, plan_run
    from warpfiber.scene import physics_from_config

    counts = {}
    for eta in (0.1, 1.0, 10.0):
        cfg = load_config(None, [f"fiber.eta={eta}", "fiber.length=20.5", f"time.dt={dt}", "time.fiber_substeps=auto"])
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            plan = plan_run(cfg)
        n, safe = plan.fiber_substeps, cfg.time.safety * chain_critical_step(plan.fiber)
        assert plan.dt / n <= safe and (n == 1 or plan.dt / (n - 1) > safe)
        contacts = {k: v for k, v in critical_steps(cfg, 1).items() if k != "fiber"}
        assert plan.dt == (2e-5 if dt != "auto" else cfg.time.safety * min(contacts.values()))
        assert plan.drag_physics().fiber_substeps == n
        counts[eta] = n
        with pytest.raises(ValueError, match="fiber_substeps"):
            physics_from_config(cfg, plan.dt)
    assert counts[0.1] == 1 and counts[10.0] > counts[1.0] and (dt == "auto" or counts[1.0] > 1)


@pytest.mark.parametrize("damping", ["contact.damping_ratio=0.3", "contact.gamma=50"])
@pytest.mark.parametrize("factor", [0.97, 1.03])
def test_engine_resting_grain_stable_below_the_damped_limit_only(damping, factor):
    """A grain resting on the floor (its only spring: grain-wall, k = 1e5, m = 1), pushed 1e-4 of
    its overlap out of equilibrium and stepped at factor x critical_steps()["grain-wall"]: the
    deviation decays below the limit and grows above it. The update's spectral radius is 0.78
    (1.20) per step at 0.97 (1.03) for zeta = 0.3, 0.91 (1.21) for gamma = 50 (zeta = 0.079):
    in 40 steps a factor < 3e-2 or > 1e3, still inside the contact (no clamp)."""
    cfg = load_config(None, SOFT + [damping])
    dt = factor * critical_steps(cfg)["grain-wall"]
    delta0 = 1.0 / 1e5  # m g / k
    sim = make_sim([[5.0, 0.5 - delta0 * (1 + 1e-4)]], [0.5], dt=dt, young=1e5,
                   damping_ratio=cfg.contact.damping_ratio, gamma=cfg.contact.gamma)
    dev = []
    for _ in range(40):
        sim.step(1)
        dev.append(abs(0.5 - sim.grain_positions()[0, 1] - delta0))
    growth = max(dev[-2:]) / (1e-4 * delta0)
    assert (growth < 3e-2) if factor < 1 else (growth > 1e3)


def test_fixed_dt_between_damped_and_undamped_limit_is_refused(tmp_path):
    """A time.dt the undamped 2 sqrt(m/k) would accept but the damped limit does not is refused,
    naming time.dt, before anything is prepared or written."""
    base = ["bed.length=16", "bed.height=8", "fiber.length=3.5", "fiber.depth=4", "contact.young=1e5"]
    damped = min(critical_steps(load_config(None, base)).values())
    undamped = min(critical_steps(load_config(None, base + ["contact.damping_ratio=0"])).values())
    assert damped < 0.8 * undamped  # ζ = 0.3: 0.744
    dt = 0.5 * (damped + undamped)
    with pytest.raises(ValueError, match=r"time\.dt: .* above the critical time step"):
        run(load_config(None, base + [f"time.dt={dt}"]), out=str(tmp_path / "never.h5"), progress=False)
    assert not (tmp_path / "never.h5").exists()


def test_top_wall_transmits_its_pressure_to_the_floor():
    """A bed prepared under bed.top_pressure P (a heavy rigid wall on top), then at rest without
    the preparation's local damping for one time unit: the floor carries the grains' weight
    plus P L_x, and the grains hold the wall up with P L_x, read from the engine's floor force
    and from the overlaps (sum of 2 E_c r delta). P L_x = 200 is 3x the weight, so a wall that
    did not transmit would be off by 75%; the tolerance is prep.weight_tolerance (1%), what a
    relaxed bed is held to (the wall then rings by ~5e-4)."""
    from warpfiber.prepare import prepare_bed, relax
    from warpfiber.scene import make_scene, physics_from_config
    from warpfiber.simulation import Simulation

    p_top, young = 20.0, 1e5
    cfg = load_config(None, ["bed.length=10", "bed.height=6", f"bed.top_pressure={p_top}",
                             f"contact.young={young}", "fiber.length=2", "fiber.depth=3"])
    bed = prepare_bed(cfg, "cpu")
    scene = make_scene(cfg, bed.x, bed.r)
    scene.wall_y = bed.wall_y
    dt = time_steps(cfg).prep
    sim = Simulation(scene, physics_from_config(cfg, dt, local_damping=cfg.prep.local_damping), device="cpu")
    relax(sim, cfg, "bed under the wall")  # the cached bed keeps no tangential springs: load them again
    sim.set_physics(local_damping=0.0)
    sim.take_floor_force_sum()
    n = int(round(1.0 / dt))
    sim.step(n)
    floor = sim.take_floor_force_sum()[0] / n
    x, r = sim.grain_positions(), bed.r
    wall_y = float(sim.d.wall_y.numpy()[0])
    weight = float(sim.grain_masses().sum())  # g = 1
    load = p_top * cfg.bed.length
    tol = cfg.prep.weight_tolerance
    assert floor == pytest.approx(weight + load, rel=tol)
    k = 2.0 * young * r
    assert float((k * np.clip(r - x[:, 1], 0, None)).sum()) == pytest.approx(weight + load, rel=tol)
    assert float((k * np.clip(x[:, 1] + r - wall_y, 0, None)).sum()) == pytest.approx(load, rel=tol)


# A small shallow bed, dragged quasi-statically (v = 0.5 sqrt(g d)): the rigid fiber and the disk
# share its prepared bed. time.safety = 0.2: the bound of the grain-fiber contact assumes a light
# free end node, while every node of a rigid fiber or disk is kinematic (softer contacts).
SMALL_BED = ["run.device=cpu", "bed.length=24", "bed.height=8", "contact.young=1e5", "fiber.depth=4",
             "time.dt=auto", "time.safety=0.2", "output.sample_every=0.1", "output.snapshot_every=1",
             "output.checkpoint_every=4"]
RIGID_45 = SMALL_BED + ["fiber.rigid=true", "fiber.angle=45", "fiber.length=3", "drag.distance=3.5",
                        "drag.steady_from=0.5"]
DISK = SMALL_BED + ["fiber.kind=disk", "fiber.disk_diameter=2", "drag.distance=0.5", "drag.steady_from=0"]


@pytest.fixture(scope="module")
def rigid_run(bed_cache, tmp_path_factory):
    """(config, summary, file) of the rigid fiber at 45 degrees dragged 3.5 d."""
    cfg = load_config(None, RIGID_45)
    path = tmp_path_factory.mktemp("rigid") / "rigid.h5"
    return cfg, run(cfg, out=str(path), progress=False), path


def test_rigid_fiber_drag_and_lift_signs_and_hydrostatic_magnitude(rigid_run):
    """Drag opposes the motion (F_d > 0: the force from grains along -x) and lift is upward, both
    beyond two standard errors: at 45 degrees, top end ahead, the front face looks forward and
    down, and the paper's Fig. A1 has the lift positive there (largest near 30 degrees). The drag
    is hydrostatic, F_d = K rho g h L_f d: the appendix's law for a rigid fiber along the drag
    (theta = 0, Fig. A2b) gives K = 0.5 (1 + 4.9 exp(-L_f / 4.9)) = 1.8 at L_f = 3 and the main
    law at 45 degrees K = C_d(lambda) lambda / L_f = 4.6 (lambda = S_x S_y / L_f = 1.7,
    C_d = 3.8 (1 + 2.6 exp(-lambda / 2))); Fig. A1 has the drag at 45 degrees above the one at
    0. The bounds allow a factor 3 beyond that range for a shallow short bed in its transient."""
    cfg, s, path = rigid_run
    with h5py.File(path, "r") as f:
        rho = float(f.attrs["rho"])
    assert s["drag_mean"] > 2 * s["drag_sem"] > 0
    assert s["lift_mean"] > 2 * s["lift_sem"] > 0
    k = s["drag_mean"] / (rho * cfg.gravity.g * cfg.fiber.depth * cfg.fiber.length)
    assert 1.8 / 3 < k < 4.6 * 3


@pytest.mark.parametrize("which", ["rigid", "disk"])
def test_rigid_fiber_and_disk_keep_their_prescribed_motion(which, rigid_run, tmp_path):
    """Every node of a rigid fiber (or a disk) moves at the drive velocity: at each sample the
    nodes sit at their initial positions + (displacement, 0) and the shape is the initial one,
    to the round-off of the steps' additions x += v dt (steps x ulp of the coordinates)."""
    if which == "rigid":
        cfg, _, path = rigid_run
    else:
        cfg = load_config(None, DISK)
        path = tmp_path / "disk.h5"
        run(cfg, out=str(path), progress=False)
    with h5py.File(path, "r") as f:
        nodes, disp, dt = f["fiber/nodes"][:], f["series/displacement"][:], float(f.attrs["dt"])
    start = fiber_nodes(cfg, fiber_centre(cfg))
    tol = disp[-1] / (cfg.drag.velocity * dt) * np.spacing(np.abs(nodes).max())
    moved = start[None] + np.stack([disp, np.zeros_like(disp)], axis=1)[:, None, :]
    assert np.abs(nodes - moved).max() <= tol
    assert np.abs((nodes - nodes[:, :1]) - (start - start[:1])[None]).max() <= tol
    assert len(disp) >= 5 and disp[-1] >= cfg.drag.distance - 1e-9


def test_grain_fiber_collision_conserves_momentum():
    """A spinning grain hits a moving free fiber (4 segments, axial and bending springs; no
    gravity, no walls near, friction on): grain + node momentum is constant through the
    collision to round-off (every contact force is applied with its reaction; the tangential
    moment goes to the nodes as a couple of zero sum). Round-off: ~1e-16 of the momenta per step
    over a few thousand steps."""
    fiber = straight_fiber((5.0, 5.0), (1.0, 0.3), 4)
    m_n = fiber["node_mass"]
    v_n = np.tile([0.2, -0.1], (5, 1))
    r, x_g = 0.5, fiber["node_x"][1] + (0.1, 0.8)
    sim = make_sim([x_g], [r], fiber=fiber, grain_v=[[0.3, -0.6]], grain_w=[4.0], gravity=(0.0, 0.0), mu_fiber=0.6)
    sim.d.node_v.assign(v_n[None])

    def momentum():
        return sphere_mass(r) * sim.grain_velocities()[0] + m_n @ sim.node_velocities()

    p0 = momentum()
    touched = False
    for _ in range(60):
        sim.step(100)
        touched |= bool(sim.grain_forces().any())
        np.testing.assert_allclose(momentum(), p0, rtol=0, atol=1e-13)
    assert touched and not sim.grain_forces().any()  # it hit the fiber and left it
    assert np.abs(sim.node_velocities() - v_n).max() > 1e-2  # the nodes took a real share of the impulse
