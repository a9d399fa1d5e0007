"""Where one world's step spends its time on CUDA: the step kernel with clock stamps at the points
where its parts meet (the fiber block's wait for the grains, its contacts' post, when its own read
of the post sees it, its end; each grain at the fiber when its pairs are done, when its wait's
first read of the flag has returned, when it reads the post (and after how many reads), when it
has seen the fiber's forces (after the acquire read) and when it has advanced; each block's
arrival; the wall's post that ends the step), written by the threads that pass there,
both the GPU's global timer (ns, one clock for every SM) and the SM's cycle counter (for spans
within one thread). The same arithmetic as the shipped kernels (on the CPU the stamps are nothing
and the result is bitwise theirs, `tests/test_gpu.py`). On the bench's bed (the shipped reference
state, or the latest checkpoint of RUN.h5, only read), after WARM steps, LAUNCHES launches of one
list-check interval each:
    PYTHONPATH=/tmp/wf python3 -P benchmarks/step_timeline.py [cuda] [WARM] [LAUNCHES] [RUN.h5|-] [VARIANT,...]
(VARIANT: the kernel with the parts of that `contact_variants.py` variant switched off, e.g.
no_passive; default base, none.) Prints one JSON line a variant: each span's mean and median over the launches' steps (µs, from the post of
the step before), so the chain that sets a step's time can be read off: the fiber block's resume,
its post, the post visible to its own read, its end; the grains at the fiber done with their pairs,
their first read of the flag returned (and, within a grain, how long after its pairs), their read
of the post, through their wait, advanced; the last block's arrival; the wall
posted (the step's period). The fiber block's thread 0 waits for its own post to be read back
before it goes on (a stamp of when the post is visible at the GPU's scope), which may delay its
passive forces by that much."""
import importlib.util
import json
import pathlib
import sys
import tempfile

import numpy as np
import warp as wp

from warpfiber import bench, forward

_here = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("contact_variants", _here / "contact_variants.py")
variants = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(variants)

# the stamps' slots of a step: the fiber block's, the wall's post, then one per CUDA block (its
# arrival), then GRAIN_SLOTS per grain (pairs done, the fiber's post read (the global timer and
# the number of reads), the fiber's forces seen, advanced, the wait's first read of the flag
# returned (the global timer and the value read))
FIBER_WAITS, FIBER_RESUMES, FIBER_POSTS, FIBER_VISIBLE, FIBER_ENDS, WALL_POSTS, BLOCK0 = range(7)
GRAIN_SLOTS = 5

STAMP = """
#if defined(__CUDA_ARCH__)
if (who == 0) {
    unsigned long long t;
    asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t) :: "memory");
    *wp::address(stamps, step, slot, 0) = (wp::int64)t;
    *wp::address(stamps, step, slot, 1) = (wp::int64)clock64();
}
#endif
return 0;
"""

STAMP_FUNC = f'''STAMP = {STAMP!r}


@wp.func_native(STAMP)
def stamp(stamps: wp.array3d(dtype=wp.int64), step: int, slot: int, who: int) -> int:
    """stamps[step, slot] = (global timer ns, SM cycles) where who == 0; nothing on the CPU."""
    ...


'''


def _await_read_source() -> str:
    """common.AWAIT_STEP (the shipped wait, as compiled) with its relaxed reads of the flag counted,
    stamps[step, first] = (global timer ns, the value read) once its first read of the flag has
    returned (the timer read behind a test of that value, so not before the read returns), and,
    once it has read the target, stamps[step, at] = (global timer ns, reads) before its acquire
    read."""
    from warpfiber.kernels.common import AWAIT_STEP

    read = 'ld.relaxed.gpu.global.u32 %0, [%1];" : "=r"(done) : "l"(flag) : "memory");'
    acquire = "    // an acquire read of the post"
    stamp = ("    unsigned long long t;\n"
             '    asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t) :: "memory");\n'
             "    *wp::address(stamps, step, at, 0) = (wp::int64)t;\n"
             "    *wp::address(stamps, step, at, 1) = (wp::int64)reads;\n")
    returned = (" reads++;\n    if (reads == 1) {\n"
                "        unsigned long long t1 = 0;\n"
                '        asm volatile("{ .reg .pred p; setp.ne.s32 p, %1, -2147483648; @p mov.u64 %0, %%globaltimer; }"'
                ' : "+l"(t1) : "r"(done) : "memory");\n'
                "        *wp::address(stamps, step, first, 0) = (wp::int64)t1;\n"
                "        *wp::address(stamps, step, first, 1) = (wp::int64)done;\n"
                "    }\n")
    src = AWAIT_STEP
    for old, new, n in (("    int done;\n", "    int done;\n    long long reads = 0;\n", 1),
                        (read, read + returned, 0), (acquire, stamp + acquire, 1)):
        if (src.count(old) != n) if n else (src.count(old) == 0):
            raise ValueError(f"common.AWAIT_STEP changed: {old.strip()!r} not found {'once' if n else 'at all'}")
        src = src.replace(old, new)
    return src


AWAIT_READ_FUNC = f'''AWAIT_READ = {_await_read_source()!r}


@wp.func_native(AWAIT_READ)
def await_read(barrier: wp.array2d(dtype=wp.int32), overflow: wp.array(dtype=wp.int32), w: int, slot: int,
               target: int, block: int, stamps: wp.array3d(dtype=wp.int64), step: int, at: int, first: int) -> int:
    """await_step, stamping stamps[step, first] = (global timer, value) when its first read of the flag
    has returned and stamps[step, at] = (global timer, reads) where it reads the target."""
    ...


'''


def after(line: str, text: str):
    """A part (`contact_variants.edit`) that adds text after line."""
    return line, line, line + text


def before(line: str, text: str):
    """A part that adds text before line."""
    return line, line, text + line


def timeline_source(grain0: int, variant: str = "base") -> str:
    """contact.py and step.py as one module with the stamps (grain i's slots from grain0 on), with
    the parts of one of `contact_variants.VARIANTS` switched off (variant; "base": none)."""
    await_grains = ("                            await_grains(params[w], barrier, overflow, w, s, (n_blocks - fiber_groups) * "
                    "slot_threads)\n")
    parts = [
        before("@wp.func\ndef fiber_step(", STAMP_FUNC + AWAIT_READ_FUNC),
        after("        overflow: wp.array(dtype=wp.int32),\n", "        stamps: wp.array3d(dtype=wp.int64),\n"),
        before("                        if s > 0 and n_fiber_grains > 0:\n" + await_grains,
               f"                        stamp(stamps, s, {FIBER_WAITS}, t)\n"),
        after(await_grains, f"                        stamp(stamps, s, {FIBER_RESUMES}, t)\n"),
        ("w, wp.vec2i(t, fiber_threads))\n", "w, wp.vec2i(t, fiber_threads))\n",
         f"w, wp.vec2i(t, fiber_threads), stamps)\n                    stamp(stamps, s, {FIBER_ENDS}, t)\n"),
        before('):\n    """Step s of the launch', "    stamps: wp.array3d(dtype=wp.int64),\n"),
        after("        post_step(barrier, w, FIBER_DONE, s + 1)\n",
              f"    stamp(stamps, s, {FIBER_POSTS}, lane[0])\n"
              "    if n_fiber_grains > 0:  # thread 0 reads its post back\n"
              "        if lane[0] == 0:\n"
              "            await_step(barrier, overflow, w, FIBER_DONE, s + 1, 0)\n"
              f"        stamp(stamps, s, {FIBER_VISIBLE}, lane[0])\n"),
        before('):\n    """Thread g\'s part of the contact force', "    stamps: wp.array3d(dtype=wp.int64),\n"),
        ("            await_step(barrier, overflow, w, FIBER_DONE, step + 1, 0)\n",
         "            await_step(barrier, overflow, w, FIBER_DONE, step + 1, 0)\n",
         f"            stamp(stamps, step, {grain0} + {GRAIN_SLOTS} * i, 0)\n"
         f"            await_read(barrier, overflow, w, FIBER_DONE, step + 1, 0, stamps, step, {grain0} + {GRAIN_SLOTS} * i + 1,\n"
         f"                       {grain0} + {GRAIN_SLOTS} * i + 4)\n"
         f"            stamp(stamps, step, {grain0} + {GRAIN_SLOTS} * i + 2, 0)\n"),
        ("floor_acc, overflow, barrier, s, w, i, gr, g)", "gr, g)", "gr, g, stamps)"),
        after("                                  rebuild, overflow, w, i)\n",
              f"                    if gr.n_seg > 0:\n                        stamp(stamps, s, {grain0} + {GRAIN_SLOTS} * i + 3, 0)\n"),
        after("            last = last_to_arrive(barrier, w, (n_blocks - fiber_groups) * slot_threads, s, steps)\n",
              f"            stamp(stamps, s, {BLOCK0} + ((w * n_blocks + block) * slot_threads + g) // block_thread()[1],\n"
              "                  block_thread()[0])\n"),
        after("                        post_step(barrier, w, GRAINS_DONE, (s + 1) % steps)\n",
              f"                stamp(stamps, s, {WALL_POSTS}, block_thread()[0])\n"),
    ]
    try:
        return variants.edit(variants.edit(variants.engine_source(), variants.VARIANTS[variant]), parts)
    except AssertionError as e:
        raise ValueError(f"no timeline of {variant}: it edits a line the timeline stamps ({e})") from None


def timeline_module(grain0: int, variant: str = "base"):
    """`timeline_source` imported as warpfiber.kernels.step_v_timeline_GRAIN0_VARIANT from a file of
    its own in a temporary folder (the package's relative imports hold: its __package__ is
    warpfiber.kernels)."""
    name = f"step_v_timeline_{grain0}_{variant}"
    path = pathlib.Path(tempfile.mkdtemp()) / f"{name}.py"
    path.write_text(timeline_source(grain0, variant))
    spec = importlib.util.spec_from_file_location(f"warpfiber.kernels.{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def cuda_blocks(m) -> int:
    """CUDA blocks of one world's step launch (the fiber's first)."""
    return -(-m.n_blocks * m.slot_threads // m.block_dim) if m.device.startswith("cuda") else m.n_blocks


def stamped_pipeline(sim, variant: str = "base"):
    """(pipeline, stamps): sim's step launches with the timeline kernel, stamps[step, slot, 2]
    (zeroed before each launch by the caller); the collider's launches as shipped."""
    m = sim.m
    if m.nworld != 1 or m.fiber_launch != "shared":
        raise ValueError("the timeline is of one world, its fiber in the grains' launch")
    grain0 = BLOCK0 + cuda_blocks(m)
    module = timeline_module(grain0, variant)
    stamps = wp.zeros((sim.steps_per_launch, grain0 + GRAIN_SLOTS * m.n_grains, 2), dtype=wp.int64, device=m.device)
    launch = wp.launch

    def with_stamps(kernel, dim, inputs, **kwargs):
        if kernel.module is module.step.module:
            inputs = [*inputs, stamps]
        return launch(kernel, dim=dim, inputs=inputs, **kwargs)

    shipped, forward.step, forward.wp.launch = forward.step, module, with_stamps
    try:
        pipe = forward.Pipeline(m, sim.d)
    finally:
        forward.step, forward.wp.launch = shipped, launch
    return pipe, stamps


def stamped_steps(sim, launches: int, variant: str = "base") -> list:
    """The stamps of `launches` launches of one list-check interval each, sim stepped on with the
    timeline kernel (the collider where due, as `Simulation.step`), from the next list check on
    (so that each interval is one launch, its stamps not overwritten by another's). Of the
    grains' slots only those of the grains that stamped (the grains at the fiber) are kept: the
    whole array is ~30 MB a launch of the reference bed."""
    sim.step(sim._to_check(sim.step_count) % sim.steps_per_launch)
    pipe, stamps = stamped_pipeline(sim, variant)
    grain0 = stamps.shape[1] - GRAIN_SLOTS * sim.m.n_grains
    shipped, sim.pipeline = sim.pipeline, pipe
    out = []
    try:
        with wp.ScopedDevice(sim.device):
            for _ in range(launches):
                stamps.zero_()
                sim._advance(sim.step_count, sim.steps_per_launch)
                sim.step_count += sim.steps_per_launch
                st = stamps.numpy()
                grains = st[:, grain0:].reshape(len(st), -1, GRAIN_SLOTS, 2)
                stamped = grains[..., 0, 0].any(axis=0)
                out.append(np.concatenate([st[:, :grain0], grains[:, stamped].reshape(len(st), -1, 2)], axis=1))
    finally:
        sim.pipeline = shipped
    return out


def breakdown(launches: list, n_blocks: int) -> dict:
    """Each span's mean and median (µs) over the steps s >= 1 of the launches' stamps, from the
    wall's post of step s - 1 (`stamped_pipeline`'s layout; n_blocks: the CUDA blocks of a launch,
    the fiber's first): the fiber block's resume, post, the post read back by it, and end, the
    grains at the fiber (the last of them) done with their pairs, their wait's first read of the
    flag returned (and the grains' mean time from pairs done to it), reading the post, through
    their wait and advanced, the blocks' last arrival, the wall's post (the step); within the fiber
    block's thread 0, its contacts and its passive forces and nodes (cycles, at the clock rate the
    launches' spans give), and the grains' mean wait and mean number of reads of the post."""
    grain0 = BLOCK0 + n_blocks
    spans = {}

    def add(name, value):
        spans.setdefault(name, []).append(value)

    rates = []
    for st in launches:
        t, c = st[..., 0].astype(np.int64), st[..., 1].astype(np.int64)
        if t[-1, FIBER_ENDS] > t[0, FIBER_WAITS]:
            rates.append((c[-1, FIBER_ENDS] - c[0, FIBER_WAITS]) / (t[-1, FIBER_ENDS] - t[0, FIBER_WAITS]))
    if not rates:
        raise ValueError("no stamps (the timeline's stamps are written on CUDA only)")
    ghz = float(np.median(rates))  # cycles per ns
    times = []
    for st in launches:
        t, c = st[..., 0].astype(np.int64), st[..., 1].astype(np.int64)
        times.append(np.unique(t[t > 0]))
        for s in range(1, t.shape[0]):
            d = (t[s] - t[s - 1, WALL_POSTS]) * 1e-3  # every slot's stamp, µs from the step before's end
            add("fiber_resumed", d[FIBER_RESUMES])
            add("fiber_posted", d[FIBER_POSTS])
            add("fiber_ended", d[FIBER_ENDS])
            add("fiber_contacts", (c[s, FIBER_POSTS] - c[s, FIBER_RESUMES]) / ghz * 1e-3)
            posted = FIBER_POSTS
            if t[s, FIBER_VISIBLE] > 0:  # some grain at the fiber: the post read back
                add("fiber_post_visible", d[FIBER_VISIBLE])
                posted = FIBER_VISIBLE
            add("fiber_passive_nodes", (c[s, FIBER_ENDS] - c[s, posted]) / ghz * 1e-3)
            at_fiber = t[s, grain0::GRAIN_SLOTS] > 0  # the grains that stamped their step
            if at_fiber.any():
                g = d[grain0:].reshape(-1, GRAIN_SLOTS)[at_fiber]
                add("fiber_grains_pairs_done", g[:, 0].max())
                add("fiber_grains_post_read", g[:, 1].max())
                add("fiber_grains_forces_seen", g[:, 2].max())
                add("fiber_grains_advanced", g[:, 3].max())
                add("fiber_grains_flag_read", g[:, 4].max())  # the wait's first read of the flag returned
                # within a grain: pairs done -> that read returned -> the post read (global timer, ns)
                tg = t[s, grain0:].reshape(-1, GRAIN_SLOTS)[at_fiber]
                add("fiber_grains_first_read", float(np.mean(tg[:, 4] - tg[:, 0])) * 1e-3)
                gc = c[s, grain0:].reshape(-1, GRAIN_SLOTS)[at_fiber]
                add("fiber_grains_wait", float(np.mean(gc[:, 2] - gc[:, 0])) / ghz * 1e-3)
                add("fiber_grains_reads", float(np.mean(gc[:, 1])))  # the wait's reads of the post
            blocks = d[BLOCK0 + 1:grain0][t[s, BLOCK0 + 1:grain0] > 0]
            add("blocks_last_arrived", blocks.max())
            add("blocks_median_arrived", np.median(blocks))
            add("wall_posted", d[WALL_POSTS])
    tick = min(float(np.diff(u).min()) for u in times if u.size > 1)  # the global timer's step, at most
    return {"clock_ghz": ghz, "timer_step_ns": tick, "steps": len(spans["wall_posted"]),
            **{k: {"mean": float(np.mean(v)), "median": float(np.median(v))} for k, v in spans.items()}}


def run(device: str, warm: int, launches: int, run_file=None, variant: str = "base") -> dict:
    from warpfiber.experiment import checkpoint_simulation

    sim = checkpoint_simulation(run_file or bench.REFERENCE_STATE, device)[1]
    sim.step(warm - warm % sim.check_every)
    out = breakdown(stamped_steps(sim, launches, variant), cuda_blocks(sim.m))
    return {"device": wp.get_device(device).name, "steps_per_launch": sim.steps_per_launch, **out}


if __name__ == "__main__":
    DEVICE = sys.argv[1] if len(sys.argv) > 1 else "cuda"
    WARM = int(sys.argv[2]) if len(sys.argv) > 2 else 2000
    LAUNCHES = int(sys.argv[3]) if len(sys.argv) > 3 else 40
    RUN = sys.argv[4] if len(sys.argv) > 4 and sys.argv[4] != "-" else None
    for VARIANT in (sys.argv[5] if len(sys.argv) > 5 else "base").split(","):
        print(json.dumps({"part_off": VARIANT, **run(DEVICE, WARM, LAUNCHES, RUN, VARIANT)}), flush=True)
