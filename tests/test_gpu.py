"""CPU and CUDA agree on a short run (SPEC §5; runs only where a CUDA device exists)."""

import math

import numpy as np
import pytest
import warp as wp

from warpfiber.bench import lattice_bed
from warpfiber.config import load_config
from warpfiber.prepare import drag_kinematics
from warpfiber.scene import fiber_nodes, make_scene, physics_from_config, remove_overlapping
from warpfiber.simulation import Simulation

pytestmark = pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")


def dragged_bed(device):
    x, r, box, height = lattice_bed(3000, seed=1)
    rng = np.random.default_rng(2)
    x[:, 0] += rng.uniform(-1e-4, 1e-4, len(x))  # break the lattice symmetry: varied overlaps ~1e-4
    r = 0.5 + 1e-4 * rng.uniform(0, 1, len(x))
    cfg = load_config(None, [f"bed.length={box}", f"bed.height={height}", "fiber.length=10.5", "fiber.depth=8", "fiber.angle=60",
                             "contact.young=1e6"])
    nodes = fiber_nodes(cfg, (0.3 * box, height - 8))
    keep = remove_overlapping(x, r, nodes, 0.24, box)  # leave grains pressed 0.01 d into the fiber
    sim = Simulation(make_scene(cfg, x[keep], r[keep], nodes), physics_from_config(cfg, 2e-5), device=device,
                     chunk=100)
    sim.set_fiber_mode(drag_kinematics(cfg, len(nodes)), drive_v=(5.0, 0.0))  # 0.2 d in 2000 steps
    return sim


def test_cpu_and_cuda_agree_on_a_short_run():
    """Same lists and contacts; positions and forces equal within round-off growth (float64
    atomics on the GPU sum the node forces in another order, so bitwise equality is not expected)."""
    cpu, gpu = dragged_bed("cpu"), dragged_bed("cuda")
    for _ in range(5):
        cpu.step(400)
        gpu.step(400)  # 4 graph launches of 100 steps
    for name in ("nbr", "nbr_count", "seg_count", "fc_seg"):
        assert np.array_equal(getattr(cpu.d, name).numpy(), getattr(gpu.d, name).numpy()), name
    xc, xg = cpu.grain_positions(), gpu.grain_positions()
    assert np.abs(xc - xg).max() < 1e-9
    assert np.abs(cpu.node_positions() - gpu.node_positions()).max() < 1e-9
    fc, fg = cpu.grain_forces(), gpu.grain_forces()
    scale = np.abs(fc).max()
    assert np.abs(fc - fg).max() < 1e-6 * scale
    assert (cpu.d.fc_seg.numpy() >= 0).sum() > 0  # grains touch the fiber
    sc, sg = cpu.take_segment_force_sum(), gpu.take_segment_force_sum()
    assert np.abs(sc - sg).max() < 1e-6 * np.abs(sc).max()
    assert cpu.step_count == gpu.step_count == 2000
