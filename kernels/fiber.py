"""Passive forces of the fiber: axial springs and bending springs of the node chain, and the
fiber's contacts with itself. Functions only: the threads of the fiber's block of `step.step`
evaluate them, so the fiber costs no launch of its own, and the collider lists the segment pairs
near enough to touch (`self_pair_near`).

Axial: F_a = k_a (l - l_f) along each segment, k_a = E_f A_f / l_f.
Bending: at each interior node j the relative rotation theta_j between segments j-1 and j
(signed angle from a = x_j - x_{j-1} to b = x_{j+1} - x_j) carries a moment M_b = k_b theta_j,
k_b = E_f I_f / l_f; the node forces are -dU/dx of U = k_b theta^2 / 2.
"""

import warp as wp

from .common import (
    HALF,
    ONE,
    TWO,
    ZERO,
    Params,
    closest_on_segment,
    contact_law,
    cross2,
    fiber_owns,
    min_image,
    node_inv_mass_at,
    normal_damping,
    perp,
    scatter_to_segment,
    segment_spin,
)


@wp.func
def closest_on_segments(a0: wp.vec2d, a1: wp.vec2d, b0: wp.vec2d, b1: wp.vec2d, box_length: wp.float64):
    """Closest-point parameters (t_a, t_b) of two non-crossing 2D segments, from the four
    endpoint-to-segment projections."""
    q = closest_on_segment(a0, b0, b1, box_length)
    ta = ZERO
    tb = q[0]
    best = q[1]
    q = closest_on_segment(a1, b0, b1, box_length)
    if q[1] < best:
        best = q[1]
        ta = ONE
        tb = q[0]
    q = closest_on_segment(b0, a0, a1, box_length)
    if q[1] < best:
        best = q[1]
        ta = q[0]
        tb = ZERO
    q = closest_on_segment(b1, a0, a1, box_length)
    if q[1] < best:
        ta = q[0]
        tb = ONE
    return wp.vec2d(ta, tb)


@wp.func
def self_pair_near(prm: Params, a0: wp.vec2d, a1: wp.vec2d, b0: wp.vec2d, b1: wp.vec2d, margin: wp.float64):
    """Whether segments a0-a1 and b0-b1 may touch, with the margin (d) to spare: their midpoints
    (wrapped in x) closer than sqrt(2) (l_f + 2 r_f) + margin. `self_contact`'s first test (margin
    0); with the skin, the collider's list of the pairs that may pass it before the next build
    (the offset changes by less than skin between two builds: each node moves less than skin / 2)."""
    reach = prm.rest_length + TWO * prm.fiber_radius + margin / wp.sqrt(TWO)
    mid = min_image((a0 + a1) * HALF - (b0 + b1) * HALF, prm.box_length)
    return wp.dot(mid, mid) < reach * reach * TWO


@wp.func
def self_contact(
    prm: Params,
    node_inv_mass: wp.array2d(dtype=wp.float64),
    n_seg: int,
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    self_hist: wp.array3d(dtype=wp.float64),
    node_f: wp.array2d(dtype=wp.vec2d),
    w: int,
    a: int,
    b: int,
):
    """Contact of segment a with segment b > a + 1 (they share no node): the fiber folding on
    itself, overlap delta = 2 r_f - dist of the closest points. For b = a + 2 the contact distance
    is min(2 r_f, l), l the length of segment a + 1 between them: their capsules overlap by
    2 r_f - l at the ends of a compressed segment a + 1, which is the fiber's own joint, not a
    contact, so the overlap counts from there and the force rises from zero as the closest points
    leave the junction. History self_hist[w, a, b]; forces scattered to the four nodes."""
    rf = prm.fiber_radius
    a0 = node_x[w, a]
    a1 = node_x[w, a + 1]
    b0 = node_x[w, b]
    b1 = node_x[w, b + 1]
    h = ZERO
    if self_pair_near(prm, a0, a1, b0, b1, ZERO):
        tt = closest_on_segments(a0, a1, b0, b1, prm.box_length)
        pa = a0 + (a1 - a0) * tt[0]
        pb = b0 + (b1 - b0) * tt[1]
        dx = min_image(pa - pb, prm.box_length)
        dist = wp.length(dx)
        touch = TWO * rf
        if b == a + 2:
            touch = wp.min(touch, wp.length(min_image(b0 - a1, prm.box_length)))
        delta = touch - dist
        if delta > ZERO:
            # a contact clamped at a junction belongs to the neighbouring segment (`fiber_owns`),
            # except at the ends of segment a + 1 when b = a + 2: that neighbour shares a node with
            # the other segment, so its pair is never evaluated. There the contact stays with this
            # pair (a node folded beyond ~90 degrees: it must act from the first touch, not switch
            # on a fiber radius deep when the closest points leave the junction), unless both
            # points are the ends of segment a + 1 itself (the joint: there delta <= 0 but for
            # the rounding of pa).
            at_a = b == a + 2 and tt[0] >= ONE
            at_b = b == a + 2 and tt[1] <= ZERO
            owned = (at_a or fiber_owns(node_x, w, a, n_seg, tt[0], pb, prm.box_length)) and (
                at_b or fiber_owns(node_x, w, b, n_seg, tt[1], pa, prm.box_length)
            )
            if owned and not (at_a and at_b):
                n = dx / dist
                t = perp(n)
                l = rf - HALF * delta
                va0 = node_v[w, a]
                va1 = node_v[w, a + 1]
                vb0 = node_v[w, b]
                vb1 = node_v[w, b + 1]
                vrel = (va0 * (ONE - tt[0]) + va1 * tt[0]) - (vb0 * (ONE - tt[1]) + vb1 * tt[1])
                vt = wp.dot(vrel, t) - (segment_spin(a0, a1, va0, va1) + segment_spin(b0, b1, vb0, vb1)) * l
                kn = prm.young * rf
                inv = node_inv_mass_at(node_inv_mass, w, a, tt[0]) + node_inv_mass_at(node_inv_mass, w, b, tt[1])
                cn = ZERO
                if inv > ZERO:
                    cn = normal_damping(prm, kn, ONE / inv)
                law = contact_law(
                    delta, wp.dot(vrel, n), vt, kn, cn, prm.kt_ratio * kn, prm.mu_fiber, self_hist[w, a, b], prm.dt
                )
                h = law[2]
                fab = n * law[0] + t * law[1]
                scatter_to_segment(node_f, w, a, tt[0], fab, -l * law[1], a0, a1)
                scatter_to_segment(node_f, w, b, tt[1], -fab, -l * law[1], b0, b1)
    self_hist[w, a, b] = h


@wp.func
def axial_force(prm: Params, node_x: wp.array2d(dtype=wp.vec2d), w: int, j: int):
    """The axial spring of segment j (nodes j, j + 1) on node j, k_a (l - l_f) along the segment
    (on node j + 1 the opposite); zero for a segment of zero length."""
    seg = node_x[w, j + 1] - node_x[w, j]
    l = wp.length(seg)
    fa = wp.vec2d(ZERO, ZERO)
    if l > ZERO:
        fa = seg * (prm.k_axial * (l - prm.rest_length) / l)
    return fa


@wp.func
def bending(prm: Params, node_x: wp.array2d(dtype=wp.vec2d), w: int, j: int):
    """The bending spring at interior node j as (g_a, g_b, M_b): its forces are -g_a M_b on node
    j - 1, (g_a + g_b) M_b on node j and -g_b M_b on node j + 1; g_a = perp(a) / |a|^2 and g_b =
    perp(b) / |b|^2 are theta's gradients, M_b = k_b theta."""
    a = node_x[w, j] - node_x[w, j - 1]
    b = node_x[w, j + 1] - node_x[w, j]
    theta = wp.atan2(cross2(a, b), wp.dot(a, b))
    return perp(a) / wp.dot(a, a), perp(b) / wp.dot(b, b), prm.k_bend * theta


def fiber_items(n_seg: int) -> int:
    """Work items of a fiber of n_seg segments (`fiber_passive`): n_seg, the first of them also the
    chain's springs, then one for each pair (a, b) with a >= 1 and b >= a + 2 (they share no node)."""
    rows = max(n_seg - 3, 0)
    return n_seg + rows * (rows + 1) // 2


@wp.func
def self_pair(n_seg: int, j: int):
    """The pair of segments (a, b), b >= a + 2, of fiber item j, (-1, -1) for none: items are the
    pairs in row-major order, row a = 0 (b = j) on items 2 .. n_seg - 1, then rows a = 1 .. n_seg - 3
    of n_seg - 2 - a pairs each (`fiber_items`)."""
    a = int(-1)
    b = int(-1)
    if j < n_seg:
        if j >= 2:
            a = 0
            b = j
    else:
        m = j - n_seg
        row = int(1)
        count = n_seg - 3
        while count > 0 and m >= count:
            m -= count
            row += 1
            count -= 1
        if count > 0:
            a = row
            b = row + 2 + m
    return wp.vec2i(a, b)


@wp.func
def fiber_passive(
    prm: Params,
    node_inv_mass: wp.array2d(dtype=wp.float64),
    n_nodes: int,
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    self_hist: wp.array3d(dtype=wp.float64),
    node_f: wp.array2d(dtype=wp.vec2d),
    w: int,
    j: int,
):
    """Fiber work item j of world w, for j < `fiber_items(n_seg)`: the self-contact of the
    segment pair `self_pair(n_seg, j)`; for j < n_nodes also the axial spring of segment j
    (nodes j, j+1) and the bending spring at node j. Short items, many threads: the fiber is
    small, so serial loops are what would cost. The step evaluates items j < n_seg and the
    collider's self-contact candidates (`collision.build_self_candidates`): a pair not listed
    can not pass `self_contact`'s first test, so it adds no force and its history stays zero."""
    n_seg = n_nodes - 1
    pair = self_pair(n_seg, j)
    if pair[0] >= 0:
        self_contact(prm, node_inv_mass, n_seg, node_x, node_v, self_hist, node_f, w, pair[0], pair[1])
    if prm.fiber_substeps > 1:  # the chain's springs are stepped with the nodes (`integrate.advance_nodes`)
        return
    if j < n_nodes - 1 and prm.k_axial > ZERO:
        fa = axial_force(prm, node_x, w, j)
        wp.atomic_add(node_f, w, j, fa)
        wp.atomic_sub(node_f, w, j + 1, fa)
    if j > 0 and j < n_nodes - 1 and prm.k_bend > ZERO:
        ga, gb, m = bending(prm, node_x, w, j)
        wp.atomic_sub(node_f, w, j - 1, ga * m)
        wp.atomic_add(node_f, w, j, (ga + gb) * m)
        wp.atomic_sub(node_f, w, j + 1, gb * m)


@wp.func
def chain_force(prm: Params, node_x: wp.array2d(dtype=wp.vec2d), n_nodes: int, w: int, k: int):
    """The force of the chain's springs on node k of world w: the axial springs of segments k - 1
    and k, the bending springs at nodes k - 1, k, k + 1, each spring's force on k as
    `fiber_passive` scatters it (so the forces on the chain sum to zero)."""
    f = wp.vec2d(ZERO, ZERO)
    if prm.k_axial > ZERO:
        if k < n_nodes - 1:
            f += axial_force(prm, node_x, w, k)
        if k > 0:
            f -= axial_force(prm, node_x, w, k - 1)
    if prm.k_bend > ZERO:
        if k > 1:
            ga, gb, m = bending(prm, node_x, w, k - 1)
            f -= gb * m
        if k > 0 and k < n_nodes - 1:
            ga, gb, m = bending(prm, node_x, w, k)
            f += (ga + gb) * m
        if k < n_nodes - 2:
            ga, gb, m = bending(prm, node_x, w, k + 1)
            f -= ga * m
    return f
