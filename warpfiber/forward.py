"""One time step, in the order of YADE's engine list: collider (only when the Verlet lists are
due, decided on the device and checked every few steps), contact geometry + contact law (one
launch, with the fiber's internal forces on extra threads), integrator (grains, fiber nodes and
wall: one launch).

`Pipeline` records every kernel launch once (`wp.launch(..., record_cmd=True)`), so a step costs
no argument packing in Python; on CUDA the driver captures many steps into one graph.
"""

from __future__ import annotations

import warp as wp

from .kernels import collision, contact, integrate
from .model import Data, Model


class Pipeline:
    """The recorded kernel launches of one step for a (Model, Data) pair."""

    def __init__(self, m: Model, d: Data):
        self.m, self.d = m, d
        dev = m.device
        nw, ng, nn, ns = m.nworld, m.n_grains, m.n_nodes, m.n_seg
        fiber_items = max(nn, ns * ns)  # items after the grains' in contacts: axial, bending, self-contact
        per = m.items_per_thread

        def blocks(n):
            return (n + per - 1) // per

        def rec(kernel, dim, inputs):
            return wp.launch(kernel, dim=dim, inputs=inputs, device=dev, record_cmd=True, block_dim=m.block_dim)

        self.collide_launches = [
            rec(collision.save_build_state, (nw, ng),
                [d.grain_x, d.nbr, d.nbr_hist, d.nbr_count, d.grain_x_build, d.nbr_old, d.nbr_hist_old, d.nbr_count_old]),
            rec(collision.save_node_build_state, (nw, nn), [d.node_x, d.node_x_build]),
            rec(collision.clear_cells, (nw, m.ny, m.nx), [d.cell_count]),
            rec(collision.bin_grains, (nw, ng), [m.params, m.nx, m.ny, d.grain_x, d.cell_count, d.cell_items, d.overflow]),
            rec(collision.build_neighbours, (nw, ng),
                [m.params, m.grain_radius, m.nx, m.ny, d.grain_x, d.cell_count, d.cell_items, d.nbr_old, d.nbr_hist_old,
                 d.nbr_count_old, d.nbr, d.nbr_hist, d.nbr_count, d.overflow]),
            rec(collision.build_segment_candidates, (nw, ng),
                [m.params, m.grain_radius, ns, d.grain_x, d.node_x, d.seg_cand, d.seg_count, d.overflow]),
            rec(collision.clear_flag, 1, [d.rebuild]),
        ]
        self.step_launches = [
            rec(contact.contacts, (nw, blocks(ng + fiber_items), m.slot_threads),
                [m.params, m.grain_radius, m.grain_inv_mass, m.node_inv_mass, ng, nn, fiber_items, m.slot_threads, per,
                 d.grain_x, d.grain_v, d.grain_w, d.node_x, d.node_v, d.wall_y, d.wall_v, d.nbr, d.nbr_count,
                 d.seg_cand, d.seg_count, d.nbr_hist, d.wall_hist, d.fc_seg, d.fc_hist, d.self_hist,
                 d.pair_f, d.wall_fiber_f, d.node_f, d.wall_f, d.floor_acc, d.seg_acc, d.overflow]),
            rec(integrate.integrate, (nw, blocks(ng + nn + 1)),
                [m.params, m.grain_inv_mass, m.grain_inv_inertia, m.node_inv_mass, m.node_kinematic, ng, nn, per,
                 d.grain_x_build, d.node_x_build, d.node_f_ext, d.drive_v, d.nbr_count, d.pair_f, d.wall_fiber_f,
                 d.grain_x, d.grain_v, d.grain_w, d.node_x, d.node_v, d.node_f, d.wall_y, d.wall_v, d.wall_f,
                 d.grain_f, d.rebuild, d.overflow]),
        ]

    def collide(self) -> None:
        """Collider: rebuild the Verlet lists (binning, grain and segment candidates, history carry-over)."""
        for launch in self.collide_launches:
            launch.launch()

    def step(self, check: bool = True) -> None:
        """Advance every world by one time step; with check, first rebuild the lists if flagged."""
        if check:
            wp.capture_if(self.d.rebuild, self.collide)
        for launch in self.step_launches:
            launch.launch()
