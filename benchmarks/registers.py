"""Registers, stack and spills of the CUDA kernels, without a GPU: each Warp module with kernels
(collision, step) is compiled to PTX for sm_90 by NVRTC (`wp.compile_aot_module`) and assembled
by ptxas -v. A kernel that spills (local-memory stores and loads of values that did not fit the
255 registers) pays them in every thread that passes there: the step kernel's 360 bytes of spills
cost it 8% of its time at 10k grains, 18% at 40k (README). With --where, each module's
local-memory stores and loads (spills, and arrays indexed at run time) are listed by the Python
lines they were inlined from, innermost first (needs nvdisasm beside ptxas). With --sizes, the
step kernel's machine code by the function of kernels/ it comes from (the innermost one of
contact.py, fiber.py, integrate.py, step.py it was inlined into): code a few warps run now and then
(the fiber contacts) may wait for the instruction cache. With --profile NCU.csv (the SASS page of an
ncu profile of the step kernel: `ncu --import R.ncu-rep --page source --csv --print-source sass`,
which `benchmarks/gpu_session.sh OUT fromrun RUN` writes as ncu_source.csv; or gzipped, as in
benchmarks/profiles/), the profile's warp
stall samples and executed instructions by that same function, instruction for instruction: the
kernel compiled here must be the profiled one (the same kernels, the same Warp and ptxas version
as the GPU's NVRTC); the opcodes of both are compared and a mismatch stops it.

    python benchmarks/registers.py [--where] [--sizes] [--profile NCU.csv [--steps-per-launch N]]

ptxas and nvdisasm come from the CUDA toolkit, or without one from pip:
`pip install nvidia-cuda-nvcc nvidia-cuda-nvdisasm` (PTXAS=path if neither is found). The ptxas
must read the PTX version of Warp's NVRTC (Warp 1.19: CUDA 13.4's; a CUDA 13.0 ptxas does not)."""
import argparse
import ast
import collections
import glob
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile

import warp as wp

BOUNDS = (3, 4)  # a batch's step kernel compiled for that many resident blocks of 128 an SM


def modules():
    """(name, module) of the Warp modules with kernels: collision, step, and the batches' step
    kernels with a register bound (`kernels.step.step_kernel`), also as the two launches of
    fiber_launch "own", the fiber's and the grains'."""
    from warpfiber.kernels import collision, step

    return [("collision", collision), ("step", step),
            *((f"step_bounded_128_{k}", step.step_kernel(128, k).module) for k in BOUNDS),
            ("step_fiber", step.step_kernel(grains=False).module),  # a batch's two launches (Model.fiber_launch)
            *((f"step_grains_128_{k}", step.step_kernel(128, k, fiber=False).module) for k in BOUNDS)]


def find_tool(name: str) -> str:
    """The path of a CUDA tool: $PTXAS's folder, PATH, or the nvidia-cuda-nvcc pip package."""
    for folder in [os.path.dirname(os.environ.get("PTXAS", "")), *os.environ.get("PATH", "").split(os.pathsep)]:
        if folder and os.access(os.path.join(folder, name), os.X_OK):
            return os.path.join(folder, name)
    import nvidia  # the pip packages' namespace

    for root in nvidia.__path__:
        hits = glob.glob(os.path.join(root, "*", "bin", name))
        if hits:
            return hits[0]
    sys.exit(f"{name} not found: install the CUDA toolkit or `pip install nvidia-cuda-nvcc`, or set PTXAS")


def sass_lines(cubin: str):
    """(innermost-to-outermost "file.py:line"s, text) of each instruction of the cubin, from
    nvdisasm's inline line info."""
    sass = subprocess.run([find_tool("nvdisasm"), "-gi", "-c", cubin], capture_output=True, text=True,
                          check=True).stdout
    block, where, fresh = [], (), False
    for line in sass.splitlines():
        if "//##" in line:
            block = block if fresh else []
            fresh = True
            block += [f"{pathlib.Path(f).name}:{n}" for f, n in re.findall(r'"([^"]+\.py)", line (\d+)', line)]
            continue
        if fresh:
            where, fresh = tuple(dict.fromkeys(block)), False
        if re.match(r"\s+/\*[0-9a-f]{4,}\*/", line):
            yield where, line


def spill_lines(cubin: str) -> collections.Counter:
    """(STL|LDL, innermost-to-outermost .py lines) -> count."""
    counts = collections.Counter()
    for where, line in sass_lines(cubin):
        op = re.search(r"\b(STL|LDL)\b", line)
        if op:
            counts[(op.group(1), where)] += 1
    return counts


STAGES = ("contact.py", "fiber.py", "integrate.py", "step.py")


def code_sizes(cubin: str) -> collections.Counter:
    """Instructions by the innermost function of the stage modules (STAGES) they were inlined into."""
    spans = stage_spans()
    return collections.Counter(innermost_owner(where, spans) for where, _ in sass_lines(cubin))


def innermost_owner(where, spans) -> str:
    """The innermost function of the stage modules among an instruction's inlined-from lines."""
    for frame in where:
        name, line = frame.rsplit(":", 1)
        hit = [f for a, b, f in spans.get(name, []) if a <= int(line) <= b]
        if hit:
            return f"{name}:{hit[0]}"
    return "(no line info)"


def stage_spans() -> dict:
    """file -> [(first line, last line, function)] of the stage modules' top-level functions."""
    import warpfiber.kernels as kernels

    spans = {}
    for name in STAGES:
        tree = ast.parse(pathlib.Path(kernels.__path__[0], name).read_text())
        spans[name] = [(f.lineno, f.end_lineno, f.name) for f in tree.body if isinstance(f, ast.FunctionDef)]
    return spans


def opcode(text: str) -> str:
    """The opcode of a SASS instruction's text, without its predicate and modifiers ("DFMA")."""
    words = re.sub(r"/\*.*?\*/", " ", text).replace("{", " ").split()
    words = [w for w in words if not w.startswith("@")]
    return words[0].split(".")[0].rstrip(";") if words else ""


STALLS = ("barrier", "long_sb", "wait", "selected", "short_sb", "branch_resolving", "lg", "math", "membar", "mio",
          "not_selected", "no_inst", "dispatch", "drain", "imc", "misc", "sleep", "tex")


def profile_by_function(cubin: str, csv_path: str, steps_per_launch: int):
    """Rows (function, instructions in its code, warp instructions executed a step, thread
    instructions a step, stall samples, {stall reason: samples}) of the ncu SASS page at csv_path,
    matched instruction by instruction to the cubin's line info, heaviest first."""
    import csv
    import gzip

    with (gzip.open if csv_path.endswith(".gz") else open)(csv_path, "rt", newline="") as f:
        rows = list(csv.reader(f))
    start = next(k for k, r in enumerate(rows) if r and r[0] == "Address")
    head, body = rows[start], [r for r in rows[start + 1:] if len(r) == len(rows[start])]
    col = {name: head.index(name) for name in head}
    mine = list(sass_lines(cubin))
    if len(mine) != len(body):
        sys.exit(f"{csv_path}: {len(body)} instructions, the kernel compiled here {len(mine)}: not the same kernel "
                 "(check out the profiled version's kernels/ first)")
    same = sum(opcode(text) == opcode(r[col["Source"]]) for (_, text), r in zip(mine, body))
    if same < 0.99 * len(body):
        sys.exit(f"{csv_path}: only {same} of {len(body)} opcodes match the kernel compiled here")
    spans = stage_spans()
    acc = {}
    for (where, _), r in zip(mine, body):
        a = acc.setdefault(innermost_owner(where, spans), [0, 0, 0, 0, collections.Counter()])
        a[0] += 1
        a[1] += int(r[col["Instructions Executed"]])
        a[2] += int(r[col["Thread Instructions Executed"]])
        a[3] += int(r[col["Warp Stall Sampling (All Samples)"]])
        for reason in STALLS:
            if f"stall_{reason}" in col:
                a[4][reason] += int(r[col[f"stall_{reason}"]])
    out = [(name, a[0], a[1] / steps_per_launch, a[2] / steps_per_launch, a[3], a[4]) for name, a in acc.items()]
    return sorted(out, key=lambda row: -row[4])


def print_profile(rows) -> None:
    """The rows of `profile_by_function`, one line each."""
    total = sum(r[4] for r in rows) or 1
    print(f"    {'samples':>14s} {'instr.':>6s} {'warp-instr./step':>16s} {'threads/warp':>12s}  "
          "function: top stall reasons")
    for name, n, warp, thread, samples, why in rows:
        reasons = ", ".join(f"{k} {v / max(samples, 1):.0%}" for k, v in why.most_common(3) if v)
        print(f"    {samples:7d} {samples / total:6.1%} {n:6d} {warp:16.0f} {thread / warp if warp else 0:12.1f}  "
              f"{name}: {reasons}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--where", action="store_true", help="local-memory stores and loads by Python line")
    parser.add_argument("--sizes", action="store_true", help="the step kernel's machine code by function")
    parser.add_argument("--profile", metavar="NCU.csv", help="an ncu SASS page of the step kernel, by function")
    parser.add_argument("--steps-per-launch", type=int, default=1, metavar="N",
                        help="steps in the profiled launch (bench's steps_per_launch), for the per-step counts")
    args = parser.parse_args()
    where, sizes, profile, per_launch = args.where, args.sizes, args.profile, args.steps_per_launch
    wp.config.quiet = True
    wp.config.lineinfo = where or sizes or bool(profile)
    wp.init()
    ptxas = find_tool("ptxas")
    work = tempfile.mkdtemp(prefix="wf_registers_")
    try:
        for name, module in modules():
            out = os.path.join(work, name)
            wp.compile_aot_module(module, arch=90, module_dir=out, use_ptx=True)
            ptx = glob.glob(os.path.join(out, "*.ptx"))[0]
            clean = ptx + ".clean.ptx"  # Warp's PTX ends in a NUL byte, which ptxas rejects
            pathlib.Path(clean).write_bytes(pathlib.Path(ptx).read_bytes().replace(b"\0", b""))
            cubin = ptx + ".cubin"
            done = subprocess.run([ptxas, "-arch=sm_90", "-v", *(["-lineinfo"] if wp.config.lineinfo else []), clean, "-o",
                                   cubin], capture_output=True, text=True)
            if done.returncode != 0:  # e.g. "Unsupported .version 9.4": a ptxas older than Warp's NVRTC
                sys.exit(f"{ptxas} failed: {done.stderr.strip().splitlines()[0]}\n(a newer ptxas: `pip install "
                         "nvidia-cuda-nvcc` and its bin/ first on PATH, or PTXAS=path)")
            log = done.stderr
            for kernel, body in re.findall(r"Function properties for (\w+)\n(.*?)(?=ptxas info\s+: Compile|\Z)", log,
                                           re.S):
                regs = re.search(r"Used (\d+) registers", body)
                frame = re.search(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads", body)
                label = re.sub(r"_[0-9a-f]{8}_cuda_kernel_forward$", "", kernel)
                print(f"{label:26s} {regs.group(1):>4s} registers, stack {frame.group(1)} B, "
                      f"spill stores {frame.group(2)} B, spill loads {frame.group(3)} B")
            if where:
                for (op, lines), n in sorted(spill_lines(cubin).items(), key=lambda kv: kv[0][1]):
                    print(f"    {op} x{n}: {' <- '.join(lines)}")
            if sizes and name == "step":
                counts = code_sizes(cubin)
                print(f"    machine code: {sum(counts.values())} instructions, {16 * sum(counts.values()) / 1024:.1f} KB")
                for owner, n in counts.most_common():
                    print(f"    {n:6d} instructions {16 * n / 1024:6.1f} KB  {owner}")
            if profile and name == "step":
                print(f"    {profile} by function (per step: {per_launch} steps a launch):")
                print_profile(profile_by_function(cubin, profile, per_launch))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
