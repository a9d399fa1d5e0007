"""Contact law against analytic results (SPEC §2, §5): restitution, Coulomb threshold, resting
weight, energy conservation."""

import math

import numpy as np
import pytest

from simkit import make_sim, sphere_mass, straight_fiber


def clamped_restitution(zeta):
    """Restitution of the linear spring-dashpot with the no-attraction clamp F_n >= 0: the contact
    ends when F_n = 0, i.e. delta'' = 0, at omega t* = pi - atan(2 beta omega / (omega^2 - beta^2))
    (beta = zeta omega_0, omega = omega_0 sqrt(1 - zeta^2), omega_0 = 1)."""
    b, w = zeta, math.sqrt(1 - zeta**2)
    ts = (math.pi - math.atan2(2 * b * w, w * w - b * b)) / w
    return -math.exp(-b * ts) * (w * math.cos(w * ts) - b * math.sin(w * ts)) / w


@pytest.mark.parametrize("zeta", [0.0, 0.1, 0.3, 0.6])
def test_two_grain_restitution(zeta):
    # contact time pi sqrt(m_eff/k) ~ 7e-3 = 700 steps: discretisation error ~ dt/t_c ~ 1e-3
    sim = make_sim([[5.0, 3.0], [6.02, 3.0]], [0.5, 0.5], grain_v=[[0.5, 0.0], [-0.5, 0.0]],
                   gravity=(0.0, 0.0), damping_ratio=zeta)
    sim.step(4000)
    v = sim.grain_velocities()
    e = -(v[0, 0] - v[1, 0]) / 1.0
    assert e == pytest.approx(clamped_restitution(zeta), rel=5e-3)
    assert abs(v[:, 1]).max() == 0.0  # head-on: no tangential force
    if zeta > 0:  # the plain formula exp(-pi zeta / sqrt(1 - zeta^2)) ignores the clamp and is lower
        assert e > math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))


def segment_inv_mass(t, m0, m1):
    """Inverse mass of a two-node segment (massless rod, point masses m0, m1; inf = kinematic) at
    parameter t for a force normal to it: (1 - t)^2 / m0 + t^2 / m1. It is the rigid rod's
    translation and rotation together: with M = m0 + m1 and the force at a = t l - x_c from the
    centre of mass x_c = l m1 / M, 1/M + a^2 / I with I = l^2 m0 m1 / M is the same sum."""
    return (1 - t) ** 2 / m0 + t**2 / m1


@pytest.mark.parametrize("gamma", [None, 60.0])
@pytest.mark.parametrize("t, m0, m1", [(0.5, 1.0, 1.0), (0.25, 0.5, 2.0), (0.25, 2.0, 0.5), (0.5, math.inf, 1.0)])
def test_grain_segment_restitution(t, m0, m1, gamma):
    """A grain (m = 1) hits a free two-node segment (no springs, frictionless, no gravity) at
    parameter t: the relative normal coordinate of grain and contact point is one damped
    oscillator of mass m_eff = 1 / (1/m + segment_inv_mass), so the normal relative velocity is
    restituted by e(zeta), zeta = c_n / (2 sqrt(k_n m_eff)). With contact.damping_ratio the
    engine's damping mass must be that m_eff (e = e(0.3); the old (1 - t)/m0 + t/m1 gave e 6-10%
    higher here); with an absolute gamma, e checks the segment's response itself.
    Tolerance: the contact lasts t_c = 1170-1540 steps, and symplectic Euler's damping from the
    step-start velocity errs by up to ~1.2 dt / t_c ~ 1e-3 in e (a 1D model of the step); the
    segment turns by ~1e-3 rad during the contact (a slow grain), a geometric error ~1e-4."""
    rf, v0 = 0.25, 0.05
    fiber = straight_fiber((4.0, 5.0), (1, 0), 1, kinematic=[m0 == math.inf, 0])
    fiber.update(node_mass=np.array([1.0 if m0 == math.inf else m0, m1]), k_axial=0.0, k_bend=0.0)
    contact = fiber["node_x"][0] + t * (fiber["node_x"][1] - fiber["node_x"][0])
    sim = make_sim([contact + (0.0, 0.5 + rf + 2.5e-5)], [0.5], fiber=fiber, grain_v=[[0.0, -v0]],
                   gravity=(0.0, 0.0), damping_ratio=0.3, gamma=gamma, mu_fiber=0.0)
    sim.step(2000)
    assert sim.take_segment_force_sum()[0, 0, 1] < 0  # it hit the segment
    sim.step(1000)
    assert not sim.grain_forces().any()  # and left it
    vn = sim.grain_velocities()[0, 1] - sim.node_velocities()[:, 1] @ (1 - t, t)
    kn = 2 * 1e5 * 0.5 * rf / (0.5 + rf)
    m_eff = 1 / (1 + segment_inv_mass(t, m0, m1))
    zeta = 0.3 if gamma is None else gamma / (2 * math.sqrt(kn * m_eff))
    assert vn / v0 == pytest.approx(clamped_restitution(zeta), rel=2e-3)


def test_fiber_self_contact_restitution():
    """Segment 2 of a spring-less fiber falls end-first (node 3) onto segment 0 at t = 1/4: the
    contact's damping mass is 1 / (segment_inv_mass(1/4, m0, m1) + 1/m3) (each side with its own
    t; node 3 is segment 2's end, t = 1), so the normal relative velocity is restituted by
    e(0.3) (the old (1 - t)/m0 + t/m1 gave e 7% higher). Tolerance as for a grain: contact
    ~1350 steps."""
    rf, v0, t, m = 0.25, 0.05, 0.25, np.array([0.5, 2.0, 1.0, 1.0])
    x_a = 5.0 + t * 0.5
    nodes = np.array([[5.0, 5.0], [5.5, 5.0], [x_a, 5.5 + 2 * rf + 2.5e-5], [x_a, 5.0 + 2 * rf + 2.5e-5]])
    fiber = straight_fiber((5.0, 5.0), (1, 0), 3)
    fiber.update(node_x=nodes, node_mass=m, k_axial=0.0, k_bend=0.0)
    sim = make_sim([[15.0, 0.5]], [0.5], fiber=fiber, gravity=(0.0, 0.0), damping_ratio=0.3, mu_fiber=0.0)
    sim.d.node_v.assign(np.array([[[0.0, 0.0], [0.0, 0.0], [0.0, -v0], [0.0, -v0]]]))
    sim.step(3000)
    v = sim.node_velocities()[:, 1]
    assert v[0] < 0 and v[3] > -v0  # they collided
    vn = v[3] - v[:2] @ (1 - t, t)
    assert vn / v0 == pytest.approx(clamped_restitution(0.3), rel=2e-3)


@pytest.mark.parametrize("seam", [False, True])
def test_pair_forces_exactly_opposite(seam):
    """Both grains of a pair evaluate it, each with its own copy of the tangential history: the two
    forces are exactly opposite (Newton's third law to the last bit) and the copies equal, step
    after step, through an oblique impact of unequal spinning grains (the tangential spring
    loaded, then released when they part), also across the periodic seam (the minimum image
    taken from either side)."""
    x0 = 19.7 if seam else 5.0  # box 20: the second grain wraps to x ~ 0.6
    sim = make_sim([[x0, 3.0], [(x0 + 0.86) % 20.0, 3.25]], [0.5, 0.4], grain_v=[[0.3, 0.1], [-0.2, -0.4]],
                   grain_w=[7.0, -3.0], gravity=(0.0, 0.0), mu_grain=0.3, dt=5e-5)
    slid = touching = 0
    for _ in range(300):
        sim.step(2)
        f, s = sim.grain_forces(), sim.state()
        assert np.array_equal(f[0], -f[1])
        touching += bool(f[0].any())
        k0, k1 = list(s["nbr"][0, 0]).index(1), list(s["nbr"][0, 1]).index(0)
        assert s["nbr_hist"][0, 0, k0] == s["nbr_hist"][0, 1, k1]
        slid += bool(s["nbr_hist"][0, 0, k0])
    assert touching > 20 and slid > 20 and not f.any()  # in contact with a loaded tangential spring, then apart


def test_grain_wall_restitution():
    zeta = 0.3
    sim = make_sim([[5.0, 0.51]], [0.5], grain_v=[[0.0, -1.0]], gravity=(0.0, 0.0), damping_ratio=zeta)
    sim.step(3000)
    assert sim.grain_velocities()[0, 1] == pytest.approx(clamped_restitution(zeta), rel=5e-3)


def settle_on_floor(tan_alpha, mu, g=1.0, r=0.5):
    """One sphere at rest on the floor under gravity tilted by alpha (normal load m g cos alpha)."""
    a = math.atan(tan_alpha)
    m = sphere_mass(r)
    delta = m * g * math.cos(a) / (2 * 1e5 * r)
    return a, make_sim([[5.0, r - delta]], [r], gravity=(g * math.sin(a), -g * math.cos(a)), mu_grain=mu,
                       dt=1e-4, damping_ratio=0.7)


@pytest.mark.parametrize("tan_alpha", [0.5, 0.9])
def test_coulomb_threshold_rolling_or_sliding(tan_alpha):
    """A sphere on an incline rolls without slip while the needed friction (2/7) m g sin(alpha)
    stays below mu m g cos(alpha), i.e. tan(alpha) < 7/2 mu, with a = 5/7 g sin(alpha); above the
    threshold it slides with a = g (sin(alpha) - mu cos(alpha)) (mu = 0.2: threshold 0.7)."""
    mu = 0.2
    a, sim = settle_on_floor(tan_alpha, mu)
    sim.step(2000)  # normal and tangential springs settle (0.2 time units)
    v0, t0 = sim.grain_velocities()[0, 0], sim.step_count
    sim.step(5000)
    v1, t1 = sim.grain_velocities()[0, 0], sim.step_count
    acc = (v1 - v0) / ((t1 - t0) * 1e-4)
    slip = v1 + sim.grain_spins()[0] * 0.5  # contact-point velocity (omega < 0 when rolling to +x)
    if tan_alpha < 3.5 * mu:
        assert acc == pytest.approx(5 / 7 * math.sin(a), rel=1e-2)
        assert abs(slip) < 1e-3 * abs(v1)
    else:
        assert acc == pytest.approx(math.sin(a) - mu * math.cos(a), rel=1e-2)
        assert slip > 0.1 * v1


def test_resting_bed_floor_carries_weight():
    rng = np.random.default_rng(1)
    nx, ny, pitch = 8, 6, 1.1  # triangular lattice at the largest diameter: settles in a few time units
    x = np.array([[(i + 0.5 * (j % 2) + 0.25) * pitch, 0.56 + j * pitch * math.sqrt(0.75)]
                  for j in range(ny) for i in range(nx)])
    r = 0.5 * (1 + 0.1 * rng.uniform(-1, 1, len(x)))
    sim = make_sim(x, r, box_length=nx * pitch, dt=2e-4, local_damping=0.3)
    # damped settling until static: the lattice collapses, and a grain left rolling on the surface
    # (no rolling resistance) can take several time units to find its hole
    for _ in range(30):
        sim.step(5000)
        if sim.kinetic_energy() / len(r) < 1e-10:
            break
    assert sim.kinetic_energy() / len(r) < 1e-10, "the bed did not settle in 30 time units"
    sim.set_physics(local_damping=0.0)
    sim.take_floor_force_sum()
    n = 2000
    sim.step(n)
    floor = sim.take_floor_force_sum()[0] / n
    weight = sphere_mass(r).sum()
    assert sim.kinetic_energy() / len(r) < 1e-6  # static by the SPEC §2 criterion
    assert floor == pytest.approx(weight, rel=1e-3)


def potential_energy(sim, young, g):
    """Gravity + elastic energy 1/2 k_n delta^2 of every grain-grain and floor contact (brute force)."""
    x, r = sim.grain_positions(), sim.grain_radii()
    m = sphere_mass(r)
    e = float((m * g * x[:, 1]).sum())
    box = sim.m.box_lengths[0]
    for i in range(len(r)):
        d = x[i] - x[i + 1:]
        d[:, 0] -= box * np.round(d[:, 0] / box)
        delta = r[i] + r[i + 1:] - np.hypot(d[:, 0], d[:, 1])
        k = 2 * young * r[i] * r[i + 1:] / (r[i] + r[i + 1:])
        e += float((0.5 * k * np.clip(delta, 0, None) ** 2).sum())
    wall = np.clip(r - x[:, 1], 0, None)
    return e + float((0.5 * 2 * young * r * wall**2).sum())


def test_undamped_frictionless_energy_conservation():
    """Symplectic Euler conserves energy up to O((omega dt)^2) oscillations: with omega dt = 0.045
    the error stays ~1e-4 of the total; a drift would grow with the number of collisions."""
    rng = np.random.default_rng(2)
    x = np.array([[(i + 0.5) * 1.25, 0.6 + j * 1.25] for j in range(5) for i in range(8)])
    r = 0.5 * (1 + 0.1 * rng.uniform(-1, 1, len(x)))
    v = rng.normal(0, 1.0, (len(x), 2))
    sim = make_sim(x, r, box_length=10.0, grain_v=v, dt=1e-4, damping_ratio=0.0, mu_grain=0.0)

    def energy():
        return sim.kinetic_energy() + potential_energy(sim, 1e5, 1.0)

    e0 = energy()
    errors = []
    for _ in range(10):
        sim.step(2000)
        errors.append(abs(energy() - e0) / e0)
    assert max(errors) < 2e-3
