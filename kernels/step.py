"""One time step after the collider, in one launch: contact geometry and contact law, then the
integrator (YADE's engine list from the contacts on).

Each grain's threads evaluate its contacts (`contact.grain_contacts`) from the state at the start
of the step, which is double-buffered; their parts are summed across them (`common.group_sum`)
and the last of them writes the grain's new state into the other buffer
(`integrate.advance_grain`), so no thread writes what another reads. The fiber's passive forces
run on extra threads. The forces on fiber nodes and on the top wall are sums of many threads'
atomics: the block that finishes a world's part of the step last advances them
(`integrate.advance_nodes`, `advance_wall`). On CUDA one launch can hold several steps, a grid
barrier per world between them (`common.post_step`, `await_step`), which pays the launch's start (its
arguments' loads, the graph node) once for all of them.
"""

import functools

import warp as wp

from .common import (
    GRAINS_DONE, MAX_BLOCK_DIM, NODES_DONE, Params, await_step, block_thread, fresh, group_sum, last_to_arrive,
    load_grain, post_step,
)
from .contact import grain_contacts
from .fiber import fiber_passive
from .integrate import advance_grain, advance_nodes, advance_wall

wp.set_module_options({"enable_backward": False})  # no autodiff: less than half the compile time


# the registers' spills go to shared memory, not local memory (CUDA 13; needs the launch bound)
@wp.kernel(enable_cuda_smem_spilling=True, launch_bounds=MAX_BLOCK_DIM)
def step(
    # Model:
    params: wp.array(dtype=Params),
    grain_rm: wp.array2d(dtype=wp.vec2d),
    grain_inv_inertia: wp.array2d(dtype=wp.float64),
    node_inv_mass: wp.array2d(dtype=wp.float64),
    node_kinematic: wp.array2d(dtype=wp.int32),
    grain_count: wp.array(dtype=wp.int32),
    node_count: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    n_grains: int,
    n_fiber_items: int,
    n_blocks: int,
    slot_threads: int,
    items_per_thread: int,
    steps: int,
    parity: int,
    # Data in (what the lists were built from):
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    node_x_build: wp.array2d(dtype=wp.vec2d),
    node_f_ext: wp.array2d(dtype=wp.vec2d),
    drive_v: wp.array(dtype=wp.vec2d),
    nbr: wp.array3d(dtype=wp.int32),
    nbr_count: wp.array2d(dtype=wp.int32),
    seg_cand: wp.array3d(dtype=wp.int32),
    seg_count: wp.array2d(dtype=wp.int32),
    # Data in/out (the grains' state in two buffers, a step reading [parity] and writing [1 - parity];
    # fiber, wall, tangential histories, force sums, the count of the blocks done with a step):
    grain_x: wp.array3d(dtype=wp.vec2d),
    grain_v: wp.array3d(dtype=wp.vec2d),
    grain_w: wp.array3d(dtype=wp.float64),
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    node_f: wp.array2d(dtype=wp.vec2d),
    wall_y: wp.array(dtype=wp.float64),
    wall_v: wp.array(dtype=wp.float64),
    wall_f: wp.array(dtype=wp.float64),
    nbr_hist: wp.array3d(dtype=wp.float64),
    wall_hist: wp.array3d(dtype=wp.float64),
    fc_seg: wp.array3d(dtype=wp.int32),
    fc_hist: wp.array3d(dtype=wp.float64),
    self_hist: wp.array3d(dtype=wp.float64),
    floor_acc: wp.array2d(dtype=wp.float64),
    seg_acc: wp.array2d(dtype=wp.vec2d),
    barrier: wp.array2d(dtype=wp.int32),
    # Data out (the grains' contact forces, the CPU's scratch for `group_sum` and `group_or`):
    grain_f: wp.array2d(dtype=wp.vec2d),
    lane_f: wp.array3d(dtype=wp.vec3d),
    lane_bits: wp.array3d(dtype=wp.int32),
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """`steps` steps (1 on the CPU) from buffer `parity`, launched with dim (nworld, n_blocks,
    slot_threads): thread (w, b, g) takes items
    b * items_per_thread ... (b + 1) * items_per_thread - 1 of world w; item i < n_grains is grain
    i (slot_threads threads, consecutive), the next n_fiber_items items are `fiber.fiber_passive`'s
    (thread g = 0). One item per thread on a GPU, where the step is bound by the latency of the
    longest thread; on the CPU items_per_thread consecutive grains (see `Model.items_per_thread`).
    n_grains and n_fiber_items are the batch's largest world's; a world's own grain_count[w] and
    node_count[w] bound its items (the others are padding, skipped). A world with active[w] = 0
    is held still: none of its threads does anything."""
    w0, block0, g0 = wp.tid()
    if active[w0] == 0:
        return
    for s in range(steps):
        w = fresh(w0)
        block = fresh(block0)
        g = fresh(g0)
        now = (parity + s) % 2
        x = grain_x[now]
        v = grain_v[now]
        spin = grain_w[now]
        # params[w] at each call, not one copy held through the launch: on CUDA its fields spilled
        for i in range(block * items_per_thread, wp.min((block + 1) * items_per_thread, n_grains + n_fiber_items)):
            if i >= n_grains:
                if g == 0:
                    if s > 0:  # the nodes of this step, advanced by the last block of the step before
                        await_step(barrier, overflow, w, NODES_DONE, s, 0)
                    fiber_passive(params[w], node_inv_mass, node_count[w], node_x, node_v, self_hist, node_f, w,
                                  i - n_grains)
                continue
            if i >= grain_count[w]:
                continue
            count = nbr_count[w, i]
            gr = load_grain(x, v, spin, grain_rm, grain_inv_inertia, grain_x_build, seg_count,
                            fc_seg, w, i)
            part = grain_contacts(params[w], grain_rm, node_inv_mass, node_count[w], slot_threads,
                                  x, v, spin, node_x, node_v, wall_y, wall_v, nbr, count, seg_cand, nbr_hist,
                                  wall_hist, fc_seg, fc_hist, node_f, wall_f, floor_acc, seg_acc, overflow, barrier,
                                  lane_bits, s, w, i, gr, g)
            f = group_sum(part, lane_f, w, i, g, slot_threads)
            if g == slot_threads - 1:
                advance_grain(params[w], gr, f, grain_x[1 - now], grain_v[1 - now], grain_w[1 - now], grain_f, rebuild,
                              overflow, w, i)
        last = last_to_arrive(barrier, w, n_blocks * slot_threads)
        if last == 1:  # the wall, which every grain's next step reads, then the grains go on; then the nodes
            lane = block_thread()
            if lane[0] == 0:
                advance_wall(params[w], wall_y, wall_v, wall_f, w)
            if steps > 1:
                post_step(barrier, w, s, steps, GRAINS_DONE)
            advance_nodes(params[w], node_inv_mass, node_kinematic, node_x_build, node_f_ext, drive_v, node_count[w],
                          node_x, node_v, node_f, rebuild, overflow, w, lane)
            if steps > 1:
                post_step(barrier, w, s, steps, NODES_DONE)
        elif s + 1 < steps:
            await_step(barrier, overflow, w, GRAINS_DONE, s + 1, 1)


@functools.cache
def bounded_step(block_dim: int, min_blocks: int) -> wp.Kernel:
    """`step` compiled, as a module of its own, for min_blocks resident blocks of block_dim threads
    an SM: ptxas keeps it within 64k / (block_dim x min_blocks) registers a thread (`step` takes
    255, one block of 256 an SM) and spills the rest, so that an SM holds more warps to hide the
    memory and float64 latency of a batch's launch of one step. The same code, so the same
    arithmetic; not for a launch of several steps, whose blocks `Model.multi_step` counts at
    `step`'s occupancy."""
    return wp.kernel(step.func, name=f"step_bounded_{block_dim}_{min_blocks}", module="unique",
                     launch_bounds=(block_dim, min_blocks), enable_cuda_smem_spilling=True, enable_backward=False)
