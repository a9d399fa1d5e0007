"""Fiber model against beam theory, and the grain-fiber contact at junctions (SPEC §2, §5)."""

import math

import numpy as np
import pytest
import warp as wp

from warpfiber.kernels.fiber import fiber_items, self_pair

from simkit import make_sim, sphere_mass, straight_fiber

E_F = 1e5  # fiber modulus of these tests
D_F = 0.5
I_F = math.pi * D_F**4 / 64
A_F = math.pi * D_F**2 / 4


def clamped_fiber(n_seg, load):
    """Horizontal fiber clamped at nodes 0 and 1 (kinematic), a static load on the tip node,
    one grain parked on the floor far away; gravity off, local damping for a quasi-static answer."""
    kin = np.zeros(n_seg + 1, np.int32)
    kin[:2] = 1
    fiber = straight_fiber((2.0, 10.0), (1.0, 0.0), n_seg, eta_young=E_F, kinematic=kin)
    sim = make_sim([[30.0, 0.5]], [0.5], fiber=fiber, box_length=60.0, dt=5e-4, gravity=(0.0, 0.0),
                   local_damping=0.8)
    ext = np.zeros((1, n_seg + 1, 2))
    ext[0, -1] = load
    sim.d.node_f_ext.assign(ext)
    return sim, fiber


def run_static(sim, max_steps=200000, tol=1e-8):
    """Step until the nodes stop moving (max node speed below tol)."""
    for _ in range(max_steps // 5000):
        sim.step(5000)
        if np.abs(sim.node_velocities()).max() < tol:
            return
    raise AssertionError("fiber did not reach a static state")


def test_cantilever_tip_deflection():
    """Tip force F on a chain clamped at its first segment: the joint at node j carries
    M_j = F (x_N - x_j) and turns by M_j / k_b, so the tip moves F l^2 / k_b * sum_{m=1..M} m^2
    (M free segments) -> F L^3 / (3 E I) as M grows, with relative error (1 + 1/M)(1 + 1/(2M)) - 1."""
    n_seg = 20
    m = n_seg - 1
    l_f = 0.5005
    k_b = E_F * I_F / l_f
    force = 1e-3  # tip deflection ~1e-3 L: geometric nonlinearity ~1e-6
    sim, fiber = clamped_fiber(n_seg, (0.0, -force))
    run_static(sim)
    tip = sim.node_positions()[-1] - fiber["node_x"][-1]
    discrete = force * l_f**2 / k_b * m * (m + 1) * (2 * m + 1) / 6
    continuum = force * (m * l_f) ** 3 / (3 * E_F * I_F)
    assert -tip[1] == pytest.approx(discrete, rel=1e-4)
    assert 1.0 < -tip[1] / continuum < (1 + 1 / m) * (1 + 0.5 / m) + 2e-3


def test_fiber_held_at_middle_under_uniform_load():
    """The drag's loading, small deflection: a free fiber of 2M segments held at its middle node
    (kinematic), a uniform transverse load q lumped on the nodes as their masses (q l_f, q l_f / 2
    at the ends). The lumped loads give each joint the continuum's moment M_i = q (x_M - x_i)^2 / 2;
    joint i turns by M_i / k_b, the middle joint by twice a half's slope (M_0 / (2 k_b) per half),
    so each end moves sum_i M_i / K_i (M - i) l_f = q l^4 / (2 E I) [M^3 / 2 + (M - 1)^2 M^2 / 4]
    = q (M l_f)^4 / (8 E I) (1 + 1/M^2): 6.25% above the continuum at the YADE bed's M = 4."""
    n_seg = 8
    half = n_seg // 2
    l_f = 0.5005
    q = 8e-3 * E_F * I_F / (half * l_f) ** 3  # end deflection ~1e-3 L/2: geometric nonlinearity ~1e-6
    kin = np.zeros(n_seg + 1, np.int32)
    kin[half] = 1
    fiber = straight_fiber((2.0, 10.0), (1.0, 0.0), n_seg, eta_young=E_F, kinematic=kin)
    sim = make_sim([[30.0, 0.5]], [0.5], fiber=fiber, box_length=60.0, dt=5e-4, gravity=(0.0, 0.0),
                   local_damping=0.8)
    ext = np.zeros((1, n_seg + 1, 2))
    ext[0, :, 1] = -q * l_f
    ext[0, [0, -1], 1] *= 0.5
    sim.d.node_f_ext.assign(ext)
    run_static(sim)
    ends = fiber["node_x"][[0, -1], 1] - sim.node_positions()[[0, -1], 1]
    m = half
    discrete = q * l_f**4 / (2 * E_F * I_F) * (m**3 / 2 + (m - 1) ** 2 * m**2 / 4)
    assert discrete == pytest.approx(q * (m * l_f) ** 4 / (8 * E_F * I_F) * (1 + 1 / m**2), rel=1e-12)
    # the static answer to 1e-4: run_static leaves speeds < 1e-8 against deflections ~2e-3
    np.testing.assert_allclose(ends, discrete, rtol=1e-4)


def test_axial_stiffness():
    """Tip force along the axis: each free segment stretches F / k_a, k_a = E_f A_f / l_f."""
    n_seg = 10
    l_f = 0.5005
    force = 1.0
    sim, fiber = clamped_fiber(n_seg, (force, 0.0))
    run_static(sim)
    stretch = sim.node_positions()[-1, 0] - fiber["node_x"][-1, 0]
    assert stretch == pytest.approx((n_seg - 1) * force / (E_F * A_F / l_f), rel=1e-3)


def single_contact_force(grain_x, r, fiber):
    """Contact force on a grain at rest against a kinematic fiber after one step (no gravity)."""
    sim = make_sim([grain_x], [r], fiber=fiber, gravity=(0.0, 0.0), mu_fiber=0.6)
    sim.step(1)
    return sim, sim.grain_forces()[0]


def bent_fiber(angle_deg):
    """Two kinematic segments meeting at node 1 with a bend of angle_deg."""
    l_f = 0.5005
    a = math.radians(angle_deg)
    p0 = np.array([5.0, 5.0])
    p1 = p0 + (l_f, 0.0)
    p2 = p1 + l_f * np.array([math.cos(a), math.sin(a)])
    f = straight_fiber(p0, (1, 0), 2, kinematic=np.ones(3))
    f["node_x"] = np.stack([p0, p1, p2])
    return f


def test_junction_contact_counted_once_convex_corner():
    """A grain on the outside of a bend touches the junction node only: both segments clamp to
    that node, yet the force must be the one contact k_n delta along the node-grain line."""
    fiber = bent_fiber(60.0)
    node = fiber["node_x"][1]
    u = np.array([0.5, -math.sqrt(0.75)])  # projects beyond segment 0 and before segment 1
    r, delta, rf = 0.5, 1e-3, 0.25
    _, f = single_contact_force(node + (r + rf - delta) * u, r, fiber)
    kn = 2 * 1e5 * r * rf / (r + rf)
    np.testing.assert_allclose(f, kn * delta * u, rtol=1e-6, atol=1e-12)


def test_junction_contact_counted_once_straight():
    """A grain pressed onto a straight fiber just past a junction projects inside the next
    segment and onto the end of the previous one: one contact, force k_n delta."""
    fiber = straight_fiber((5.0, 5.0), (1, 0), 4, kinematic=np.ones(5))
    node = fiber["node_x"][2]
    r, delta, rf = 0.5, 1e-3, 0.25
    sim, f = single_contact_force(node + (1e-4, r + rf - delta), r, fiber)
    kn = 2 * 1e5 * r * rf / (r + rf)
    np.testing.assert_allclose(f, (0.0, kn * delta), rtol=1e-6, atol=1e-12)
    # the reaction on the nodes balances the grain force
    np.testing.assert_allclose(sim.take_segment_force_sum()[0].sum(axis=0), -f, rtol=1e-12)


def test_history_survives_junction_crossing():
    """A sphere rolls without slip along a static horizontal fiber under gravity tilted by alpha:
    the tangential spring holds F_t = (2/7) m g sin(alpha), i.e. history h = F_t / k_t, and the
    contact point moves along the fiber. When it passes onto the next segment the history must be
    handed over; restarting from zero would drop |h| to |v_t| dt ~ 0 for that step."""
    mu, r, rf, alpha = 0.5, 0.5, 0.25, 0.2
    g = (math.sin(alpha), -math.cos(alpha))
    fiber = straight_fiber((2.0, 5.0), (1, 0), 30, kinematic=np.ones(31))
    kn = 2 * 1e5 * r * rf / (r + rf)
    y = 5.0 + r + rf - sphere_mass(r) * math.cos(alpha) / kn
    sim = make_sim([[3.3, y]], [r], fiber=fiber, box_length=40.0, dt=1e-4, mu_fiber=mu, damping_ratio=0.7,
                   gravity=g)
    h_roll = 2 / 7 * sphere_mass(r) * math.sin(alpha) / (2 / 7 * kn)
    # start in the rolling state (spring already at F_t), so the undamped tangential spring does not ring
    slots = np.full((1, 1, 4), -1, np.int32)
    slots[0, 0, 0] = 2
    sim.d.fc_seg.assign(slots)
    hist = np.zeros((1, 1, 4))
    hist[0, 0, 0] = -h_roll
    sim.d.fc_hist.assign(hist)
    crossings = 0
    prev_seg, prev_h = None, None
    for _ in range(30000):  # 3 time units: the sphere rolls ~0.64 d and crosses a junction
        sim.step(1)
        seg = int(sim.d.fc_seg.numpy()[0, 0, 0])
        h = float(sim.d.fc_hist.numpy()[0, 0, 0])
        if prev_seg is not None and seg != prev_seg and seg >= 0 and prev_seg >= 0:
            crossings += 1
            assert abs(h) > 0.9 * abs(prev_h)
        prev_seg, prev_h = seg, h
    assert crossings >= 1
    assert abs(prev_h) == pytest.approx(h_roll, rel=0.05)


def test_fiber_self_contact_between_segments_sharing_no_node():
    """A fiber folded into a U: segment 1 (adjacent to both legs, excluded) at its rest length
    l_f > 2 r_f, segment 2 tilted so that its far end lies over node 0 at 2 r_f - delta: one
    contact of stiffness k_n = E_c r_f pushes them apart, and momentum is exchanged between the
    touching nodes only (no springs, no gravity, at rest)."""
    rf, delta, dt, l_f = 0.25, 1e-3, 1e-5, 0.5005
    gap = 2 * rf - delta
    nodes = np.array([[5.0, 5.0], [5.0 + l_f, 5.0], [5.0 + l_f, 5.0 + l_f], [5.0, 5.0 + gap]])
    fiber = straight_fiber((5.0, 5.0), (1, 0), 3)
    fiber.update(node_x=nodes, k_axial=0.0, k_bend=0.0)
    sim = make_sim([[15.0, 0.5]], [0.5], fiber=fiber, gravity=(0.0, 0.0), dt=dt)
    sim.step(1)
    v = sim.node_velocities()
    m = fiber["node_mass"]
    impulse = 1e5 * rf * delta * dt
    np.testing.assert_allclose(v[0], (0.0, -impulse / m[0]), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(v[3], (0.0, impulse / m[3]), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(v[1:3], 0.0, atol=1e-15)


@wp.kernel
def _self_pairs(n_seg: int, out: wp.array(dtype=wp.vec2i)):
    j = wp.tid()
    out[j] = self_pair(n_seg, j)


@pytest.mark.parametrize("n_seg", [1, 2, 3, 4, 5, 17, 60])
def test_fiber_items_take_every_pair_sharing_no_node_once_in_row_major_order(n_seg):
    """The step's fiber items (`fiber_items`, `self_pair`) evaluate each pair of segments (a, b),
    b >= a + 2, exactly once, in the order a, then b (the order in which a CPU step adds their
    forces), and items past fiber_items(n_seg) none."""
    n = fiber_items(n_seg)
    out = wp.zeros(n + 3, dtype=wp.vec2i, device="cpu")
    wp.launch(_self_pairs, dim=n + 3, inputs=[n_seg, out], device="cpu")
    pairs = out.numpy()
    assert [tuple(p) for p in pairs if p[0] >= 0] == [(a, b) for a in range(n_seg) for b in range(a + 2, n_seg)]
    assert (pairs[n:] == -1).all()
    assert (pairs[:min(2, n)] == -1).all()  # items 0 and 1 carry only the chain's springs


def test_self_contact_across_a_node_folded_beyond_90_degrees():
    """Segments 0 and 2 (sharing no node) at a node folded by 120 degrees: node 1, the end of
    segment 0, lies at l sin 60 < 2 r_f from the middle of segment 2, and that contact must act
    from its first touch (the junction of segments 0 and 1 must not hand it to segment 1, whose
    pair with segment 2 is never evaluated). Force k_n delta on node 1, shared (1 - t, t) = (1/2,
    1/2) between nodes 2 and 3; at rest, no springs, no gravity: one step gives v = dt F / m. A
    straight fiber whose middle segment is shorter than 2 r_f has no contact: the end nodes of
    segment 1 are segment 1's, not a fold."""
    rf, l_f, dt = 0.25, 0.5005, 1e-5
    u = np.array([math.cos(math.radians(120)), math.sin(math.radians(120))])
    n1 = np.array([5.0, 5.0])
    nodes = np.stack([n1 - (l_f, 0.0), n1, n1 + (l_f, 0.0), n1 + (l_f, 0.0) + l_f * u])
    pb = nodes[2] + 0.5 * l_f * u  # n1's projection on segment 2: t = cos 60 = 1/2
    dist = np.linalg.norm(n1 - pb)
    assert dist == pytest.approx(l_f * math.sin(math.radians(60)))
    n = (n1 - pb) / dist
    force = 1e5 * rf * (2 * rf - dist) * n
    fiber = straight_fiber(nodes[0], (1, 0), 3)
    fiber.update(node_x=nodes, k_axial=0.0, k_bend=0.0)
    sim = make_sim([[15.0, 0.5]], [0.5], fiber=fiber, gravity=(0.0, 0.0), dt=dt)
    sim.step(1)
    v, m = sim.node_velocities(), fiber["node_mass"]
    np.testing.assert_allclose(v[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(v[1], dt * force / m[1], rtol=1e-9)
    np.testing.assert_allclose(v[2], -0.5 * dt * force / m[2], rtol=1e-9)
    np.testing.assert_allclose(v[3], -0.5 * dt * force / m[3], rtol=1e-9)

    straight = straight_fiber((5.0, 5.0), (1, 0), 3)
    short = straight["node_x"].copy()
    short[2:] -= (0.02, 0.0)  # segment 1 is 0.4805 < 2 r_f long
    straight.update(node_x=short, k_axial=0.0, k_bend=0.0)
    sim = make_sim([[15.0, 0.5]], [0.5], fiber=straight, gravity=(0.0, 0.0), dt=dt)
    sim.step(1)
    np.testing.assert_allclose(sim.node_velocities(), 0.0, atol=1e-15)


@pytest.mark.parametrize("turn", [89.0, 91.0])
def test_self_contact_across_a_compressed_segment_rises_from_zero(turn):
    """Segments 0 and 2 around a compressed segment 1 (l = 0.47 < 2 r_f) folded by `turn` degrees at
    node 1 and 60 more at node 2 (a U). At 89 degrees the closest points are segment 1's own ends:
    no contact. At 91 node 2 projects inside segment 0, at distance l sin(turn) < l: the contact
    counts its overlap from the joint's distance l, delta = l (1 - sin turn) (7e-5), not from
    2 r_f (0.03, which kicked a soft folded fiber's node off at 7 sqrt(g d) in one step). Force
    k_n delta on node 2, shared (1 - t, t) on nodes 0 and 1, t = 1 + l cos(turn) / l_f; one step
    from rest without springs or gravity: v = dt F / m."""
    rf, l_f, l, dt = 0.25, 0.5005, 0.47, 1e-5
    a, b = math.radians(turn), math.radians(turn + 60.0)
    n1 = np.array([5.0, 5.0])
    n2 = n1 + l * np.array([math.cos(a), math.sin(a)])
    nodes = np.stack([n1 - (l_f, 0.0), n1, n2, n2 + l_f * np.array([math.cos(b), math.sin(b)])])
    fiber = straight_fiber(nodes[0], (1, 0), 3)
    fiber.update(node_x=nodes, k_axial=0.0, k_bend=0.0)
    sim = make_sim([[15.0, 0.5]], [0.5], fiber=fiber, gravity=(0.0, 0.0), dt=dt)
    sim.step(1)
    v, m = sim.node_velocities(), fiber["node_mass"]
    if turn < 90.0:
        np.testing.assert_allclose(v, 0.0, atol=1e-15)
        return
    t = 1.0 + l * math.cos(a) / l_f
    force = 1e5 * rf * l * (1.0 - math.sin(a)) * np.array([0.0, 1.0])  # on node 2, away from segment 0
    np.testing.assert_allclose(v[2], dt * force / m[2], rtol=1e-6)
    np.testing.assert_allclose(v[0], -(1.0 - t) * dt * force / m[0], rtol=1e-6, atol=1e-18)
    np.testing.assert_allclose(v[1], -t * dt * force / m[1], rtol=1e-6)
    np.testing.assert_allclose(v[3], 0.0, atol=1e-15)


def free_chain(n_seg, substeps, dt, young=1e5):
    """A bent free fiber of n_seg segments (its ends stretched, its middle node driven at
    (0.5, 0.2)), gravity on, a tip load, one grain far away: the chain's springs alone act on it."""
    kin = np.zeros(n_seg + 1, np.int32)
    kin[n_seg // 2] = 1
    fiber = straight_fiber((2.0, 10.0), (1.0, 0.0), n_seg, eta_young=young, kinematic=kin)
    rest = fiber["node_x"].copy()
    s = np.linspace(-1.0, 1.0, n_seg + 1)
    fiber["node_x"] = rest + np.stack([0.02 * s ** 3, 0.3 * s ** 2], axis=1)  # bent, the end segments stretched
    sim = make_sim([[40.0, 0.5]], [0.5], fiber=fiber, box_length=60.0, dt=dt, fiber_substeps=substeps)
    sim.set_fiber_mode(kin, drive_v=(0.5, 0.2))
    ext = np.zeros((1, n_seg + 1, 2))
    ext[0, -1] = (0.0, -0.3)
    sim.d.node_f_ext.assign(ext)
    return sim


def test_substepped_chain_is_the_chain_at_the_substep():
    """time.fiber_substeps = n with only the chain's springs, loads and gravity on the fiber is
    symplectic Euler of the chain at dt / n: the same trajectory as n times as many steps at
    dt / n, to rounding (the forces are summed in another order), loads and gravity acting once
    a step in all, the driven node carried as far."""
    dt, n, steps = 4e-4, 4, 300
    split = free_chain(10, n, dt)
    fine = free_chain(10, 1, dt / n)
    split.step(steps)
    fine.step(n * steps)
    moved = np.abs(fine.node_positions() - free_chain(10, 1, dt).node_positions()).max()
    assert moved > 0.1  # the chain travelled and deformed
    assert np.abs(split.node_positions() - fine.node_positions()).max() < 1e-10 * moved
    assert np.abs(split.node_velocities() - fine.node_velocities()).max() < 1e-9


def chain_energy(sim, fiber_k_axial, fiber_k_bend, rest, mass):
    """The chain's spring energies (the time-step study's `fiber_jitter.spring_energy`) and kinetic energy."""
    from test_timestep_scripts import load

    axial, bend = load().spring_energy(sim.node_positions(), fiber_k_axial, fiber_k_bend, rest)
    return axial + bend + 0.5 * (mass[:, None] * sim.node_velocities() ** 2).sum()


def test_substeps_make_the_chain_stable_beyond_its_critical_step():
    """At 1.4 times the chain's critical step 2 / omega_max (`plan.chain_critical_step`) its highest
    mode grows without bound; with 4 sub-steps it is stepped at 0.35 of it, omega_max h = 0.7, and
    its energy stays bounded: symplectic Euler keeps the shadow energy H - (h / 2) omega^2 p q of
    each mode exactly, so from a start at rest the energy H of (x_n, v_n) stays within
    [1 / (1 + omega h / 2), 1 / (1 - omega h / 2)] of the start's (no drive, loads or gravity;
    the chain's lower modes keep tighter bounds). 1 % for the springs' nonlinearity."""
    from warpfiber.plan import chain_critical_step
    from warpfiber.scene import FiberConstants

    n_seg = 8
    probe = straight_fiber((2.0, 10.0), (1.0, 0.0), n_seg)
    crit = chain_critical_step(FiberConstants(E_f=1e5, n_seg=n_seg, rest_length=probe["rest_length"],
                                              k_axial=probe["k_axial"], k_bend=probe["k_bend"], radius=0.25,
                                              node_mass=probe["node_mass"]))
    energies = {}
    for n in (1, 4):
        fiber = straight_fiber((2.0, 10.0), (1.0, 0.0), n_seg)
        fiber["node_x"][::2, 0] += 2e-4  # every other node pushed: the highest axial mode
        sim = make_sim([[40.0, 0.5]], [0.5], fiber=fiber, box_length=60.0, dt=1.4 * crit, gravity=(0.0, 0.0),
                       fiber_substeps=n)
        args = probe["k_axial"], probe["k_bend"], probe["rest_length"], probe["node_mass"]
        e0 = chain_energy(sim, *args)
        ratios = []
        for _ in range(40):
            sim.step(10)
            ratios.append(chain_energy(sim, *args) / e0)
        energies[n] = np.array(ratios)
    assert not energies[1][-1] < 1e3  # blown up (or nan)
    half = 0.5 * 2.0 / crit * (1.4 * crit / 4)  # omega_max h / 2
    assert 1.0 / (1.0 + half) - 0.01 < energies[4].min() and energies[4].max() < 1.0 / (1.0 - half) + 0.01
    assert energies[4].max() > 1.0 / (1.0 - half) - 0.1  # the highest mode was excited


def test_a_grain_hitting_a_substepped_chain_keeps_the_momentum():
    """A grain thrown at the middle of a free fiber (gravity off, no walls in reach): the contact
    force, summed once a step and held over the chain's 4 sub-steps, gives the chain the impulse
    F dt that the grain loses, so the momentum of grain and fiber together is kept to rounding
    through the collision, in which the fiber (about as heavy) took most of the grain's."""
    fiber = straight_fiber((4.0, 10.0), (1.0, 0.0), 8, eta_young=1e6)
    mid = fiber["node_x"][4]
    r = 0.5
    v0 = np.array([0.3, -2.0])
    sim = make_sim([[mid[0] + 0.1, mid[1] + 0.25 + r + 0.05]], [r], fiber=fiber, box_length=60.0, dt=2e-5,
                   gravity=(0.0, 0.0), grain_v=[v0], fiber_substeps=4)
    m_g = float(sphere_mass(r))

    def momentum():
        return m_g * sim.grain_velocities()[0] + (fiber["node_mass"][:, None] * sim.node_velocities()).sum(axis=0)

    p0 = momentum()
    sim.step(5000)
    assert abs(sim.grain_velocities()[0][1]) < 0.25 * abs(v0[1])  # the collision happened
    assert np.abs(momentum() - p0).max() < 1e-12 * np.abs(p0).max()


def test_the_self_contact_candidates_change_no_force():
    """The step evaluates only the collider's self-contact candidates (`build_self_candidates`):
    two legs of a hairpin (no springs, so each leg's nodes move as one, gravity off) 2.2 d apart,
    beyond the candidates' reach sqrt(2) (l_f + 2 r_f) + skin = 1.6, closing at 10 sqrt(g d) with
    a shear of 1, enter the list at the builds on the way, touch, shear and bounce back. Stepped
    with the list and with every pair evaluated each step, the runs agree bitwise (a pair left out
    would add no force and keep a zero history), while the list held fewer pairs than all."""
    legs, turn, gap, l_f = 10, 5, 2.2, 0.5005
    leg = 5.0 + l_f * np.arange(legs + 1)
    arc = np.linspace(-0.5 * np.pi, 0.5 * np.pi, turn + 1)[1:-1]
    nodes = np.concatenate([np.stack([leg, np.full(legs + 1, 5.0)], 1),
                            np.stack([leg[-1] + 0.5 * gap * np.cos(arc), 5.0 + 0.5 * gap * (1 + np.sin(arc))], 1),
                            np.stack([leg[::-1], np.full(legs + 1, 5.0 + gap)], 1)])
    n_seg = len(nodes) - 1
    v = np.zeros_like(nodes)
    v[:legs + 1] = (0.0, 5.0)
    v[-legs - 1:] = (1.0, -5.0)
    fiber = straight_fiber(nodes[0], (1, 0), n_seg)
    fiber.update(node_x=nodes, k_axial=0.0, k_bend=0.0)

    def hairpin():
        sim = make_sim([[18.0, 0.5]], [0.5], fiber=fiber, gravity=(0.0, 0.0), dt=1e-4)
        sim.d.node_v.assign(v[None])
        return sim

    listed, every = hairpin(), hairpin()
    launch = every.pipeline.launch_steps

    def every_pair(n):
        every.d.list_every_self_pair()
        launch(n)

    every.pipeline.launch_steps = every_pair
    lists, touched = set(), False
    for _ in range(100):
        listed.step(20)
        every.step(20)
        d = listed.d
        lists.add(tuple(d.self_cand.numpy()[0, :d.self_count.numpy()[0]]))
        touched |= bool(np.abs(d.self_hist.numpy()[0, :legs, -legs:]).max() > 0)
    assert touched and listed.node_velocities()[0, 1] < 0  # the legs touched, sheared and bounced
    assert len(lists) > 3 and max(map(len, lists)) < fiber_items(n_seg) - n_seg
    a, b = listed.state(), every.state()
    assert all(a[k].tobytes() == b[k].tobytes() for k in a)
