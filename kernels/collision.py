"""Collider: Verlet neighbour lists built on a binning grid, periodic in x.

Grains are binned into cells of width >= 2 r_max + skin (nx cells exactly spanning L_x, so the
grid wraps with the box). Each grain lists the grains within r_i + r_j + skin (sorted by index,
so the list does not depend on the binning order) and the fiber segments within r_i + r_f +
skin. The lists are rebuilt once some grain or node has moved more than 0.4 skin since the last
build (flag set on the device by the integrator, checked every few steps; skin / 2 could miss a
contact); the fiber's segment pairs whose midpoints may come within reach of a contact before
the next build are listed as well. Each grain keeps its own copy of the tangential history of
each of its pairs, carried across a rebuild by partner id.

Each world of a batch is rebuilt only when it is flagged itself and checks its lists now, at
its own check interval counted in its own steps (`mark_due`), so a world's lists never depend on
the other worlds; the arrays are sized for the batch's largest
world and the items past a world's own grain and node counts are skipped.
"""

import warp as wp

from .common import (
    CELL_CAPACITY,
    MAX_NEIGHBOURS,
    MAX_SEGMENTS,
    OVERFLOW_CELL,
    OVERFLOW_NEIGHBOURS,
    OVERFLOW_SEGMENTS,
    ZERO,
    Params,
    closest_on_segment,
    min_image,
    vec16i,
)
from .fiber import self_pair, self_pair_near

wp.set_module_options({"enable_backward": False})  # no autodiff: less than half the compile time


@wp.func
def cell_of(x: wp.vec2d, prm: Params, nx: int, ny: int):
    """Cell (cx, cy) of a wrapped position; rows are clamped to the grid."""
    cx = int(wp.floor(x[0] / prm.cell_width)) % nx
    if cx < 0:
        cx += nx
    cy = wp.clamp(int(wp.floor(x[1] / prm.cell_width)), 0, ny - 1)
    return wp.vec2i(cx, cy)


@wp.kernel
def mark_due(
    # Model:
    active: wp.array(dtype=wp.int32),
    check_every: wp.array(dtype=wp.int32),
    check_offset: wp.array(dtype=wp.int32),
    step: int,
    # Data in:
    rebuild: wp.array(dtype=wp.int32),
    # Data out:
    due: wp.array(dtype=wp.int32),
):
    """Which worlds rebuild their lists before step `step` of the batch: those stepped now whose
    own step count (step + check_offset[w]) is a multiple of their check interval and that are
    flagged (rebuild[1 + w])."""
    w = wp.tid()
    due[w] = 0
    if active[w] != 0 and rebuild[1 + w] != 0 and (step + check_offset[w]) % check_every[w] == 0:
        due[w] = 1


@wp.kernel
def save_build_state(
    # Model:
    grain_count: wp.array(dtype=wp.int32),
    # Data in:
    due: wp.array(dtype=wp.int32),
    grain_x: wp.array2d(dtype=wp.vec2d),
    nbr: wp.array3d(dtype=wp.int32),
    nbr_hist: wp.array3d(dtype=wp.float64),
    nbr_count: wp.array2d(dtype=wp.int32),
    # Data out:
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    nbr_old: wp.array3d(dtype=wp.int32),
    nbr_hist_old: wp.array3d(dtype=wp.float64),
    nbr_count_old: wp.array2d(dtype=wp.int32),
):
    """Keep the positions at build time and the old lists (for the history carry-over)."""
    w, i = wp.tid()
    if due[w] == 0 or i >= grain_count[w]:
        return
    grain_x_build[w, i] = grain_x[w, i]
    nbr_count_old[w, i] = nbr_count[w, i]
    for k in range(MAX_NEIGHBOURS):
        nbr_old[w, k, i] = nbr[w, k, i]
        nbr_hist_old[w, k, i] = nbr_hist[w, k, i]


@wp.kernel
def save_node_build_state(
    # Model:
    node_count: wp.array(dtype=wp.int32),
    # Data in:
    due: wp.array(dtype=wp.int32),
    node_x: wp.array2d(dtype=wp.vec2d),
    # Data out:
    node_x_build: wp.array2d(dtype=wp.vec2d),
):
    w, i = wp.tid()
    if due[w] == 0 or i >= node_count[w]:
        return
    node_x_build[w, i] = node_x[w, i]


@wp.kernel
def clear_cells(
    # Data in:
    due: wp.array(dtype=wp.int32),
    # Data out:
    cell_count: wp.array3d(dtype=wp.int32),
    fiber_grain_count: wp.array(dtype=wp.int32),
    self_count: wp.array(dtype=wp.int32),
):
    """Empty the binning grid, the list of grains at the fiber and the fiber's self-contact
    candidates of the worlds rebuilt now."""
    w, cy, cx = wp.tid()
    if due[w] == 0:
        return
    cell_count[w, cy, cx] = 0
    if cy == 0 and cx == 0:
        fiber_grain_count[w] = 0
        self_count[w] = 0


@wp.kernel
def bin_grains(
    # Model:
    params: wp.array(dtype=Params),
    grain_count: wp.array(dtype=wp.int32),
    nx: int,
    ny: int,
    # Data in:
    due: wp.array(dtype=wp.int32),
    grain_x: wp.array2d(dtype=wp.vec2d),
    # Data out:
    cell_count: wp.array3d(dtype=wp.int32),
    cell_items: wp.array4d(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    w, i = wp.tid()
    if due[w] == 0 or i >= grain_count[w]:
        return
    c = cell_of(grain_x[w, i], params[w], nx, ny)
    slot = wp.atomic_add(cell_count, w, c[1], c[0], 1)
    if slot < CELL_CAPACITY:
        cell_items[w, c[1], c[0], slot] = i
    else:
        wp.atomic_or(overflow, w, OVERFLOW_CELL)


@wp.kernel
def build_neighbours(
    # Model:
    params: wp.array(dtype=Params),
    grain_rm: wp.array2d(dtype=wp.vec2d),
    grain_count: wp.array(dtype=wp.int32),
    grain_id: wp.array2d(dtype=wp.int32),
    grain_slot: wp.array2d(dtype=wp.int32),
    nx: int,
    ny: int,
    # Data in:
    due: wp.array(dtype=wp.int32),
    grain_x: wp.array2d(dtype=wp.vec2d),
    cell_count: wp.array3d(dtype=wp.int32),
    cell_items: wp.array4d(dtype=wp.int32),
    nbr_old: wp.array3d(dtype=wp.int32),
    nbr_hist_old: wp.array3d(dtype=wp.float64),
    nbr_count_old: wp.array2d(dtype=wp.int32),
    # Data out:
    nbr: wp.array3d(dtype=wp.int32),
    nbr_hist: wp.array3d(dtype=wp.float64),
    nbr_count: wp.array2d(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """List the grains j within r_i + r_j + skin of grain i (the device's slots), sorted by the
    grains' own indices (`Model.grain_order`: grain_id of a slot, grain_slot of a grain), keeping
    grain i's history of each pair that was listed before."""
    w, i = wp.tid()
    if due[w] == 0 or i >= grain_count[w]:
        return
    prm = params[w]
    xi = grain_x[w, i]
    ri = grain_rm[w, i][0]
    id_i = grain_id[w, i]
    c = cell_of(xi, prm, nx, ny)
    found = vec16i()  # the partners' own indices
    n = int(0)
    for oy in range(-1, 2):
        cy = c[1] + oy
        if cy >= 0 and cy < ny:
            for ox in range(-1, 2):
                cx = (c[0] + ox + nx) % nx
                for q in range(wp.min(cell_count[w, cy, cx], CELL_CAPACITY)):
                    j = cell_items[w, cy, cx, q]
                    id_j = grain_id[w, j]
                    if j != i:
                        # canonical separation (lower index minus higher) so both sides agree bitwise
                        a = i
                        b = j
                        if id_j < id_i:
                            a = j
                            b = i
                        dx = min_image(grain_x[w, a] - grain_x[w, b], prm.box_length)
                        cut = ri + grain_rm[w, j][0] + prm.skin
                        if wp.dot(dx, dx) < cut * cut:
                            if n < MAX_NEIGHBOURS:
                                # insertion into the sorted list
                                k = n
                                while k > 0:
                                    if found[k - 1] > id_j:
                                        found[k] = found[k - 1]
                                        k -= 1
                                    else:
                                        break
                                found[k] = id_j
                                n += 1
                            else:
                                wp.atomic_or(overflow, w, OVERFLOW_NEIGHBOURS)
    n_old = nbr_count_old[w, i]
    for k in range(MAX_NEIGHBOURS):
        j = int(-1)
        h = ZERO
        if k < n:
            j = grain_slot[w, found[k]]
            for q in range(n_old):
                if nbr_old[w, q, i] == j:
                    h = nbr_hist_old[w, q, i]
        nbr[w, k, i] = j
        nbr_hist[w, k, i] = h
    nbr_count[w, i] = n


@wp.kernel
def build_segment_candidates(
    # Model:
    params: wp.array(dtype=Params),
    grain_rm: wp.array2d(dtype=wp.vec2d),
    grain_count: wp.array(dtype=wp.int32),
    node_count: wp.array(dtype=wp.int32),
    # Data in:
    due: wp.array(dtype=wp.int32),
    grain_x: wp.array2d(dtype=wp.vec2d),
    node_x: wp.array2d(dtype=wp.vec2d),
    # Data out:
    seg_cand: wp.array3d(dtype=wp.int32),
    seg_count: wp.array2d(dtype=wp.int32),
    fiber_grains: wp.array2d(dtype=wp.int32),
    fiber_grain_count: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """List the fiber segments whose axis lies within r_i + r_f + skin of grain i, and grain i among
    the grains at the fiber (fiber_grains[w, :fiber_grain_count[w]], whose contacts the fiber's
    block evaluates: in the grains' order on the CPU, in any order on CUDA) if there is one."""
    w, i = wp.tid()
    if due[w] == 0 or i >= grain_count[w]:
        return
    n_seg = node_count[w] - 1
    prm = params[w]
    xi = grain_x[w, i]
    cut = grain_rm[w, i][0] + prm.fiber_radius + prm.skin
    n = int(0)
    for s in range(n_seg):
        if closest_on_segment(xi, node_x[w, s], node_x[w, s + 1], prm.box_length)[1] < cut * cut:
            if n < MAX_SEGMENTS:
                seg_cand[w, i, n] = s
                n += 1
            else:
                wp.atomic_or(overflow, w, OVERFLOW_SEGMENTS)
    seg_count[w, i] = n
    if n > 0:
        fiber_grains[w, wp.atomic_add(fiber_grain_count, w, 1)] = i


@wp.kernel
def build_self_candidates(
    # Model:
    params: wp.array(dtype=Params),
    node_count: wp.array(dtype=wp.int32),
    # Data in:
    due: wp.array(dtype=wp.int32),
    node_x: wp.array2d(dtype=wp.vec2d),
    # Data out:
    self_cand: wp.array2d(dtype=wp.int32),
    self_count: wp.array(dtype=wp.int32),
):
    """List the fiber items j >= n_seg (the self-contact pairs (a, b), a >= 1, of `fiber.self_pair`)
    whose segments may touch before the next build (`fiber.self_pair_near` with the skin), in
    self_cand[w, :self_count[w]]: in the items' order on the CPU, in any order on CUDA. The step
    evaluates those and items j < n_seg (the springs and the pairs (0, b)) each step; a pair left out
    adds no force and keeps a zero history."""
    w, j = wp.tid()
    n_seg = node_count[w] - 1
    if due[w] == 0 or j < n_seg:
        return
    pair = self_pair(n_seg, j)
    a = pair[0]
    b = pair[1]
    prm = params[w]
    if a >= 0 and self_pair_near(prm, node_x[w, a], node_x[w, a + 1], node_x[w, b], node_x[w, b + 1], prm.skin):
        self_cand[w, wp.atomic_add(self_count, w, 1)] = j


@wp.kernel
def clear_flags(
    # Model:
    nworld: int,
    # Data in:
    due: wp.array(dtype=wp.int32),
    # Data out:
    rebuild: wp.array(dtype=wp.int32),
):
    """After a rebuild (one thread): the flags of the worlds rebuilt are cleared; rebuild[0] stays
    set while another world's flag waits for that world's own check."""
    pending = int(0)
    for w in range(nworld):
        if due[w] != 0:
            rebuild[1 + w] = 0
        pending = pending | rebuild[1 + w]
    rebuild[0] = pending
