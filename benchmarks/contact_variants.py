"""Which part of the step launch sets its time: each variant is a copy of kernels/contact.py and
kernels/step.py in one module with one part switched off (the fiber contacts or only their law, the fiber's
passive forces, the walls, the grain pairs, or all of them; the grains' update, the fiber block's
nodes, the grains' wait for the fiber block's forces, or the arrival count that finds the block
that advances the wall (then with one launch a step); or every item, leaving the launch and its
barriers alone), imported as its own Warp module; on the
bench's bed (the shipped reference run's state, `bench.REFERENCE_STATE`, or the latest checkpoint
of a run file, RUN.h5, only read), stepped a little with the shipped kernels, each variant's
launch is timed alone by `bench.kernel_times` (on CUDA a graph of 200 launches, as `bench
--profile`), also at other block sizes ("base:64") and thread counts, and a batch's kernel at
another register bound ("base:128:4": blocks of 128, compiled for 4 an SM). It writes the variants into
the installed package, so run it on an installed copy, not the source tree:
    PYTHONPATH=/tmp/wf python3 -P benchmarks/contact_variants.py [cuda|cpu] [STEPS] [RUN.h5|-] [NAME,... [WORLDS]]
(NAME,...: only those variants, e.g. base,no_fiber_wait; `-`: the bench's bed; WORLDS: that many
copies of it in one batch).
(`bash benchmarks/gpu_session.sh OUT variants [RUN.h5]`). Prints one JSON line per variant."""
import importlib
import json
import pathlib
import re
import sys

import warp as wp

import warpfiber.kernels.contact as contact
import warpfiber.kernels.step as base
from warpfiber import bench, forward
from warpfiber.simulation import Simulation

def part(line, old="if g == ", new="if g == -100 + 0 * "):
    """A part of the step: the line that starts it, and the text in it that switches it off."""
    return line, old, new


ARRIVAL = "last = last_to_arrive(barrier, w, (n_blocks - fiber_groups) * slot_threads, s, steps)"
# the fiber contacts: the fiber block's (candidates' test, contact law), and the grains' wait for them
FIBER = [part("    fiber_grain_contacts(prm, grain_rm,", "    fiber_grain_contacts(",
              "    if n_fiber_grains < 0:\n        fiber_grain_contacts("),
         part("if gr.n_seg > 0:\n            await_step(", "gr.n_seg > 0", "gr.n_seg < 0")]
# the fiber block's contact law (its candidates still tested; the grains then read no fiber force)
FIBER_LAW = part("if g == fiber_lanes - 1:\n            grain_fib[w, i] = fiber_contacts(", "g == fiber_lanes - 1",
                 "g == -100 + 0 * fiber_lanes")
# the fiber's own forces
PASSIVE = part("while t < n_nodes - 1 + n_self:", "t < n_nodes - 1 + n_self", "t < 0 * (n_nodes - 1 + n_self)")
WALLS = part("if g == 0:\n        f0 += wall_contacts(")
PAIRS = part("nbr_count[w, i], nbr_hist, wall_hist,", "nbr_count[w, i]", "0 * nbr_count[w, i]")
ADVANCE = part("if g == slot_threads - 1:\n                    advance_grain(")  # the grains' sum and update
NODES = part("node_f_ext, drive_v, n_nodes, node_x,", "n_nodes", "0 * n_nodes")  # the fiber block's node update
# the grains' wait for the fiber block's forces (timing only: without it they may read the forces
# of the step before)
FIBER_WAIT = part("await_step(barrier, overflow, w, FIBER_DONE, step + 1, 0)", "step + 1", "0 * step")
# the arrival count too (block barriers, fences, atomic): only with one launch a step, whose end is
# then the only barrier (a launch of several steps needs the count between them)
BARRIER = part(ARRIVAL, ARRIVAL, "last = 0 * n_blocks")
ITEMS = part("for i in range(first, ", "range(first", "range(n_grains + 0 * first")
FIBER_BLOCK = part("if t < fiber_threads:", "t < fiber_threads", "t < 0 * fiber_threads")  # the fiber block's work
# the kernel compiled for 2 or 4 resident blocks of 256 threads an SM instead of 1: ptxas then caps
# it at 128 or 64 registers a thread, spilling the rest (benchmarks/registers.py says how much);
# more warps an SM to hide the latency, where a batch has more blocks than the SMs hold at once
BOUND = "launch_bounds=MAX_BLOCK_DIM)"
BLOCKS2 = part(BOUND, "MAX_BLOCK_DIM)", "(MAX_BLOCK_DIM, 2))")
BLOCKS4 = part(BOUND, "MAX_BLOCK_DIM)", "(MAX_BLOCK_DIM, 4))")
VARIANTS = {
    "base": [],
    "no_fiber": FIBER,
    "no_fiber_law": [FIBER_LAW],
    "no_passive": [PASSIVE],
    "no_wall": [WALLS],
    "no_pairs": [PAIRS],
    "pairs_only": [*FIBER, PASSIVE, WALLS],
    "fiber_only": [PASSIVE, WALLS, PAIRS],
    "empty": [*FIBER, PASSIVE, WALLS, PAIRS],
    "no_advance": [ADVANCE],
    "no_nodes": [NODES],
    "no_fiber_wait": [FIBER_WAIT],
    "no_barrier": [BARRIER],
    "bare": [*FIBER, PASSIVE, WALLS, PAIRS, ADVANCE, BARRIER],  # threads that load their grain and nothing else
    "bare_barrier": [*FIBER, PASSIVE, WALLS, PAIRS, ADVANCE],  # and the last block's nodes and wall
    "null": [ITEMS, BARRIER, FIBER_BLOCK],  # threads that do nothing: the launch alone
    "no_fiber_block": [FIBER_BLOCK, FIBER[1]],  # the fiber block idle and no grain waiting for it
    "blocks2": [BLOCKS2],
    "blocks4": [BLOCKS4],
}


def engine_source() -> str:
    """kernels/contact.py and kernels/step.py as the text of one module (the step kernel and the
    contact functions it calls), for a variant to edit."""
    step_text, n = re.subn(r"(?m)^from \.contact import .*\n", "", pathlib.Path(base.__file__).read_text())
    assert n == 1, "step.py no longer imports from contact.py in one line"
    return pathlib.Path(contact.__file__).read_text() + step_text


def edit(text: str, parts) -> str:
    """text with each part's line found once and `old` in it replaced by `new`."""
    for line, old, new in parts:
        assert text.count(line) == 1 and old in line, f"contact.py or step.py changed: {line!r} not found once"
        text = text.replace(line, line.replace(old, new))
    return text


def variant_sources() -> dict:
    """NAME -> the source of that variant's module (contact.py and step.py with its parts off)."""
    src = engine_source()
    return {name: edit(src, parts) for name, parts in VARIANTS.items()}


def write_variants() -> None:
    """step_v_NAME.py beside the installed step.py, one per variant."""
    for name, text in variant_sources().items():
        (pathlib.Path(base.__file__).parent / f"step_v_{name}.py").write_text(text)


def time_variants(sim, labels) -> None:
    """Time each variant ("NAME", "NAME:BLOCK_DIM" or "NAME:BLOCK_DIM:MIN_BLOCKS") on the state of
    sim, each from the same one: `bench.kernel_times` steps it thousands of times without a list
    check, and a variant without some force would leave the next one a different bed (grains in
    the fiber, more candidates), so every device array of sim is put back before each."""
    saved = {k: wp.clone(a) for k, a in vars(sim.d).items() if isinstance(a, wp.array)}
    parity = sim.d.parity
    with wp.ScopedDevice(sim.device):
        for label in labels:
            for k, a in saved.items():
                wp.copy(getattr(sim.d, k), a)
            sim.d.parity = parity
            name, _, shape = label.partition(":")
            block_dim, _, min_blocks = shape.partition(":")
            forward.step = importlib.import_module(f"warpfiber.kernels.step_v_{name}")
            shipped = sim.m.block_dim, sim.m.multi_step, sim.m.min_blocks
            sim.m.block_dim = int(block_dim) if block_dim else shipped[0]
            sim.m.multi_step = shipped[1] and BARRIER not in VARIANTS[name]
            sim.m.min_blocks = int(min_blocks) if min_blocks else shipped[2]
            shipped_pipeline, sim.pipeline = sim.pipeline, forward.Pipeline(sim.m, sim.d)
            forward.step = base
            times = bench.kernel_times(sim)
            print(json.dumps({"variant": label, "worlds": sim.m.nworld, "slot_threads": sim.m.slot_threads,
                              "multi_step": sim.m.multi_step, "min_blocks": sim.m.min_blocks,
                              "step_us": next(iter(times.values()))}), flush=True)
            sim.m.block_dim, sim.m.multi_step, sim.m.min_blocks = shipped
            sim.pipeline = shipped_pipeline


def run(device, steps, slot_threads, labels, worlds=1) -> None:
    """Time each variant on the bench's bed (`worlds` copies in one batch) after `steps` dragged steps."""
    made = []
    init = Simulation.__init__

    def keep(self, *args, **kwargs):
        init(self, *args, **kwargs)
        made.append(self)

    Simulation.__init__ = keep
    try:
        bench.bench(device=device, steps=steps, slot_threads=slot_threads, worlds=worlds)
    finally:
        Simulation.__init__ = init
    time_variants(made[-1], labels)


if __name__ == "__main__":
    DEVICE = sys.argv[1] if len(sys.argv) > 1 else "cuda"
    STEPS = int(sys.argv[2]) if len(sys.argv) > 2 else 4000
    RUN = sys.argv[3] if len(sys.argv) > 3 and sys.argv[3] != "-" else None
    # argv[4]: the variants to time, comma-separated (default all); "-" for argv[3]: the bench's bed
    LABELS = sys.argv[4].split(",") if len(sys.argv) > 4 else list(VARIANTS)
    WORLDS = int(sys.argv[5]) if len(sys.argv) > 5 else 1  # argv[5]: the bench's bed in a batch of that many
    write_variants()
    if RUN is None:
        run(DEVICE, STEPS, None, LABELS + (["base:64"] if DEVICE == "cuda" and len(sys.argv) <= 4 else []), WORLDS)
        if len(sys.argv) <= 4:
            run(DEVICE, STEPS, 4, ["base"])
    else:
        from warpfiber.experiment import checkpoint_simulation

        sim = checkpoint_simulation(RUN, DEVICE)[1]
        sim.step(STEPS)
        time_variants(sim, LABELS)
