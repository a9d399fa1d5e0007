"""One time step, in the order of YADE's engine list: collider (only when the Verlet lists are
due, decided on the device and checked every few steps), contact geometry + contact law (with the
fiber's internal forces on extra threads of the second launch, whose grain threads also advance
their grains), integrator (fiber nodes and wall).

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
        fiber_items = max(nn, ns * ns)  # items after the grains' in grain_contacts: axial, bending, self-contact
        per = m.items_per_thread

        def blocks(n):
            return (n + per - 1) // per

        def rec(kernel, dim, inputs):
            return wp.launch(kernel, dim=dim, inputs=inputs, device=dev, record_cmd=True, block_dim=m.block_dim)

        # the mirror slots follow from the lists alone (rebuilt, not saved, with a checkpoint)
        self.link_mirrors = rec(collision.link_mirrors, (nw, ng), [d.nbr, d.nbr_count, d.nbr_mirror])
        self.collide_launches = [
            rec(collision.save_build_state, (nw, ng),
                [d.grain_x, d.nbr, d.nbr_hist, d.nbr_count, d.grain_x_build, d.nbr_old, d.nbr_hist_old, d.nbr_count_old]),
            rec(collision.save_node_build_state, (nw, nn), [d.node_x, d.node_x_build]),
            rec(collision.clear_cells, (nw, m.ny, m.nx), [d.cell_count]),
            rec(collision.bin_grains, (nw, ng), [m.params, m.nx, m.ny, d.grain_x, d.cell_count, d.cell_items, d.overflow]),
            rec(collision.build_neighbours, (nw, ng),
                [m.params, m.grain_radius, m.nx, m.ny, d.grain_x, d.cell_count, d.cell_items, d.nbr_old, d.nbr_hist_old,
                 d.nbr_count_old, d.nbr, d.nbr_hist, d.nbr_count, d.overflow]),
            self.link_mirrors,
            rec(collision.build_segment_candidates, (nw, ng),
                [m.params, m.grain_radius, ns, d.grain_x, d.node_x, d.seg_cand, d.seg_count, d.overflow]),
            rec(collision.clear_flag, 1, [d.rebuild]),
        ]
        self.step_launches = [
            rec(contact.slot_contacts, (nw, blocks(ng), m.slot_threads),
                [m.params, m.grain_radius, m.grain_inv_mass, ng, nn, m.slot_threads, per,
                 d.grain_x, d.grain_v, d.grain_w, d.node_x, d.nbr, d.nbr_count, d.seg_cand, d.seg_count,
                 d.nbr_hist, d.pair_f, d.pair_t, d.seg_gap]),
            rec(contact.grain_contacts, (nw, blocks(ng + fiber_items)),
                [m.params, m.grain_radius, m.grain_inv_mass, m.grain_inv_inertia, m.node_inv_mass, ng, nn, fiber_items, per,
                 d.grain_x_build, d.node_x, d.node_v, d.wall_y, d.wall_v, d.nbr, d.nbr_count, d.nbr_mirror,
                 d.seg_cand, d.seg_count, d.pair_f, d.pair_t, d.seg_gap,
                 d.grain_x, d.grain_v, d.grain_w, d.wall_hist, d.fc_seg, d.fc_hist, d.self_hist,
                 d.grain_f, d.node_f, d.wall_f, d.floor_acc, d.seg_acc, d.rebuild, d.overflow]),
            rec(integrate.integrate, (nw, nn + 1),
                [m.params, m.node_inv_mass, m.node_kinematic, nn,
                 d.node_x_build, d.node_f_ext, d.drive_v,
                 d.node_x, d.node_v, d.node_f, d.wall_y, d.wall_v, d.wall_f, d.rebuild, d.overflow]),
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
