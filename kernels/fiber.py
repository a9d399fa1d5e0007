"""Passive forces of the fiber: axial springs and bending springs of the node chain (and, in the
same launch, the fiber's contacts with itself, whose law lives in contact.py).

Axial: F_a = k_a (l - l_f) along each segment, k_a = E_f A_f / l_f.
Bending: at each interior node j the relative rotation theta_j between segments j-1 and j
(signed angle from a = x_j - x_{j-1} to b = x_{j+1} - x_j) carries a moment M_b = k_b theta_j,
k_b = E_f I_f / l_f; the node forces are -dU/dx of U = k_b theta^2 / 2.
"""

import warp as wp

from .common import ZERO, Params, cross2, perp
from .contact import self_contact

wp.set_module_options({"enable_backward": False})  # no autodiff: less than half the compile time


@wp.kernel
def fiber_forces(
    # Model:
    params: wp.array(dtype=Params),
    node_inv_mass: wp.array2d(dtype=wp.float64),
    n_nodes: int,
    # Data in:
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    # Data in/out:
    self_hist: wp.array3d(dtype=wp.float64),
    # Data out:
    node_f: wp.array2d(dtype=wp.vec2d),
):
    """Launched over max(n_nodes, n_seg^2) threads. Thread j: the self-contact of the segment
    pair (j // n_seg, j % n_seg) if they share no node; for j < n_nodes also the axial spring of
    segment j (nodes j, j+1) and the bending spring at node j. One kernel, short threads: the
    fiber is small, so launches and serial loops are what cost."""
    w, j = wp.tid()
    prm = params[w]
    n_seg = n_nodes - 1
    sa = j // n_seg
    sb = j - sa * n_seg
    if sa < n_seg and sb > sa + 1:
        self_contact(prm, node_inv_mass, n_seg, node_x, node_v, self_hist, node_f, w, sa, sb)
    if j < n_nodes - 1 and prm.k_axial > ZERO:
        seg = node_x[w, j + 1] - node_x[w, j]
        l = wp.length(seg)
        if l > ZERO:
            fa = seg * (prm.k_axial * (l - prm.rest_length) / l)
            wp.atomic_add(node_f, w, j, fa)
            wp.atomic_sub(node_f, w, j + 1, fa)
    if j > 0 and j < n_nodes - 1 and prm.k_bend > ZERO:
        a = node_x[w, j] - node_x[w, j - 1]
        b = node_x[w, j + 1] - node_x[w, j]
        theta = wp.atan2(cross2(a, b), wp.dot(a, b))
        m = prm.k_bend * theta
        ga = perp(a) / wp.dot(a, a)
        gb = perp(b) / wp.dot(b, b)
        wp.atomic_sub(node_f, w, j - 1, ga * m)
        wp.atomic_add(node_f, w, j, (ga + gb) * m)
        wp.atomic_sub(node_f, w, j + 1, gb * m)
