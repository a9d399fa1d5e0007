"""One time step, in the order of YADE's engine list: collider (only when the Verlet lists are
due, decided on the device and checked every few steps), then contact geometry, contact law and
integrator in one launch (`kernels/step.py`, with the fiber's internal forces on extra threads).

`Pipeline` records every kernel launch once (`wp.launch(..., record_cmd=True)`), so a step costs
no argument packing in Python; on CUDA the driver captures many steps into one graph.
"""

from __future__ import annotations

import warp as wp

from .kernels import collision, step
from .model import Data, Model


class Pipeline:
    """The recorded kernel launches of one step for a (Model, Data) pair, one set for each of the
    two buffers the grains' state can be in."""

    def __init__(self, m: Model, d: Data):
        self.m, self.d = m, d
        dev = m.device
        nw, ng, nn, ns = m.nworld, m.n_grains, m.n_nodes, m.n_seg
        fiber_items = max(nn, ns * ns)  # items after the grains' in the step: axial, bending, self-contact
        per, st = m.items_per_thread, m.slot_threads
        blocks = (ng + fiber_items + per - 1) // per
        if m.block_dim is not None:  # whole CUDA blocks per world (`last_to_arrive`)
            group = m.block_dim // st
            blocks = (blocks + group - 1) // group * group

        def rec(kernel, dim, inputs):
            return wp.launch(kernel, dim=dim, inputs=inputs, device=dev, record_cmd=True, block_dim=m.block_dim)

        def collide_launches(gx):
            return [
                rec(collision.save_build_state, (nw, ng),
                    [gx, d.nbr, d.nbr_hist, d.nbr_count, d.grain_x_build, d.nbr_old, d.nbr_hist_old, d.nbr_count_old]),
                rec(collision.save_node_build_state, (nw, nn), [d.node_x, d.node_x_build]),
                rec(collision.clear_cells, (nw, m.ny, m.nx), [d.cell_count]),
                rec(collision.bin_grains, (nw, ng), [m.params, m.nx, m.ny, gx, d.cell_count, d.cell_items, d.overflow]),
                rec(collision.build_neighbours, (nw, ng),
                    [m.params, m.grain_radius, m.nx, m.ny, gx, d.cell_count, d.cell_items, d.nbr_old, d.nbr_hist_old,
                     d.nbr_count_old, d.nbr, d.nbr_hist, d.nbr_count, d.overflow]),
                rec(collision.build_segment_candidates, (nw, ng),
                    [m.params, m.grain_radius, ns, gx, d.node_x, d.seg_cand, d.seg_count, d.overflow]),
                rec(collision.clear_flag, 1, [d.rebuild]),
            ]

        def step_launches(now, nxt):
            return [
                rec(step.step, (nw, blocks, st),
                    [m.params, m.grain_radius, m.grain_inv_mass, m.grain_inv_inertia, m.node_inv_mass, m.node_kinematic,
                     ng, nn, fiber_items, blocks, st, per, *now, d.grain_x_build, d.node_x_build, d.node_f_ext, d.drive_v,
                     d.nbr, d.nbr_count, d.seg_cand, d.seg_count, d.node_x, d.node_v, d.node_f, d.wall_y, d.wall_v,
                     d.wall_f, d.nbr_hist, d.wall_hist, d.fc_seg, d.fc_hist, d.self_hist, d.floor_acc, d.seg_acc,
                     d.arrivals, *nxt, d.grain_f, d.lane_f, d.rebuild, d.overflow]),
            ]

        buf = d.grain_buffers
        self.collide_sets = [collide_launches(buf[p][0]) for p in (0, 1)]
        self.step_sets = [step_launches(buf[p], buf[1 - p]) for p in (0, 1)]

    @property
    def step_launches(self) -> list:
        """The launches of one step from the current buffer."""
        return self.step_sets[self.d.parity]

    def collide(self) -> None:
        """Collider: rebuild the Verlet lists (binning, grain and segment candidates, history carry-over)."""
        for launch in self.collide_sets[self.d.parity]:
            launch.launch()

    def step(self, check: bool = True) -> None:
        """Advance every world by one time step; with check, first rebuild the lists if flagged."""
        if check:
            wp.capture_if(self.d.rebuild, self.collide)
        for launch in self.step_launches:
            launch.launch()
        self.d.swap()
