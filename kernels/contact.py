"""Contact geometry and contact law: grain-grain, grain-wall, grain-fiber and fiber-fiber.

Every force on a grain is gathered by that grain's thread (no atomics on grains): each grain-grain
pair is evaluated once, in the list slot of its lower-index grain, which holds its tangential
history (`slot_contacts`); both grains then sum their pairs in slot order, the higher-index one
reading the pair through its mirror slot, with the wall and fiber contacts (`grain_contacts`).
Reactions on fiber nodes and on the top wall are scattered with atomics; the force from grains on
each segment is also summed into a per-step accumulator (drag, lift) that the driver averages
over an output interval.
"""

import warp as wp

from .common import (
    HALF,
    MAX_FIBER_CONTACTS,
    MAX_SEGMENTS,
    OVERFLOW_FIBER_CONTACTS,
    ONE,
    TWO,
    ZERO,
    Params,
    contact_law,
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
from .fiber import fiber_passive
from .integrate import advance_grain

wp.set_module_options({"enable_backward": False})  # no autodiff: less than half the compile time


@wp.func
def grain_segment_gap(
    prm: Params, xi: wp.vec2d, ri: wp.float64, node_x: wp.array2d(dtype=wp.vec2d), w: int, s: int, n_seg: int
):
    """(t, overlap, owned) of grain i against segment s; owned = contact counted on this segment."""
    q = closest_on_segment(xi, node_x[w, s], node_x[w, s + 1], prm.box_length)
    delta = ri + prm.fiber_radius - wp.sqrt(q[1])
    owned = int(0)
    if delta > ZERO:
        if fiber_owns(node_x, w, s, n_seg, q[0], xi, prm.box_length):
            owned = 1
    return wp.vec3d(q[0], delta, wp.float64(owned))


@wp.kernel
def slot_contacts(
    # Model:
    params: wp.array(dtype=Params),
    grain_radius: wp.array2d(dtype=wp.float64),
    grain_inv_mass: wp.array2d(dtype=wp.float64),
    n_grains: int,
    n_nodes: int,
    slot_threads: int,
    items_per_thread: int,
    # Data in:
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    node_x: wp.array2d(dtype=wp.vec2d),
    nbr: wp.array3d(dtype=wp.int32),
    nbr_count: wp.array2d(dtype=wp.int32),
    seg_cand: wp.array3d(dtype=wp.int32),
    seg_count: wp.array2d(dtype=wp.int32),
    # Data in/out (tangential histories):
    nbr_hist: wp.array3d(dtype=wp.float64),
    # Data out:
    pair_f: wp.array3d(dtype=wp.vec2d),
    pair_t: wp.array3d(dtype=wp.vec2d),
    seg_gap: wp.array3d(dtype=wp.vec3d),
):
    """The contacts of grain i that need no history hand-over, split over slot_threads threads per
    grain, thread g taking list slots k = g, g + slot_threads, ...: for each listed partner j > i,
    the force of the pair on i (pair_f[w, i, k]; -pair_f on j) and the torques on i and on j
    (pair_t[w, i, k]), and the geometry (t, overlap, owned) of each candidate segment slot. One
    thread per slot on a GPU, where the step is bound by the latency of the longest thread; on the
    CPU one thread per items_per_thread consecutive grains (see `Model.items_per_thread`)."""
    w, block, g = wp.tid()
    prm = params[w]
    dt = prm.dt
    for i in range(block * items_per_thread, wp.min((block + 1) * items_per_thread, n_grains)):
        xi = grain_x[w, i]
        vi = grain_v[w, i]
        wi = grain_w[w, i]
        ri = grain_radius[w, i]
        # grain-grain: pair (i, j > i), normal n from j to i, tangent t = perp(n)
        for k in range(g, nbr_count[w, i], slot_threads):
            j = nbr[w, i, k]
            if j > i:
                dx = min_image(xi - grain_x[w, j], prm.box_length)
                rj = grain_radius[w, j]
                dist = wp.length(dx)
                delta = ri + rj - dist
                f = wp.vec2d(ZERO, ZERO)
                tau = wp.vec2d(ZERO, ZERO)
                h = ZERO
                if delta > ZERO:
                    n = dx / dist
                    t = perp(n)
                    li = ri - HALF * delta
                    lj = rj - HALF * delta
                    vrel = vi - grain_v[w, j]
                    vt = wp.dot(vrel, t) - (wi * li + grain_w[w, j] * lj)
                    kn = TWO * prm.young * ri * rj / (ri + rj)
                    m_eff = ONE / (grain_inv_mass[w, i] + grain_inv_mass[w, j])
                    law = contact_law(
                        delta, wp.dot(vrel, n), vt, kn, normal_damping(prm, kn, m_eff), prm.kt_ratio * kn, prm.mu_grain,
                        nbr_hist[w, i, k], dt,
                    )
                    h = law[2]
                    f = n * law[0] + t * law[1]
                    tau = wp.vec2d(-(li * law[1]), -(lj * law[1]))
                nbr_hist[w, i, k] = h
                pair_f[w, i, k] = f
                pair_t[w, i, k] = tau
        # grain-fiber geometry of each candidate segment
        for k in range(g, seg_count[w, i], slot_threads):
            seg_gap[w, i, k] = grain_segment_gap(prm, xi, ri, node_x, w, seg_cand[w, i, k], n_nodes - 1)


@wp.kernel
def grain_contacts(
    # Model:
    params: wp.array(dtype=Params),
    grain_radius: wp.array2d(dtype=wp.float64),
    grain_inv_mass: wp.array2d(dtype=wp.float64),
    grain_inv_inertia: wp.array2d(dtype=wp.float64),
    node_inv_mass: wp.array2d(dtype=wp.float64),
    n_grains: int,
    n_nodes: int,
    n_fiber_items: int,
    items_per_thread: int,
    # Data in:
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    wall_y: wp.array(dtype=wp.float64),
    wall_v: wp.array(dtype=wp.float64),
    nbr: wp.array3d(dtype=wp.int32),
    nbr_count: wp.array2d(dtype=wp.int32),
    nbr_mirror: wp.array3d(dtype=wp.int32),
    seg_cand: wp.array3d(dtype=wp.int32),
    seg_count: wp.array2d(dtype=wp.int32),
    pair_f: wp.array3d(dtype=wp.vec2d),
    pair_t: wp.array3d(dtype=wp.vec2d),
    seg_gap: wp.array3d(dtype=wp.vec3d),
    # Data in/out (grain state, tangential histories):
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    wall_hist: wp.array3d(dtype=wp.float64),
    fc_seg: wp.array3d(dtype=wp.int32),
    fc_hist: wp.array3d(dtype=wp.float64),
    self_hist: wp.array3d(dtype=wp.float64),
    # Data out:
    grain_f: wp.array2d(dtype=wp.vec2d),
    node_f: wp.array2d(dtype=wp.vec2d),
    wall_f: wp.array(dtype=wp.float64),
    floor_acc: wp.array2d(dtype=wp.float64),
    seg_acc: wp.array2d(dtype=wp.vec2d),
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """Total contact force (kept in grain_f) and torque on each grain (grain-grain from
    slot_contacts, walls, fiber), then the grain's time step (`integrate.advance_grain`);
    reactions on fiber nodes and walls. Items i >= n_grains are the fiber's passive forces instead
    (item i - n_grains of `fiber.fiber_passive`), so they cost no launch of their own. Each thread
    takes items_per_thread consecutive items (one on a GPU)."""
    w, block = wp.tid()
    prm = params[w]
    dt = prm.dt
    for i in range(block * items_per_thread, wp.min((block + 1) * items_per_thread, n_grains + n_fiber_items)):
        if i >= n_grains:
            fiber_passive(prm, node_inv_mass, n_nodes, node_x, node_v, self_hist, node_f, w, i - n_grains)
            continue
        xi = grain_x[w, i]
        vi = grain_v[w, i]
        wi = grain_w[w, i]
        ri = grain_radius[w, i]
        mi_inv = grain_inv_mass[w, i]
        f = wp.vec2d(ZERO, ZERO)
        tau = ZERO

        # grain-grain forces, in slot order: pairs held by i (j > i) as stored, the others mirrored
        for k in range(nbr_count[w, i]):
            j = nbr[w, i, k]
            if j > i:
                f += pair_f[w, i, k]
                tau += pair_t[w, i, k][0]
            else:
                mirror = nbr_mirror[w, i, k]
                if mirror >= 0:
                    f -= pair_f[w, j, mirror]
                    tau += pair_t[w, j, mirror][1]

        # bottom wall at y = 0 (normal +y) and top wall at wall_y (normal -y); k_n = 2 E_c r_i
        kw = TWO * prm.young * ri
        cw = normal_damping(prm, kw, ONE / mi_inv)
        kwt = prm.kt_ratio * kw
        h = ZERO
        delta = ri - xi[1]
        if delta > ZERO:
            li = ri - HALF * delta
            # n = (0, 1), t = (-1, 0)
            law = contact_law(delta, vi[1], -vi[0] - wi * li, kw, cw, kwt, prm.mu_grain, wall_hist[w, i, 0], dt)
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
                    delta, -(vi[1] - wall_v[w]), vi[0] - wi * li, kw, cw, kwt, prm.mu_grain, wall_hist[w, i, 1], dt
                )
                h = law[2]
                f += wp.vec2d(law[1], -law[0])
                tau -= li * law[1]
                wp.atomic_add(wall_f, w, law[0])
        wall_hist[w, i, 1] = h

        # grain-fiber: the owned contacts among the candidate segments (geometry from slot_contacts)
        nc = seg_count[w, i]
        if nc > 0:
            active = int(0)
            for k in range(MAX_SEGMENTS):
                if k < nc and seg_gap[w, i, k][2] > ZERO:
                    active = active | (1 << k)
            old_seg = vec4i()
            old_h = vec4d()
            for q in range(MAX_FIBER_CONTACTS):
                old_seg[q] = fc_seg[w, i, q]
                old_h[q] = fc_hist[w, i, q]
            claimed = int(0)
            n_new = int(0)
            # forces, with the history found by segment id or handed over by a neighbouring segment
            for k in range(nc):
                if ((active >> k) & 1) == 1:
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
                    if slot >= 0:
                        hist = old_h[slot]
                        claimed = claimed | (1 << slot)
                    gap = seg_gap[w, i, k]
                    tp = gap[0]
                    delta = gap[1]
                    x0 = node_x[w, s]
                    x1 = node_x[w, s + 1]
                    v0 = node_v[w, s]
                    v1 = node_v[w, s + 1]
                    d = min_image(xi - (x0 + (x1 - x0) * tp), prm.box_length)
                    n = d / wp.length(d)
                    t = perp(n)
                    li = ri - HALF * delta
                    lf = prm.fiber_radius - HALF * delta
                    vrel = vi - (v0 * (ONE - tp) + v1 * tp)
                    vt = wp.dot(vrel, t) - (wi * li + segment_spin(x0, x1, v0, v1) * lf)
                    kn = TWO * prm.young * ri * prm.fiber_radius / (ri + prm.fiber_radius)
                    m_eff = ONE / (mi_inv + node_inv_mass_at(node_inv_mass, w, s, tp))
                    law = contact_law(
                        delta, wp.dot(vrel, n), vt, kn, normal_damping(prm, kn, m_eff), prm.kt_ratio * kn, prm.mu_fiber,
                        hist, dt,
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
                        wp.atomic_or(overflow, 0, OVERFLOW_FIBER_CONTACTS)
            for q in range(n_new, MAX_FIBER_CONTACTS):
                fc_seg[w, i, q] = -1
                fc_hist[w, i, q] = ZERO
        elif fc_seg[w, i, 0] >= 0:  # no candidate left: forget the contacts (packed from slot 0)
            for q in range(MAX_FIBER_CONTACTS):
                fc_seg[w, i, q] = -1
                fc_hist[w, i, q] = ZERO

        grain_f[w, i] = f
        advance_grain(prm, grain_inv_mass, grain_inv_inertia, grain_x_build, grain_x, grain_v, grain_w, rebuild, overflow,
                      w, i, f, tau)
