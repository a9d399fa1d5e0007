"""Contact geometry and contact law: grain-grain, grain-wall, grain-fiber and fiber-fiber.

Functions only (`step.step` calls them): every contact of the step is evaluated from the
positions and velocities at its start, which no thread of the step writes. Each grain's forces
are summed by that grain's threads alone (no atomics on grains), in a fixed order (see
`grain_contacts`). Both grains of a pair evaluate it, each with its copy of the tangential
history; the law is written so that the two copies and the two forces are exactly opposite.
Reactions on fiber nodes and on the top wall are scattered with atomics; the force from grains
on each segment is also summed into a per-step accumulator (drag, lift) that the driver averages
over an output interval.
"""

import warp as wp

from .common import (
    HALF,
    MAX_FIBER_CONTACTS,
    FIBER_DONE,
    OVERFLOW_FIBER_CONTACTS,
    ONE,
    TWO,
    ZERO,
    Grain,
    Params,
    load_grain,
    await_step,
    contact_law,
    group_or,
    closest_on_segment,
    fiber_owns,
    min_image,
    node_inv_mass_at,
    normal_damping,
    perp,
    scatter_to_segment,
    segment_spin,
    vec4d,
    vec4i,
)


@wp.func
def segment_gap(prm: Params, xi: wp.vec2d, ri: wp.float64, x0: wp.vec2d, x1: wp.vec2d):
    """(t, overlap) of the grain at xi (radius ri) with the segment x0-x1: parameter of the closest
    point of the axis and r_i + r_f - distance (> 0 in contact)."""
    c = closest_on_segment(xi, x0, x1, prm.box_length)
    return wp.vec2d(c[0], ri + prm.fiber_radius - wp.sqrt(c[1]))


@wp.struct
class Partner:
    """What grain i's list slot needs of its partner j (and the slot's tangential history),
    loaded one slot ahead of its use so that the loads overlap the previous slot's arithmetic."""

    x: wp.vec2d
    v: wp.vec2d
    w: wp.float64
    r: wp.float64
    m_inv: wp.float64
    hist: wp.float64


@wp.func
def load_partner(
    grain_rm: wp.array2d(dtype=wp.vec2d),
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    nbr_hist: wp.array3d(dtype=wp.float64),
    w: int,
    i: int,
    k: int,
    j: int,
):
    """Partner j of grain i's list slot k, with the slot's history."""
    p = Partner()
    p.x = grain_x[w, j]
    p.v = grain_v[w, j]
    p.w = grain_w[w, j]
    rm = grain_rm[w, j]  # radius and inverse mass in one load
    p.r = rm[0]
    p.m_inv = rm[1]
    p.hist = nbr_hist[w, k, i]
    return p


@wp.func
def grain_pair(prm: Params, p: Partner, xi: wp.vec2d, vi: wp.vec2d, wi: wp.float64, ri: wp.float64, mi_inv: wp.float64):
    """(F_x, F_y, torque, new tangential history) on grain i from its partner p, normal n from p
    to i, tangent t = perp(n). Every term is symmetric in (i, j) up to exact sign changes, so j's
    evaluation of the pair gives exactly the opposite force."""
    dx = min_image(xi - p.x, prm.box_length)
    dist = wp.length(dx)
    delta = ri + p.r - dist
    out = wp.vec4d(ZERO, ZERO, ZERO, ZERO)
    if delta > ZERO:
        n = dx / dist
        t = perp(n)
        li = ri - HALF * delta
        lj = p.r - HALF * delta
        vrel = vi - p.v
        vt = wp.dot(vrel, t) - (wi * li + p.w * lj)
        kn = TWO * prm.young * (ri * p.r) / (ri + p.r)
        m_eff = ONE / (mi_inv + p.m_inv)
        law = contact_law(
            delta, wp.dot(vrel, n), vt, kn, normal_damping(prm, kn, m_eff), prm.kt_ratio * kn, prm.mu_grain,
            p.hist, prm.dt,
        )
        f = n * law[0] + t * law[1]
        out = wp.vec4d(f[0], f[1], -(li * law[1]), law[2])
    return out


@wp.func
def slot_force(nbr_hist: wp.array3d(dtype=wp.float64), w: int, i: int, k: int, f: wp.vec4d):
    """Store list slot k's new tangential history; return its force and torque on grain i."""
    nbr_hist[w, k, i] = f[3]
    return wp.vec3d(f[0], f[1], f[2])


@wp.func
def wall_contacts(
    prm: Params,
    mi_inv: wp.float64,
    wall_y: wp.array(dtype=wp.float64),
    wall_v: wp.array(dtype=wp.float64),
    wall_hist: wp.array3d(dtype=wp.float64),
    wall_f: wp.array(dtype=wp.float64),
    floor_acc: wp.array2d(dtype=wp.float64),
    w: int,
    i: int,
    xi: wp.vec2d,
    vi: wp.vec2d,
    wi: wp.float64,
    ri: wp.float64,
):
    """(F_x, F_y, torque) on grain i from the bottom wall at y = 0 (normal +y) and the top wall at
    wall_y (normal -y, only under a top pressure); k_n = 2 E_c r_i. The floor's normal force is
    summed per grain (floor_acc), the top wall's into wall_f."""
    kw = TWO * prm.young * ri
    cw = normal_damping(prm, kw, ONE / mi_inv)
    kwt = prm.kt_ratio * kw
    f = wp.vec2d(ZERO, ZERO)
    tau = ZERO
    h = ZERO
    delta = ri - xi[1]
    if delta > ZERO:
        li = ri - HALF * delta
        # n = (0, 1), t = (-1, 0)
        law = contact_law(delta, vi[1], -vi[0] - wi * li, kw, cw, kwt, prm.mu_grain, wall_hist[w, i, 0], prm.dt)
        h = law[2]
        f += wp.vec2d(-law[1], law[0])
        tau -= li * law[1]
        floor_acc[w, i] = floor_acc[w, i] + law[0]  # per grain: no atomics on one shared address
    wall_hist[w, i, 0] = h
    h = ZERO
    if prm.top_pressure > ZERO:
        delta = xi[1] + ri - wall_y[w]
        if delta > ZERO:
            li = ri - HALF * delta
            # n = (0, -1), t = (1, 0)
            law = contact_law(
                delta, -(vi[1] - wall_v[w]), vi[0] - wi * li, kw, cw, kwt, prm.mu_grain, wall_hist[w, i, 1], prm.dt
            )
            h = law[2]
            f += wp.vec2d(law[1], -law[0])
            tau -= li * law[1]
            wp.atomic_add(wall_f, w, law[0])
    wall_hist[w, i, 1] = h
    return wp.vec3d(f[0], f[1], tau)


@wp.func
def fiber_touching(
    prm: Params,
    n_seg: int,
    node_x: wp.array2d(dtype=wp.vec2d),
    seg_cand: wp.array3d(dtype=wp.int32),
    w: int,
    i: int,
    gr: Grain,
    g: int,
    threads: int,
):
    """Thread g's share of grain i's (state gr) segment candidates, k = g, g + threads, ...: bit k
    set where the grain overlaps segment k and owns that contact (a contact at a junction counted
    once, `fiber_owns`); the shares are or-ed over the grain's threads (`group_or`)."""
    k = g
    s_next = int(0)
    if k < gr.n_seg:
        s_next = seg_cand[w, i, k]
    bits = int(0)
    while k < gr.n_seg:  # not unrolled to MAX_SEGMENTS: on CUDA that hoisted 12 slots' loads and spilled
        s = s_next
        if k + threads < gr.n_seg:  # the next candidate loaded during this one's test
            s_next = seg_cand[w, i, k + threads]
        gap = segment_gap(prm, gr.x, gr.r, node_x[w, s], node_x[w, s + 1])
        if gap[1] > ZERO:
            if fiber_owns(node_x, w, s, n_seg, gap[0], gr.x, prm.box_length):
                bits = bits | (1 << k)
        k += threads
    return bits


@wp.func
def fiber_contacts(
    prm: Params,
    node_inv_mass: wp.array2d(dtype=wp.float64),
    n_seg: int,
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    seg_cand: wp.array3d(dtype=wp.int32),
    fc_seg: wp.array3d(dtype=wp.int32),
    fc_hist: wp.array3d(dtype=wp.float64),
    node_f: wp.array2d(dtype=wp.vec2d),
    seg_acc: wp.array2d(dtype=wp.vec2d),
    overflow: wp.array(dtype=wp.int32),
    w: int,
    i: int,
    gr: Grain,
    active: int,
):
    """(F_x, F_y, torque) on grain i (its state gr, with segment candidates) from the fiber: the
    contacts of its candidate segments k with bit k of active set (`fiber_touching`), each with the
    tangential history found by segment id or handed over by a neighbouring segment it slid from;
    the reaction goes to the segment's nodes (force split, tangential moment as a couple) and to
    its drag/lift accumulator."""
    xi = gr.x
    vi = gr.v
    wi = gr.w
    ri = gr.r
    f = wp.vec2d(ZERO, ZERO)
    tau = ZERO
    nc = gr.n_seg
    old_seg = vec4i()
    old_h = vec4d()
    for q in range(MAX_FIBER_CONTACTS):
        old_seg[q] = fc_seg[w, i, q]
        old_h[q] = fc_hist[w, i, q]
    claimed = int(0)
    n_new = int(0)
    left = active
    # the contacts in candidate order, one a pass: the grains of a warp evaluate their first
    # contacts in one pass of the law, their second ones in the next (not one pass for each
    # candidate index that some grain of the warp touches)
    while left != 0:
        k = int(0)
        while ((left >> k) & 1) == 0:
            k += 1
        left = left & (left - 1)
        s = seg_cand[w, i, k]
        slot = int(-1)
        for q in range(MAX_FIBER_CONTACTS):
            if old_seg[q] == s:
                slot = q
        if slot < 0:
            for q in range(MAX_FIBER_CONTACTS):
                so = old_seg[q]
                if slot < 0 and so >= 0 and (so == s - 1 or so == s + 1) and ((claimed >> q) & 1) == 0:
                    still = int(0)
                    for kk in range(nc):
                        if seg_cand[w, i, kk] == so and ((active >> kk) & 1) == 1:
                            still = 1
                    if still == 0:
                        slot = q
        hist = ZERO
        for q in range(MAX_FIBER_CONTACTS):  # old_h[slot] with a constant index: kept in registers
            if q == slot:
                hist = old_h[q]
                claimed = claimed | (1 << q)
        x0 = node_x[w, s]
        x1 = node_x[w, s + 1]
        v0 = node_v[w, s]
        v1 = node_v[w, s + 1]
        gap = segment_gap(prm, xi, ri, x0, x1)  # again: cheaper than keeping it from `fiber_touching`
        tp = gap[0]
        delta = gap[1]
        d = min_image(xi - (x0 + (x1 - x0) * tp), prm.box_length)
        n = d / wp.length(d)
        t = perp(n)
        li = ri - HALF * delta
        lf = prm.fiber_radius - HALF * delta
        vrel = vi - (v0 * (ONE - tp) + v1 * tp)
        vt = wp.dot(vrel, t) - (wi * li + segment_spin(x0, x1, v0, v1) * lf)
        kn = TWO * prm.young * ri * prm.fiber_radius / (ri + prm.fiber_radius)
        m_eff = ONE / (gr.m_inv + node_inv_mass_at(node_inv_mass, w, s, tp))
        law = contact_law(
            delta, wp.dot(vrel, n), vt, kn, normal_damping(prm, kn, m_eff), prm.kt_ratio * kn, prm.mu_fiber,
            hist, prm.dt,
        )
        fg = n * law[0] + t * law[1]
        f += fg
        tau -= li * law[1]
        # reaction -fg at the fiber surface: force split on the nodes, tangential moment as a couple
        scatter_to_segment(node_f, w, s, tp, -fg, -lf * law[1], x0, x1)
        wp.atomic_add(seg_acc, w, s, -fg)
        if n_new < MAX_FIBER_CONTACTS:
            fc_seg[w, i, n_new] = s
            fc_hist[w, i, n_new] = law[2]
            n_new += 1
        else:
            wp.atomic_or(overflow, w, OVERFLOW_FIBER_CONTACTS)
    forget_fiber_contacts(fc_seg, fc_hist, w, i, n_new)
    return wp.vec3d(f[0], f[1], tau)


@wp.func
def forget_fiber_contacts(fc_seg: wp.array3d(dtype=wp.int32), fc_hist: wp.array3d(dtype=wp.float64), w: int, i: int,
                          first: int):
    """Grain i's fiber-contact slots from `first` on emptied (the contacts are packed from slot 0)."""
    for q in range(MAX_FIBER_CONTACTS):  # a constant range, unrolled: not a loop of address arithmetic
        if q >= first:
            fc_seg[w, i, q] = -1
            fc_hist[w, i, q] = ZERO


@wp.func
def fiber_grain_contacts(
    prm: Params,
    grain_rm: wp.array2d(dtype=wp.vec2d),
    grain_inv_inertia: wp.array2d(dtype=wp.float64),
    node_inv_mass: wp.array2d(dtype=wp.float64),
    n_nodes: int,
    fiber_lanes: int,
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    fiber_grains: wp.array2d(dtype=wp.int32),
    n_fiber_grains: int,
    seg_cand: wp.array3d(dtype=wp.int32),
    seg_count: wp.array2d(dtype=wp.int32),
    fc_seg: wp.array3d(dtype=wp.int32),
    fc_hist: wp.array3d(dtype=wp.float64),
    node_f: wp.array2d(dtype=wp.vec2d),
    seg_acc: wp.array2d(dtype=wp.vec2d),
    overflow: wp.array(dtype=wp.int32),
    lane_bits: wp.array3d(dtype=wp.int32),
    grain_fib: wp.array2d(dtype=wp.vec3d),
    w: int,
    lane: wp.vec2i,
):
    """The grain-fiber contacts of world w, by the threads of the fiber's block (lane: this
    thread's index in it, its size): the grains with segment candidates (fiber_grains[w, q], q <
    n_fiber_grains) in groups of fiber_lanes consecutive threads, group c taking q = c, c +
    lane[1] / fiber_lanes, ...; a group tests its grain's candidates together (`fiber_touching`)
    and its last thread runs their contact law (`fiber_contacts`), the force and torque on the
    grain left in grain_fib[w, i] for the grain's own thread to add."""
    g = lane[0] % fiber_lanes
    q = lane[0] // fiber_lanes
    while q < n_fiber_grains:  # the same q for the threads of a group: they meet at `group_or`
        i = fiber_grains[w, q]
        gr = load_grain(grain_x, grain_v, grain_w, grain_rm, grain_inv_inertia, grain_x_build, seg_count, fc_seg,
                        w, i)
        touching = group_or(fiber_touching(prm, n_nodes - 1, node_x, seg_cand, w, i, gr, g, fiber_lanes),
                            lane_bits, w, i, g, fiber_lanes)
        if g == fiber_lanes - 1:
            grain_fib[w, i] = fiber_contacts(prm, node_inv_mass, n_nodes - 1, node_x, node_v, seg_cand, fc_seg,
                                             fc_hist, node_f, seg_acc, overflow, w, i, gr, touching)
        q += lane[1] // fiber_lanes


@wp.func
def grain_contacts(
    prm: Params,
    grain_rm: wp.array2d(dtype=wp.vec2d),
    slot_threads: int,
    load_ahead: int,
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    wall_y: wp.array(dtype=wp.float64),
    wall_v: wp.array(dtype=wp.float64),
    nbr: wp.array3d(dtype=wp.int32),
    count: int,
    nbr_hist: wp.array3d(dtype=wp.float64),
    wall_hist: wp.array3d(dtype=wp.float64),
    fc_seg: wp.array3d(dtype=wp.int32),
    fc_hist: wp.array3d(dtype=wp.float64),
    grain_fib: wp.array2d(dtype=wp.vec3d),
    wall_f: wp.array(dtype=wp.float64),
    floor_acc: wp.array2d(dtype=wp.float64),
    overflow: wp.array(dtype=wp.int32),
    barrier: wp.array2d(dtype=wp.int32),
    step: int,
    w: int,
    i: int,
    gr: Grain,
    g: int,
):
    """Thread g's part of the contact force and torque (F_x, F_y, torque) on grain i (its state gr),
    to be summed over its slot_threads threads (`common.group_sum`): the list slots k = g,
    g + slot_threads, ... in slot order, on thread 0 then the walls, on the last thread the fiber
    contacts' force added to them, once the fiber's block has left it in grain_fib (FIBER_DONE:
    `fiber_grain_contacts`, run before the grains on the CPU). One thread a grain (the CPU, a GPU's
    batch) sums the even and the odd slots apart, so that it adds in the order of two threads:
    (even slots + walls) + (odd slots + fiber), bitwise two threads' result. With load_ahead = 1
    (a GPU) each slot's partner is loaded during the law of the slot before; the same arithmetic."""
    xi = gr.x
    vi = gr.v
    wi = gr.w
    ri = gr.r
    mi_inv = gr.m_inv
    f0 = wp.vec3d(ZERO, ZERO, ZERO)  # this thread's slots (one thread: the even ones), then the walls
    f1 = wp.vec3d(ZERO, ZERO, ZERO)  # one thread: the odd slots; the last thread: the fiber
    if load_ahead == 0:  # a CPU core overlaps the slots' loads by itself: no loads ahead (they cost it 5 %)
        for k in range(g, count, slot_threads):
            pair = slot_force(nbr_hist, w, i, k, grain_pair(prm, load_partner(
                grain_rm, grain_x, grain_v, grain_w, nbr_hist, w, i, k, nbr[w, k, i]),
                xi, vi, wi, ri, mi_inv))
            if slot_threads == 1 and k % 2 == 1:
                f1 += pair
            else:
                f0 += pair
    else:
        k = g
        ahead = Partner()
        if k < count:
            ahead = load_partner(grain_rm, grain_x, grain_v, grain_w, nbr_hist, w, i, k, nbr[w, k, i])
        while k < count:  # slots k = g, g + slot_threads, ..., the next slot's partner loaded first
            p = ahead
            k_next = k + slot_threads
            if k_next < count:
                ahead = load_partner(grain_rm, grain_x, grain_v, grain_w, nbr_hist, w, i, k_next,
                                     nbr[w, k_next, i])
            pair = slot_force(nbr_hist, w, i, k, grain_pair(prm, p, xi, vi, wi, ri, mi_inv))
            if slot_threads == 1 and k % 2 == 1:
                f1 += pair
            else:
                f0 += pair
            k = k_next
    if g == 0:
        f0 += wall_contacts(prm, mi_inv, wall_y, wall_v, wall_hist, wall_f, floor_acc, w, i, xi, vi, wi, ri)
    if g == slot_threads - 1:
        fib = wp.vec3d(ZERO, ZERO, ZERO)
        if gr.n_seg > 0:
            await_step(barrier, overflow, w, FIBER_DONE, step + 1, 0)
            fib = grain_fib[w, i]
        elif gr.fc0 >= 0:  # no candidate left: forget the contacts (packed from slot 0)
            forget_fiber_contacts(fc_seg, fc_hist, w, i, 0)
        f1 += fib
    return f0 + f1
