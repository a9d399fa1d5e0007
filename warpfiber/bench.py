"""`warpfiber bench`: steps/s of the engine on a reference-size bed with a dragged fiber.

By default the bed is the paper's reference run in its drag (`REFERENCE_STATE`, shipped with the
package: its latest checkpoint, the fiber bent and its grain contacts as the run left them, the
run's dt), so that the time of a step is what a user's run costs. `--from-run FILE` times another
run file's checkpoint the same way.

With --lattice (or --grains N) the bed is a triangular lattice of grains of diameter 1 (+1e-6
jitter) at pitch 1, so every grain has its six neighbours in contact (overlaps ~1e-6 d, forces of
the order of the weight at depth 50): a dense, slightly denser than random, contact network. A
41-node fiber (eta = 0.1, paper constants) stands across the bed with its middle node dragged at
v = 0.5 and the paper's dt = 2e-6. Contact search is included: lists are rebuilt whenever the
skin test asks for it, and the cost of one forced rebuild is timed separately.
"""

from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

from pathlib import Path

from .config import load_config
from .scene import driven_node, fiber_nodes, make_scene, physics_from_config, remove_overlapping
from .simulation import Simulation


# the reference case (L_f = 20.5, eta = 0.1, seed 0, dt = 2e-5) in its drag:
# `runfile.compact_copy(..., state=True)` of its run file (docs/performance.md says how it was made)
REFERENCE_STATE = Path(__file__).resolve().parent / "data" / "reference_state.h5"


def lattice_bed(n_grains: int, aspect: float = 4.0, seed: int = 0):
    """Triangular lattice of about n_grains unit grains filling a box of width ~aspect x height."""
    rows = max(4, int(round(math.sqrt(n_grains / aspect / math.sqrt(0.75)))))
    cols = max(4, int(round(n_grains / rows)))
    rng = np.random.default_rng(seed)
    x = np.array([[(i + 0.5 * (j % 2) + 0.25), 0.5 + j * math.sqrt(0.75)] for j in range(rows) for i in range(cols)])
    r = 0.5 + 1e-6 * rng.uniform(0, 1, len(x))
    return x, r, float(cols), rows * math.sqrt(0.75)


def timed_steps(sim: Simulation, steps: int) -> float:
    """Seconds for `steps` steps after a warm-up of two chunks (compile, capture, first list build)."""
    sim.step(2 * sim.chunk)
    sim.synchronize()
    t0 = time.perf_counter()
    sim.step(steps)
    sim.synchronize()
    return time.perf_counter() - t0


def rebuild_lists(sim: Simulation) -> float:
    """Seconds of one forced rebuild of every world's lists, at the steps where they check them
    (the copies of one bed share their check offset, a checkpoint's being its step count; other
    runs' differ)."""
    sim.d.rebuild.fill_(1)
    sim.synchronize()
    t0 = time.perf_counter()
    with wp.ScopedDevice(sim.device):
        for step in sorted({sim.m.check_step(w) for w in range(sim.m.nworld)}):
            sim.pipeline.collide(step)
    sim.synchronize()
    seconds = time.perf_counter() - t0
    if sim.d.rebuild.numpy().any():
        raise RuntimeError("bench: the forced list rebuild did not run in every world")
    return seconds


def timed_blocks(sim: Simulation, steps: int, block: int, viewer=None, cfg=None) -> tuple[float, int]:
    """(seconds, frames published) for `steps` steps in blocks, publishing a viewer frame between
    blocks when asked (the drag loop's `advance`)."""
    from .experiment import advance, frame

    seg = np.zeros((sim.m.n_seg, 2))
    sim.synchronize()
    t0 = time.perf_counter()
    frames = advance(sim, steps // block * block, block, viewer, lambda: frame(sim, cfg, seg))
    sim.synchronize()
    return time.perf_counter() - t0, frames


def viewed_blocks(sim: Simulation, steps: int, block: int, cfg, view_client: str, info: dict) -> tuple[float, int]:
    """(seconds, frames) of `timed_blocks` with a live viewer serving one client (its own server,
    started and stopped around the timing)."""
    from .viewer.app import serve_live
    from .viewer.frames import FrameBuffer
    from .viewer.screenshot import viewer_client

    buffer = FrameBuffer()
    buffer.info.update(name="bench", L_f=cfg.fiber.length, eta=cfg.fiber.eta, chi=0.0, d_f=cfg.fiber.diameter,
                       steady_from=0.0, steady_to=1.0, **info)
    app = serve_live(buffer, host="127.0.0.1", port=0)
    try:
        with viewer_client(app.url, view_client):  # the viewer only asks for frames while a client is connected
            return timed_blocks(sim, steps, block, buffer, cfg)
    finally:
        app.stop()


def kernel_times(sim: Simulation, repeats: int = 200) -> dict[str, float]:
    """Mean time (µs) a step of the step kernel takes (of its two, the fiber's and the grains',
    where `Model.fiber_launch` is "own"; keyed by its name, theirs joined by "+"), launched alone `repeats` times in a
    row as in a step (a launch holding `check_every` steps where `Model.multi_step`): on CUDA
    replayed as one CUDA graph (the kernel's device time plus a graph node's cost, what it costs
    inside a step), on the CPU the wall time. Repeating a step's kernel alone changes the state:
    call it last."""
    steps = sim.steps_per_launch
    pipe = sim.pipeline
    with wp.ScopedDevice(sim.device):
        graph = None
        if sim.device.startswith("cuda"):
            with wp.ScopedCapture(force_module_load=False) as cap:  # loaded: no other block size built
                for _ in range(repeats):
                    pipe.launch_steps(steps)
            graph = cap.graph
        for _ in range(2):  # a warm-up pass, then the timed one
            sim.synchronize()
            t0 = time.perf_counter()
            if graph is not None:
                wp.capture_launch(graph)
            else:
                for _ in range(repeats):
                    pipe.launch_steps(steps)
            sim.synchronize()
    name = "+".join(launch.kernel.key for launch in pipe.step_launches)
    return {name: 1e6 * (time.perf_counter() - t0) / (repeats * steps)}


def _run_file_bed(paths: list, device, options):
    """(sim, cfg, dt, label): a world of the latest checkpoint of each run file in paths (each at
    its dt); cfg and dt the first's."""
    from .experiment import checkpoint_simulation

    plans, sim, _, scalars = checkpoint_simulation(paths, device, **options)
    first = f"{paths[0]}, checkpoint at step {int(scalars[0]['step'])}"
    distinct = list(dict.fromkeys(str(p) for p in paths))
    label = first if len(distinct) == 1 else f"{len(distinct)} run files' latest checkpoints: {', '.join(distinct)}"
    return sim, plans[0].cfg, plans[0].dt, label


def _lattice_sim(n_grains: int, fiber_length: float, worlds: int, device, options):
    """(sim, cfg, dt): `worlds` copies of the lattice bed with the reference fiber (at most 0.8 of
    the bed's height) at depth min(22, 0.45 L_y), its middle node driven, dt = 2e-6."""
    x, r, box, height = lattice_bed(n_grains)
    depth = min(22.0, 0.45 * height)
    cfg = load_config(None, [f"bed.length={box}", f"bed.height={height}",
                             f"fiber.length={min(fiber_length, 0.8 * height)}", f"fiber.depth={depth}"])
    nodes = fiber_nodes(cfg, (0.25 * box, height - depth))
    keep = remove_overlapping(x, r, nodes, cfg.fiber.diameter / 2, box)
    scene = make_scene(cfg, x[keep], r[keep], nodes)
    dt = 2e-6
    sim = Simulation([scene] * worlds, [physics_from_config(cfg, dt)] * worlds, device=device, **options)
    kin = np.zeros(scene.n_nodes, np.int32)
    kin[driven_node(cfg)] = 1
    sim.set_fiber_mode(kin, drive_v=(cfg.drag.velocity, 0.0))
    return sim, cfg, dt


def bench(device: str = "auto", n_grains: int | None = None, steps: int | None = None, fiber_length: float = 20.5,
          view: bool = False, profile: bool = False, view_client: str = "browser", worlds: int | None = None,
          slot_threads: int | None = None, block_dim: int | None = None, view_repeats: int = 3,
          multi_step: bool | None = None, from_run: str | list[str] | None = None, lattice: bool = False,
          skin: float | None = None, min_blocks: int | None = None, grain_order: str | None = None,
          fiber_launch: str | None = None) -> dict:
    """Time `steps` steps (default: 20000 on CUDA, 2000 on the CPU) after a warm-up, of `worlds`
    copies of the bed stepped together in one batch (grain-steps count every world); with view,
    also time them with a live viewer taking frames at its own rate for a connected client
    (view_client "browser": headless Chromium; "socket": a websocket client draining the messages),
    in blocks of one chunk of steps as in the drag loop, view_repeats times alternated with the same
    steps without it, every run from one saved state; the overhead is the median of the pairs'.
    slot_threads, block_dim, multi_step, min_blocks, grain_order, fiber_launch: see `Model` (None:
    the device's default). The bed: the latest checkpoint of the run file from_run (its bed, fiber
    and contacts as the run left them, its dt; the file is only read; `worlds` copies of it, default
    1), by default `REFERENCE_STATE`'s; of several run files each its own world (a batch of other
    runs, as a sweep steps them; dealt in turn to `worlds` worlds when given); with lattice (or
    n_grains given) the lattice of n_grains (default 10000) grains. skin: the Verlet lists' skin (d)
    instead of the bed's, at most the bed's (its binning cells are sized for that one); the lists
    are rebuilt with it before the timing, and checked at its interval: fewer list entries a grain
    against more checks and rebuilds (the forces are the same, their sums in another order)."""
    paths = [from_run] if isinstance(from_run, (str, Path)) else list(from_run or [REFERENCE_STATE])
    worlds = worlds if worlds is not None else len(paths) if from_run is not None else 1
    if worlds < 1:
        raise ValueError(f"--worlds: {worlds} must be at least 1")
    if view and view_repeats < 1:
        raise ValueError(f"--view-repeats: {view_repeats} must be at least 1")
    lattice = lattice or n_grains is not None
    if lattice and from_run is not None:
        raise ValueError("--from-run times a run's state, --lattice and --grains the lattice: give one of them")
    options = dict(slot_threads=slot_threads, block_dim=block_dim, multi_step=multi_step, min_blocks=min_blocks,
                   grain_order=grain_order, fiber_launch=fiber_launch)
    if lattice:
        sim, cfg, dt = _lattice_sim(n_grains or 10000, fiber_length, worlds, device, options)
        bed = "lattice"
    else:
        sim, cfg, dt, bed = _run_file_bed([paths[w % len(paths)] for w in range(worlds)], device, options)
    if skin is not None:
        largest = max(p.skin for p in sim.m.physics)
        if not 0.0 < skin <= largest:
            raise ValueError(f"--skin: {skin:g} must be > 0 and at most the bed's {largest:g} d (its cells' size)")
        sim.set_physics(skin=skin)
        rebuild_lists(sim)  # now: lists of the old skin would be stale for the new one
    box, height, depth = cfg.bed.length, cfg.bed.height, cfg.fiber.depth
    if steps is None:
        steps = 20000 if sim.device.startswith("cuda") else 2000
    seconds = timed_steps(sim, steps)
    sim.check()
    rebuild = rebuild_lists(sim)
    if view:
        block = sim.chunk  # as `Drag` steps with a viewer: a frame can follow every chunk
        # every timing starts from the same state: the dragged bed's rebuilds and contacts change
        # over the steps, which a later timing would count as the viewer's cost; alternated pairs,
        # since a machine's speed wanders too (shared CPUs, clocks)
        start = sim.state()
        info = dict(L_x=box, L_y=height, h=depth, n_grains=sim.m.n_grains, n_nodes=sim.m.n_nodes)
        plain, viewed, frames = [], [], []
        for _ in range(view_repeats):
            sim.load_state(start)
            plain.append(timed_blocks(sim, steps, block)[0])
            sim.load_state(start)
            seconds_view, n_frames = viewed_blocks(sim, steps, block, cfg, view_client, info)
            viewed.append(seconds_view)
            frames.append(n_frames)
    out = {
        "device": sim.device,
        "device_name": wp.get_device(sim.device).name,
        "n_grains": int(sim.m.n_grains),
        "n_nodes": int(sim.m.n_nodes),
        "n_worlds": worlds,
        "steps": int(steps),
        "seconds": seconds,
        "steps_per_s": steps / seconds,
        "grain_steps_per_s": steps * int(sim.m.grain_counts.sum()) / seconds,
        "us_per_step": 1e6 * seconds / steps,
        "rebuild_ms": 1e3 * rebuild,
        "dt": dt,
        "skin": float(sim.m.physics[0].skin),
        "list_entries_per_grain": float(sim.d.nbr_count.numpy().sum() / sim.m.grain_counts.sum()),
        "bed": bed,
        "slot_threads": sim.m.slot_threads,
        "block_dim": sim.m.block_dim,
        "min_blocks": sim.m.min_blocks,
        "grain_order": sim.m.grain_order,
        "fiber_launch": sim.m.fiber_launch,
        "items_per_thread": sim.m.items_per_thread,
        "steps_per_launch": sim.steps_per_launch,
    }
    if profile:
        out["kernel_us"] = kernel_times(sim)
        if sim.device.startswith("cuda"):  # what the kernels alone leave of a step: list checks and rebuilds
            out["other_us"] = out["us_per_step"] - sum(out["kernel_us"].values())
    if view:
        overheads = [v / p - 1.0 for p, v in zip(plain, viewed)]
        out.update(view_block_steps=block, view_frame_lag=sim.frame_lag, view_client=view_client,
                   steps_per_s_no_view=float(np.median([steps / p for p in plain])),
                   steps_per_s_view=float(np.median([steps / v for v in viewed])),
                   view_overhead=float(np.median(overheads)), view_overheads=overheads,
                   view_frames=min(frames), view_frames_per_s=float(np.median([f / v for f, v in zip(frames, viewed)])))
    return out
