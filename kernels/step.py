"""One time step after the collider, in one launch: contact geometry and contact law, then the
integrator (YADE's engine list from the contacts on).

Each grain's threads evaluate its contacts with grains and walls (`contact.grain_contacts`) from
the state at the start of the step, which is double-buffered; their parts are summed across them
(`common.group_sum`) and the last of them writes the grain's new state into the other buffer
(`integrate.advance_grain`), so no thread writes what another reads. The fiber has a block of its
own in each world (the first): it evaluates the grain-fiber contacts of the grains at the fiber
(`contact.fiber_grain_contacts`) and posts their forces, which those grains' threads wait for and
add to their own (FIBER_DONE), then the fiber's passive forces (`fiber.fiber_passive`) and the
nodes' update (`integrate.advance_nodes`), met at block barriers, while the grains go on; the
block that finishes the grains' part of the step last advances the top wall (`advance_wall`), the
sum of many threads' atomics. On CUDA one launch can hold several steps, a grid barrier per world
between them (`common.post_step`, `await_step`; with a free surface, no wall to move, the blocks
wait for the arrivals' count itself, `await_grains`), which pays the launch's start (its arguments'
loads, the graph node) once for all of them; on the CPU, which runs a launch's threads in turn,
the fiber's block runs first. A batch's launch of one step may also be two (`step_kernel`): the
fiber's blocks alone, then the grains' compiled without the fiber's code, with fiber_groups = 0.
"""

import functools

import warp as wp

from .common import (
    ARRIVALS, FIBER_DONE, GRAINS_DONE, MAX_BLOCK_DIM, ZERO, Params, await_step, block_sync, block_thread, fresh,
    group_sum, last_to_arrive, load_grain, post_step,
)
from .contact import fiber_grain_contacts, grain_contacts
from .fiber import fiber_passive
from .integrate import advance_grain, advance_nodes, advance_wall

wp.set_module_options({"enable_backward": False})  # no autodiff: less than half the compile time


@wp.func
def await_grains(prm: Params, barrier: wp.array2d(dtype=wp.int32), overflow: wp.array(dtype=wp.int32), w: int,
                 s: int, threads: int):
    """Wait (the calling block) until world w's grains of step s - 1 of the launch, `threads` threads
    in whole blocks, and its top wall are written: under a top pressure for the wall's post
    (GRAINS_DONE, by the block that arrived last once it has advanced the wall), else, the wall
    fixed, for the arrivals themselves (ARRIVALS: s times the grains' blocks), one post less."""
    if prm.top_pressure > ZERO:
        await_step(barrier, overflow, w, GRAINS_DONE, s, 1)
    else:
        await_step(barrier, overflow, w, ARRIVALS, s * (threads // block_thread()[1]), 1)


@wp.func
def fiber_step(
    prm: Params,
    grain_rm: wp.array2d(dtype=wp.vec2d),
    grain_inv_inertia: wp.array2d(dtype=wp.float64),
    node_inv_mass: wp.array2d(dtype=wp.float64),
    node_kinematic: wp.array2d(dtype=wp.int32),
    n_nodes: int,
    fiber_lanes: int,
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    node_x_build: wp.array2d(dtype=wp.vec2d),
    node_f_ext: wp.array2d(dtype=wp.vec2d),
    drive_v: wp.array(dtype=wp.vec2d),
    fiber_grains: wp.array2d(dtype=wp.int32),
    n_fiber_grains: int,
    seg_cand: wp.array3d(dtype=wp.int32),
    seg_count: wp.array2d(dtype=wp.int32),
    self_cand: wp.array2d(dtype=wp.int32),
    n_self: int,
    node_x: wp.array2d(dtype=wp.vec2d),
    node_v: wp.array2d(dtype=wp.vec2d),
    node_f: wp.array2d(dtype=wp.vec2d),
    fc_seg: wp.array3d(dtype=wp.int32),
    fc_hist: wp.array3d(dtype=wp.float64),
    self_hist: wp.array3d(dtype=wp.float64),
    seg_acc: wp.array2d(dtype=wp.vec2d),
    barrier: wp.array2d(dtype=wp.int32),
    lane_bits: wp.array3d(dtype=wp.int32),
    grain_fib: wp.array2d(dtype=wp.vec3d),
    rebuild: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    s: int,
    w: int,
    lane: wp.vec2i,
):
    """Step s of the launch for world w's fiber, by the threads of its block (lane: this thread's
    index, the block's size): the grain-fiber contacts, their forces posted to the grains
    (FIBER_DONE; only where some grain waits for them), then the fiber's own forces, items t =
    lane[0] + k lane[1] of its items j < n_seg and its n_self self-contact candidates
    self_cand[w, :n_self] (`fiber.fiber_passive`), and the nodes one step on. Its reactions on the
    nodes are summed before the passive forces, in the grains' order on the CPU."""
    fiber_grain_contacts(prm, grain_rm, grain_inv_inertia, node_inv_mass, n_nodes, fiber_lanes, grain_x, grain_v,
                         grain_w, grain_x_build, node_x, node_v, fiber_grains, n_fiber_grains, seg_cand, seg_count,
                         fc_seg, fc_hist, node_f, seg_acc, overflow, lane_bits, grain_fib, w, lane)
    if n_fiber_grains > 0:
        post_step(barrier, w, FIBER_DONE, s + 1)
    t = lane[0]
    while t < n_nodes - 1 + n_self:
        j = t
        if t >= n_nodes - 1:
            j = self_cand[w, t - n_nodes + 1]
        fiber_passive(prm, node_inv_mass, n_nodes, node_x, node_v, self_hist, node_f, w, j)
        t += lane[1]
    block_sync()  # every force on the nodes summed
    advance_nodes(prm, node_inv_mass, node_kinematic, node_x_build, node_f_ext, drive_v, n_nodes, node_x, node_v,
                  node_f, rebuild, overflow, w, lane)
    block_sync()  # the nodes written before the next step's contacts read them


def step_function(fiber: bool = True, grains: bool = True):
    """The step kernel's Python function, with the fiber's block's code (fiber) and the grains'
    (grains) or without it (`wp.static`: compiled out). Both: one launch takes a world's fiber and
    its grains (`step`); a CUDA batch may launch them as two kernels (`step_kernel(grains=False)`,
    then `step_kernel(fiber=False)`), the grains' then without the fiber's registers and spills.
    Those two are one step a launch (`Model.fiber_launch`): the grid barriers between a launch's
    steps (multi) are compiled only into the kernel of both."""

    multi = fiber and grains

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
        n_blocks: int,
        fiber_groups: int,
        fiber_threads: int,
        fiber_lanes: int,
        slot_threads: int,
        load_ahead: int,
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
        fiber_grains: wp.array2d(dtype=wp.int32),
        fiber_grain_count: wp.array(dtype=wp.int32),
        self_cand: wp.array2d(dtype=wp.int32),
        self_count: wp.array(dtype=wp.int32),
        # Data in/out (the grains' state in two buffers, a step reading [parity] and writing [1 - parity];
        # fiber, wall, tangential histories, force sums, the launch's flags and arrival count):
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
        # Data out (the grains' contact forces, their fiber contacts' part, the CPU's scratch for
        # `group_sum` and `group_or`):
        grain_f: wp.array2d(dtype=wp.vec2d),
        grain_fib: wp.array2d(dtype=wp.vec3d),
        lane_f: wp.array3d(dtype=wp.vec3d),
        lane_bits: wp.array3d(dtype=wp.int32),
        rebuild: wp.array(dtype=wp.int32),
        overflow: wp.array(dtype=wp.int32),
    ):
        """`steps` steps (1 on the CPU) from buffer `parity`, launched with dim (nworld, n_blocks,
        slot_threads): the first fiber_groups groups of world w are its fiber's block (`fiber_step`,
        its first fiber_threads threads: one CUDA block, one thread on the CPU); in the others thread
        (w, b, g) takes grains (b - fiber_groups) * items_per_thread ... (b - fiber_groups + 1) *
        items_per_thread - 1 of world w, slot_threads consecutive threads a grain. One grain per
        thread group on a GPU, where the step is bound by the latency of the longest thread; on the CPU
        items_per_thread consecutive grains (see `Model.items_per_thread`). n_grains is the batch's
        largest world's; a world's own grain_count[w] and node_count[w] bound its items (the others
        are padding, skipped). A world with active[w] = 0 is held still: none of its
        threads does anything."""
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
            if block < fiber_groups:
                if wp.static(not fiber):
                    continue
                t = block * slot_threads + g
                if t < fiber_threads:
                    n_fiber_grains = fiber_grain_count[w]
                    # the grains of step s written; without grains at the fiber the fiber needs none of them
                    if wp.static(multi):
                        if s > 0 and n_fiber_grains > 0:
                            await_grains(params[w], barrier, overflow, w, s, (n_blocks - fiber_groups) * slot_threads)
                    fiber_step(params[w], grain_rm, grain_inv_inertia, node_inv_mass, node_kinematic, node_count[w],
                               fiber_lanes, x, v, spin, grain_x_build, node_x_build, node_f_ext, drive_v, fiber_grains,
                               n_fiber_grains, seg_cand, seg_count, self_cand, self_count[w], node_x, node_v, node_f,
                               fc_seg, fc_hist, self_hist, seg_acc, barrier, lane_bits, grain_fib, rebuild, overflow, s,
                               w, wp.vec2i(t, fiber_threads))
                continue
            if wp.static(not grains):
                continue
            # params[w] at each call, not one copy held through the launch: on CUDA its fields spilled
            first = (block - fiber_groups) * items_per_thread
            for i in range(first, wp.min(first + items_per_thread, grain_count[w])):
                gr = load_grain(x, v, spin, grain_rm, grain_inv_inertia, grain_x_build, seg_count, fc_seg, w, i)
                part = grain_contacts(params[w], grain_rm, slot_threads, load_ahead, x, v, spin, wall_y, wall_v, nbr,
                                      nbr_count[w, i], nbr_hist, wall_hist, fc_seg, fc_hist, grain_fib, wall_f,
                                      floor_acc, overflow, barrier, s, w, i, gr, g)
                f = group_sum(part, lane_f, w, i, g, slot_threads)
                if g == slot_threads - 1:
                    advance_grain(params[w], gr, f, grain_x[1 - now], grain_v[1 - now], grain_w[1 - now], grain_f,
                                  rebuild, overflow, w, i)
            last = last_to_arrive(barrier, w, (n_blocks - fiber_groups) * slot_threads, s, steps)
            if last == 1:  # the wall, which every grain's next step reads, then the grains go on
                if block_thread()[0] == 0:
                    advance_wall(params[w], wall_y, wall_v, wall_f, w)
                    if s + 1 == steps:  # every grain at the fiber done with the launch's last post
                        barrier[w, FIBER_DONE] = 0
                if wp.static(multi):
                    if steps > 1 and params[w].top_pressure > ZERO:  # a wall that moves: posted once advanced
                        post_step(barrier, w, GRAINS_DONE, (s + 1) % steps)
            elif wp.static(multi):
                if s + 1 < steps:
                    await_grains(params[w], barrier, overflow, w, s + 1, (n_blocks - fiber_groups) * slot_threads)

    return step


# the registers' spills go to shared memory, not local memory (CUDA 13; needs the launch bound)
step = wp.kernel(step_function(), name="step", enable_cuda_smem_spilling=True, launch_bounds=MAX_BLOCK_DIM)


@functools.cache
def step_kernel(block_dim: int = 0, min_blocks: int = 0, fiber: bool = True, grains: bool = True) -> wp.Kernel:
    """The step kernel with the fiber's code, the grains' or both (`step_function`), compiled for
    min_blocks resident blocks of block_dim threads an SM (0: unbounded), as a module of its own
    (`step` itself where that is all). With a bound ptxas keeps it within 64k / (block_dim x
    min_blocks) registers a thread (`step` takes 255, one block of 256 an SM) and spills the rest,
    so that an SM holds more warps to hide the memory and float64 latency of a batch's launch of one
    step. The same code, so the same arithmetic; a bound is not for a launch of several steps, whose
    blocks `Model.multi_step` counts at `step`'s occupancy."""
    if fiber and grains and not min_blocks:
        return step
    parts = ("fiber_" if fiber else "") + ("grains_" if grains else "")
    return wp.kernel(step_function(fiber, grains), name=f"step_{parts}{block_dim or 0}_{min_blocks}", module="unique",
                     launch_bounds=(block_dim, min_blocks) if min_blocks else MAX_BLOCK_DIM,
                     enable_cuda_smem_spilling=True, enable_backward=False)
