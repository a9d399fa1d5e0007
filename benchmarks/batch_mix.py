"""What sub-stepped chains cost a batch, and whether it matters where they sit in it: WORLDS copies
of the shipped reference state (`bench.REFERENCE_STATE`) stepped together, none sub-stepped, then
STIFF of them with their chain sub-stepped N times (`time.fiber_substeps`, set in their Params)
as the batch's first worlds, then as its last, alternated REPEATS times. A world's last block
advances its nodes, N sub-steps in a row after every block of the world has arrived; the blocks
of a launch start roughly in world order, so a first world's chain may run beside the others'
grains, a last world's only after them.

    PYTHONPATH=/tmp/wf python3 -P benchmarks/batch_mix.py [WORLDS [STIFF [N [STEPS [REPEATS [DEVICE]]]]]]

(defaults 16 6 8 2000 2 cuda). One JSON line per timing: placement, µs a step, µs a world-step."""
import json
import sys

from warpfiber.bench import REFERENCE_STATE, _run_file_bed, timed_steps


def main(worlds=16, stiff=6, n=8, steps=2000, repeats=2, device="cuda") -> None:
    sim, _, _, _ = _run_file_bed([REFERENCE_STATE] * worlds, device, {})
    start = sim.state()
    plain = sim.m.params.numpy()
    placements = {"none": [], "first": list(range(stiff)), "last": list(range(worlds - stiff, worlds))}
    for rep in range(repeats):
        for where, idx in placements.items():
            p = plain.copy()
            p["fiber_substeps"][idx] = n
            sim.m.params.assign(p)
            sim.load_state(start)
            seconds = timed_steps(sim, steps)
            sim.check()
            print(json.dumps({"placement": where, "worlds": worlds, "substepped": len(idx), "substeps": n,
                              "block_dim": sim.m.block_dim, "repeat": rep, "us_per_step": 1e6 * seconds / steps,
                              "us_per_world_step": 1e6 * seconds / steps / worlds}), flush=True)


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:6]), *sys.argv[6:7])
