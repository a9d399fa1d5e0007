"""A frame of a run: what the drag loop hands to whoever listens (the viewer registers a
`FrameBuffer`), as plain numpy arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Frame:
    """One picture of the run, as plain numpy arrays (float64 or float32).

    Forces are x and y components of the force from the grains (on x: drag axis, y: lift axis).
    """

    step: int
    time: float
    displacement: float
    grain_pos: np.ndarray  # (n_grains, 2), x wrapped into [0, L_x)
    grain_radius: np.ndarray  # (n_grains,)
    grain_speed: np.ndarray | None  # (n_grains,) |v|, None if unknown
    grain_force: np.ndarray | None  # (n_grains,) |total contact force|, None if unknown
    nodes: np.ndarray  # (n_nodes, 2) fiber nodes, x not wrapped
    segment_force: np.ndarray  # (n_segments, 2) (f_d, f_l) per segment, mean over the last output interval
    driven_node: int
    top_wall: float | None  # y of the top pressure wall, None for a free surface
