"""One time step, in the order of YADE's engine list: collider (only when the Verlet lists are
due, decided on the device and checked every few steps), then contact geometry, contact law and
integrator in one launch (`kernels/step.py`, the fiber's contacts, forces and nodes in a block of their own),
which on a GPU holds all the steps between two list checks when the launch fits on it at once.

`Pipeline` records every kernel launch once (`wp.launch(..., record_cmd=True)`), so a step costs
no argument packing in Python; on CUDA the driver captures many steps into one graph.
"""

from __future__ import annotations

import warp as wp

from .kernels import collision, step
from .model import Data, Model


class Pipeline:
    """The recorded kernel launches for a (Model, Data) pair: the collider's, one set for each of
    the two buffers the grains' state can be in, and the step's."""

    def __init__(self, m: Model, d: Data):
        self.m, self.d = m, d
        dev = m.device
        nw, ng, nn = m.nworld, m.n_grains, m.n_nodes

        def rec(kernel, dim, inputs, block_dim=m.block_dim):
            return wp.launch(kernel, dim=dim, inputs=inputs, device=dev, record_cmd=True, block_dim=block_dim)

        def collide_launches(gx):
            return [
                rec(collision.mark_due, nw, [m.active, m.check_every, m.check_offset, 0, d.rebuild, d.due]),
                rec(collision.save_build_state, (nw, ng),
                    [m.grain_count, d.due, gx, d.nbr, d.nbr_hist, d.nbr_count, d.grain_x_build, d.nbr_old,
                     d.nbr_hist_old, d.nbr_count_old]),
                rec(collision.save_node_build_state, (nw, nn), [m.node_count, d.due, d.node_x, d.node_x_build]),
                rec(collision.clear_cells, (nw, m.ny, m.nx), [d.due, d.cell_count, d.fiber_grain_count, d.self_count]),
                rec(collision.bin_grains, (nw, ng),
                    [m.params, m.grain_count, m.nx, m.ny, d.due, gx, d.cell_count, d.cell_items, d.overflow]),
                rec(collision.build_neighbours, (nw, ng),
                    [m.params, m.grain_rm, m.grain_count, m.grain_id, m.grain_slot, m.nx, m.ny, d.due, gx,
                     d.cell_count, d.cell_items, d.nbr_old, d.nbr_hist_old, d.nbr_count_old, d.nbr, d.nbr_hist,
                     d.nbr_count, d.overflow]),
                rec(collision.build_segment_candidates, (nw, ng),
                    [m.params, m.grain_rm, m.grain_count, m.node_count, d.due, gx, d.node_x, d.seg_cand,
                     d.seg_count, d.fiber_grains, d.fiber_grain_count, d.overflow]),
                rec(collision.build_self_candidates, (nw, m.n_fiber_items),
                    [m.params, m.node_count, d.due, d.node_x, d.self_cand, d.self_count]),
                rec(collision.clear_flags, 1, [nw, d.due, d.rebuild]),
            ]

        self.collide_sets = [collide_launches(d.grain_x_buf[p]) for p in (0, 1)]
        def step_launch(kernel, first_block, n_blocks, block_dim=m.block_dim):
            """A launch of `kernel` over blocks first_block ... n_blocks - 1 of each world's step."""
            return rec(
                kernel, (nw, n_blocks - first_block, m.slot_threads),
                [m.params, m.grain_rm, m.grain_inv_inertia, m.node_inv_mass, m.node_kinematic,
                 m.grain_count, m.node_count, m.active, ng, n_blocks - first_block, m.fiber_groups - first_block,
                 m.fiber_threads, m.fiber_lanes, m.slot_threads, m.load_ahead, m.items_per_thread, 1, 0,
                 d.grain_x_build, d.node_x_build, d.node_f_ext, d.drive_v, d.nbr, d.nbr_count, d.seg_cand, d.seg_count,
                 d.fiber_grains, d.fiber_grain_count, d.self_cand, d.self_count, d.grain_x_buf, d.grain_v_buf,
                 d.grain_w_buf, d.node_x, d.node_v, d.node_f, d.wall_y, d.wall_v, d.wall_f, d.nbr_hist, d.wall_hist,
                 d.fc_seg, d.fc_hist, d.self_hist, d.floor_acc, d.seg_acc, d.barrier, d.grain_f, d.grain_fib, d.lane_f,
                 d.lane_bits, d.rebuild, d.overflow], block_dim)

        if m.fiber_launch == "own":  # the fiber's blocks, then the grains' without the fiber's code
            self.step_launches = [
                step_launch(step.step_kernel(grains=False), 0, m.fiber_groups, m.fiber_threads),
                step_launch(step.step_kernel(m.block_dim, m.min_blocks, fiber=False), m.fiber_groups, m.n_blocks)]
        else:
            self.step_launches = [step_launch(step.step_kernel(m.block_dim, m.min_blocks), 0, m.n_blocks)]

    def collide(self, step: int) -> None:
        """Collider before step `step` of the batch (modulo the checks' common period): rebuild the
        Verlet lists (binning, grain and segment candidates, history carry-over) of the worlds
        that check them now and are flagged."""
        due, *rebuild = self.collide_sets[self.d.parity]
        due.set_param_by_name("step", step)
        due.launch()
        for launch in rebuild:
            launch.launch()

    def launch_steps(self, n: int) -> None:
        """One launch of the step kernel advancing every world by n time steps (n = 1 on the CPU)."""
        for launch in self.step_launches:
            launch.set_param_by_name("steps", n)
            launch.set_param_by_name("parity", self.d.parity)
            launch.launch()
        self.d.swap(n)

    def advance(self, n: int, step: int | None = None) -> None:
        """Advance every world by n time steps, within one interval between list checks; first,
        when `step` is given, the collider of that step if some world is flagged."""
        if step is not None:
            wp.capture_if(self.d.rebuild_any, lambda: self.collide(step))
        for _ in range(1 if self.m.multi_step else n):
            self.launch_steps(n if self.m.multi_step else 1)
