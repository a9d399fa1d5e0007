"""Integrator: symplectic Euler (leapfrog) with the pseudo-2D constraints and the drive.

Grains: v += (F + m g) / m dt, omega += tau / I dt, x += v dt, x wrapped into [0, L_x), with F and
tau the sums of the contact forces of `contact.grain_contacts`.
Fiber nodes: free nodes likewise (no rotation DOF), plus an optional external load; kinematic
nodes (the driven middle node, or every node of a rigid fiber or disk) move at the prescribed
drive velocity. Optionally the chain's own springs are sub-stepped within the step
(`advance_nodes`, `time.fiber_substeps`).
Top wall: M a = (force from grains) - P_top L_x, y only.
Optional Cundall local damping (preparation only): each force component is reduced by
alpha |F| sign(v). Each body's update also flags a neighbour-list rebuild once it has moved more
than 0.4 skin since the last build, and clears the force accumulators it consumed. Functions
only: `step.step` calls them once the forces of the step are summed.
"""

import warp as wp

from .common import HALF, OVERFLOW_STALE, REBUILD_FRACTION, ZERO, Grain, Params, block_sync, min_image
from .fiber import chain_force


@wp.func
def damped(f: wp.float64, v: wp.float64, alpha: wp.float64):
    """Cundall local damping of one force component."""
    return f - alpha * wp.abs(f) * wp.sign(v)


@wp.func
def kick(v: wp.vec2d, f: wp.vec2d, m_inv: wp.float64, prm: Params, dt: wp.float64):
    """Velocity after a step dt under the force f (gravity included) on inverse mass m_inv, damped."""
    a = prm.local_damping
    return v + wp.vec2d(damped(f[0], v[0], a), damped(f[1], v[1], a)) * (m_inv * dt)


@wp.func
def moved(d: wp.vec2d, prm: Params, rebuild: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32),
          w: int):
    """Flag a list rebuild of world w from the displacement d since the last build (rebuild[1 + w],
    and rebuild[0]: some world is due): lists are checked every few steps and rebuilt once
    something moved 0.4 skin; beyond skin / 2 (a list may miss a contact) the stale bit stops the
    world at the next check."""
    d2 = wp.dot(d, d)
    trigger = REBUILD_FRACTION * prm.skin
    if d2 > trigger * trigger:
        rebuild[0] = 1
        rebuild[1 + w] = 1
        if d2 > (HALF * prm.skin) * (HALF * prm.skin):
            wp.atomic_or(overflow, w, OVERFLOW_STALE)


@wp.func
def advance_grain(
    prm: Params,
    gr: Grain,
    ft: wp.vec3d,
    grain_x_next: wp.array2d(dtype=wp.vec2d),
    grain_v_next: wp.array2d(dtype=wp.vec2d),
    grain_w_next: wp.array2d(dtype=wp.float64),
    grain_f: wp.array2d(dtype=wp.vec2d),
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    w: int,
    i: int,
):
    """Grain i (its state gr at the start of the step) one step on under its contact force and
    torque ft (the force kept in grain_f); the new state goes to the *_next arrays."""
    dt = prm.dt
    f = wp.vec2d(ft[0], ft[1])
    grain_f[w, i] = f
    v = kick(gr.v, f + prm.gravity / gr.m_inv, gr.m_inv, prm, dt)
    om = gr.w + damped(ft[2], gr.w, prm.local_damping) * (gr.i_inv * dt)
    x = gr.x + v * dt
    x = wp.vec2d(x[0] - prm.box_length * wp.floor(x[0] / prm.box_length), x[1])
    grain_x_next[w, i] = x
    grain_v_next[w, i] = v
    grain_w_next[w, i] = om
    moved(min_image(x - gr.x_build, prm.box_length), prm, rebuild, overflow, w)


@wp.func
def node_velocity(
    prm: Params,
    node_inv_mass: wp.array2d(dtype=wp.float64),
    node_kinematic: wp.array2d(dtype=wp.int32),
    node_f_ext: wp.array2d(dtype=wp.vec2d),
    drive_v: wp.array(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    f: wp.vec2d,
    w: int,
    k: int,
    dt: wp.float64,
):
    """Fiber node k's velocity after a step dt under the force f, its external load and gravity,
    or the drive velocity if it is kinematic."""
    m_inv = node_inv_mass[w, k]  # loaded whatever the node: a load inside the branch would wait for node_kinematic
    v = kick(node_v[w, k], f + node_f_ext[w, k] + prm.gravity / m_inv, m_inv, prm, dt)
    if node_kinematic[w, k] != 0:
        v = drive_v[w]
    return v


@wp.func
def advance_nodes(
    prm: Params,
    node_inv_mass: wp.array2d(dtype=wp.float64),
    node_kinematic: wp.array2d(dtype=wp.int32),
    node_x_build: wp.array2d(dtype=wp.vec2d),
    node_f_ext: wp.array2d(dtype=wp.vec2d),
    drive_v: wp.array(dtype=wp.vec2d),
    n_nodes: int,
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    node_f: wp.array2d(dtype=wp.vec2d),
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    w: int,
    lane: wp.vec2i,
):
    """The fiber's nodes of world w one step on under the forces summed in node_f (then cleared),
    by the threads of one block (lane: this thread's index, the block's size), each its nodes
    k = lane[0] + j lane[1]. With prm.fiber_substeps = n > 1 the chain's springs
    (`fiber.chain_force`, left out of node_f) are stepped with the nodes n times at dt / n, the
    other forces on them (the grains', the fiber's self-contacts, loads, gravity) held over the
    step: the multiple-time-step scheme of a stiff chain in a softer bed, whose chain is then
    stable up to n times its own critical step."""
    n = prm.fiber_substeps
    if n == 1:
        k = lane[0]
        while k < n_nodes:
            v = node_velocity(prm, node_inv_mass, node_kinematic, node_f_ext, drive_v, node_v, node_f[w, k], w, k,
                              prm.dt)
            x = node_x[w, k] + v * prm.dt
            node_x[w, k] = x
            node_v[w, k] = v
            node_f[w, k] = wp.vec2d(ZERO, ZERO)
            moved(min_image(x - node_x_build[w, k], prm.box_length), prm, rebuild, overflow, w)
            k += lane[1]
    else:
        h = prm.dt / wp.float64(n)
        for sub in range(n):
            k = lane[0]
            while k < n_nodes:  # velocities from the positions of the sub-step's start
                node_v[w, k] = node_velocity(prm, node_inv_mass, node_kinematic, node_f_ext, drive_v, node_v,
                                             node_f[w, k] + chain_force(prm, node_x, n_nodes, w, k), w, k, h)
                k += lane[1]
            block_sync()
            k = lane[0]
            while k < n_nodes:
                node_x[w, k] = node_x[w, k] + node_v[w, k] * h
                k += lane[1]
            block_sync()
        k = lane[0]
        while k < n_nodes:
            node_f[w, k] = wp.vec2d(ZERO, ZERO)
            moved(min_image(node_x[w, k] - node_x_build[w, k], prm.box_length), prm, rebuild, overflow, w)
            k += lane[1]


@wp.func
def advance_wall(prm: Params, wall_y: wp.array(dtype=wp.float64), wall_v: wp.array(dtype=wp.float64),
                 wall_f: wp.array(dtype=wp.float64), w: int):
    """The top wall one step on under the grains' force summed in wall_f (then cleared) and the
    pressure load P_top L_x (only under a top pressure)."""
    fw = wall_f[w] - prm.top_pressure * prm.box_length  # loaded before the test, as in node_velocity
    vw = wall_v[w] + damped(fw, wall_v[w], prm.local_damping) * (prm.dt / prm.wall_mass)
    y = wall_y[w] + vw * prm.dt
    if prm.top_pressure > ZERO:
        wall_v[w] = vw
        wall_y[w] = y
    wall_f[w] = ZERO
