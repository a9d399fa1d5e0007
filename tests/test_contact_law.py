"""Contact law against analytic results (SPEC §2, §5): restitution, Coulomb threshold, resting
weight, energy conservation."""

import math

import numpy as np
import pytest

from simkit import make_sim, sphere_mass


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
    x, r = sim.grain_positions(), sim.m.grain_radius.numpy()[0]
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
