"""Integrator: symplectic Euler (leapfrog) with the pseudo-2D constraints and the drive.

Grains: v += (F + m g) / m dt, omega += tau / I dt, x += v dt, x wrapped into [0, L_x), with F and
tau the sums of the contact forces that `contact.contacts` left in the grain's slots.
Fiber nodes: free nodes likewise (no rotation DOF), plus an optional external load; kinematic nodes (the driven middle node, or
every node of a rigid fiber or disk) move at the prescribed drive velocity.
Top wall: M a = (force from grains) - P_top L_x, y only.
Optional Cundall local damping (preparation only): each force component is reduced by
alpha |F| sign(v). The step also flags a neighbour-list rebuild once anything has moved more than
0.4 skin since the last build, and clears the force accumulators it consumed.
"""

import warp as wp

from .common import HALF, OVERFLOW_STALE, REBUILD_FRACTION, ZERO, Params, min_image

wp.set_module_options({"enable_backward": False})  # no autodiff: less than half the compile time


@wp.func
def damped(f: wp.float64, v: wp.float64, alpha: wp.float64):
    """Cundall local damping of one force component."""
    return f - alpha * wp.abs(f) * wp.sign(v)


@wp.func
def kick(v: wp.vec2d, f: wp.vec2d, m_inv: wp.float64, prm: Params):
    """Velocity after one step under the force f (gravity included) on inverse mass m_inv, damped."""
    a = prm.local_damping
    return v + wp.vec2d(damped(f[0], v[0], a), damped(f[1], v[1], a)) * (m_inv * prm.dt)


@wp.func
def moved(d: wp.vec2d, prm: Params, rebuild: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32)):
    """Flag a list rebuild from the displacement d since the last build: lists are checked every
    few steps and rebuilt once something moved 0.4 skin; beyond skin / 2 (a list may miss a
    contact) the stale bit stops the run at the next check."""
    d2 = wp.dot(d, d)
    trigger = REBUILD_FRACTION * prm.skin
    if d2 > trigger * trigger:
        rebuild[0] = 1
        if d2 > (HALF * prm.skin) * (HALF * prm.skin):
            wp.atomic_or(overflow, 0, OVERFLOW_STALE)


@wp.kernel
def integrate(
    # Model:
    params: wp.array(dtype=Params),
    grain_inv_mass: wp.array2d(dtype=wp.float64),
    grain_inv_inertia: wp.array2d(dtype=wp.float64),
    node_inv_mass: wp.array2d(dtype=wp.float64),
    node_kinematic: wp.array2d(dtype=wp.int32),
    n_grains: int,
    n_nodes: int,
    items_per_thread: int,
    # Data in:
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    node_x_build: wp.array2d(dtype=wp.vec2d),
    node_f_ext: wp.array2d(dtype=wp.vec2d),
    drive_v: wp.array(dtype=wp.vec2d),
    nbr_count: wp.array2d(dtype=wp.int32),
    pair_f: wp.array3d(dtype=wp.vec3d),
    wall_fiber_f: wp.array3d(dtype=wp.vec3d),
    # Data in/out:
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    node_f: wp.array2d(dtype=wp.vec2d),
    wall_y: wp.array(dtype=wp.float64),
    wall_v: wp.array(dtype=wp.float64),
    wall_f: wp.array(dtype=wp.float64),
    # Data out:
    grain_f: wp.array2d(dtype=wp.vec2d),
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """Item i < n_grains: grain i (its contact force, kept in grain_f, is the sum of its list
    slots in slot order, then its wall and fiber slots); the next n_nodes items: the fiber
    nodes; the last: the top wall. items_per_thread consecutive items per thread."""
    w, block = wp.tid()
    prm = params[w]
    dt = prm.dt
    for i in range(block * items_per_thread, wp.min((block + 1) * items_per_thread, n_grains + n_nodes + 1)):
        if i < n_grains:
            ft = wall_fiber_f[w, i, 0] + wall_fiber_f[w, i, 1]
            for k in range(nbr_count[w, i]):
                ft += pair_f[w, k, i]
            f = wp.vec2d(ft[0], ft[1])
            grain_f[w, i] = f
            m_inv = grain_inv_mass[w, i]
            v = kick(grain_v[w, i], f + prm.gravity / m_inv, m_inv, prm)
            om = grain_w[w, i]
            om = om + damped(ft[2], om, prm.local_damping) * (grain_inv_inertia[w, i] * dt)
            x = grain_x[w, i] + v * dt
            x = wp.vec2d(x[0] - prm.box_length * wp.floor(x[0] / prm.box_length), x[1])
            grain_x[w, i] = x
            grain_v[w, i] = v
            grain_w[w, i] = om
            moved(min_image(x - grain_x_build[w, i], prm.box_length), prm, rebuild, overflow)
        elif i < n_grains + n_nodes:
            k = i - n_grains
            v = drive_v[w]
            if node_kinematic[w, k] == 0:
                m_inv = node_inv_mass[w, k]
                v = kick(node_v[w, k], node_f[w, k] + node_f_ext[w, k] + prm.gravity / m_inv, m_inv, prm)
            x = node_x[w, k] + v * dt
            node_x[w, k] = x
            node_v[w, k] = v
            node_f[w, k] = wp.vec2d(ZERO, ZERO)
            moved(min_image(x - node_x_build[w, k], prm.box_length), prm, rebuild, overflow)
        else:
            if prm.top_pressure > ZERO:
                fw = wall_f[w] - prm.top_pressure * prm.box_length
                vw = wall_v[w] + damped(fw, wall_v[w], prm.local_damping) * (dt / prm.wall_mass)
                wall_v[w] = vw
                wall_y[w] = wall_y[w] + vw * dt
            wall_f[w] = ZERO
