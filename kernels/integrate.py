"""Integrator: symplectic Euler (leapfrog) with the pseudo-2D constraints and the drive.

Grains: v += (F + m g) / m dt, omega += tau / I dt, x += v dt, x wrapped into [0, L_x).
Fiber nodes: free nodes likewise (no rotation DOF), plus an optional external load; kinematic nodes (the driven middle node, or
every node of a rigid fiber or disk) move at the prescribed drive velocity.
Top wall: M a = (force from grains) - P_top L_x, y only.
Optional Cundall local damping (preparation only): each force component is reduced by
alpha |F| sign(v). The step also flags a neighbour-list rebuild once anything has moved more than
0.4 skin since the last build, and clears the force accumulators it consumed.
A grain is advanced by the thread of `contact.grain_contacts` that summed its forces
(`advance_grain`); the `integrate` launch moves the fiber nodes and the wall, whose forces come
from many grains.
"""

import warp as wp

from .common import HALF, OVERFLOW_STALE, REBUILD_FRACTION, ZERO, Params, min_image

wp.set_module_options({"enable_backward": False})  # no autodiff: less than half the compile time


@wp.func
def damped(f: wp.float64, v: wp.float64, alpha: wp.float64):
    """Cundall local damping of one force component."""
    return f - alpha * wp.abs(f) * wp.sign(v)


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


@wp.func
def advance_grain(
    prm: Params,
    grain_inv_mass: wp.array2d(dtype=wp.float64),
    grain_inv_inertia: wp.array2d(dtype=wp.float64),
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    w: int,
    i: int,
    f: wp.vec2d,
    tau: wp.float64,
):
    """Grain i under the contact force f and torque tau; called by the thread that summed them
    (`contact.grain_contacts`), since a grain's update needs nothing of any other grain."""
    dt = prm.dt
    alpha = prm.local_damping
    m_inv = grain_inv_mass[w, i]
    v = grain_v[w, i]
    if m_inv > ZERO:
        f = f + prm.gravity / m_inv
    v = v + wp.vec2d(damped(f[0], v[0], alpha), damped(f[1], v[1], alpha)) * (m_inv * dt)
    om = grain_w[w, i] + damped(tau, grain_w[w, i], alpha) * (grain_inv_inertia[w, i] * dt)
    x = grain_x[w, i] + v * dt
    x = wp.vec2d(x[0] - prm.box_length * wp.floor(x[0] / prm.box_length), x[1])
    grain_x[w, i] = x
    grain_v[w, i] = v
    grain_w[w, i] = om
    moved(min_image(x - grain_x_build[w, i], prm.box_length), prm, rebuild, overflow)


@wp.kernel
def integrate(
    # Model:
    params: wp.array(dtype=Params),
    node_inv_mass: wp.array2d(dtype=wp.float64),
    node_kinematic: wp.array2d(dtype=wp.int32),
    n_nodes: int,
    # Data in:
    node_x_build: wp.array2d(dtype=wp.vec2d),
    node_f_ext: wp.array2d(dtype=wp.vec2d),
    drive_v: wp.array(dtype=wp.vec2d),
    # Data in/out:
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    node_f: wp.array2d(dtype=wp.vec2d),
    wall_y: wp.array(dtype=wp.float64),
    wall_v: wp.array(dtype=wp.float64),
    wall_f: wp.array(dtype=wp.float64),
    # Data out:
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """Thread k < n_nodes: fiber node k; the last thread moves the top wall (the grains were moved
    by `contact.grain_contacts`)."""
    w, k = wp.tid()
    prm = params[w]
    dt = prm.dt
    alpha = prm.local_damping
    if k < n_nodes:
        v = node_v[w, k]
        if node_kinematic[w, k] != 0:
            v = drive_v[w]
        else:
            m_inv = node_inv_mass[w, k]
            f = node_f[w, k] + node_f_ext[w, k] + prm.gravity / m_inv
            v = v + wp.vec2d(damped(f[0], v[0], alpha), damped(f[1], v[1], alpha)) * (m_inv * dt)
        x = node_x[w, k] + v * dt
        node_x[w, k] = x
        node_v[w, k] = v
        node_f[w, k] = wp.vec2d(ZERO, ZERO)
        moved(min_image(x - node_x_build[w, k], prm.box_length), prm, rebuild, overflow)
    else:
        if prm.top_pressure > ZERO:
            fw = wall_f[w] - prm.top_pressure * prm.box_length
            vw = wall_v[w] + damped(fw, wall_v[w], alpha) * (dt / prm.wall_mass)
            wall_v[w] = vw
            wall_y[w] = wall_y[w] + vw * dt
        wall_f[w] = ZERO
