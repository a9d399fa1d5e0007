"""Registers, stack and spills of the CUDA kernels, without a GPU: each Warp module with kernels
(collision, step) is compiled to PTX for sm_90 by NVRTC (`wp.compile_aot_module`) and assembled
by ptxas -v. A kernel that spills (local-memory stores and loads of values that did not fit the
255 registers) pays them in every thread that passes there: the step kernel's 360 bytes of spills
cost it 8% of its time at 10k grains, 18% at 40k (README). With --where, each module's
local-memory stores and loads (spills, and arrays indexed at run time) are listed by the Python
lines they were inlined from, innermost first (needs nvdisasm beside ptxas). With --sizes, the
step kernel's machine code by the function of kernels/ it comes from (the innermost one of
contact.py, fiber.py, integrate.py, step.py it was inlined into): code a few warps run now and then
(the fiber contacts) may wait for the instruction cache.

    python benchmarks/registers.py [--where] [--sizes]

ptxas and nvdisasm come from the CUDA toolkit, or without one from pip:
`pip install nvidia-cuda-nvcc nvidia-cuda-nvdisasm` (PTXAS=path if neither is found). The ptxas
must read the PTX version of Warp's NVRTC (Warp 1.19: CUDA 13.4's; a CUDA 13.0 ptxas does not)."""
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

MODULES = ("warpfiber.kernels.collision", "warpfiber.kernels.step")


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
    import warpfiber.kernels as kernels

    spans = {}  # file -> [(first line, last line, function)]
    for name in STAGES:
        tree = ast.parse(pathlib.Path(kernels.__path__[0], name).read_text())
        spans[name] = [(f.lineno, f.end_lineno, f.name) for f in tree.body if isinstance(f, ast.FunctionDef)]
    counts = collections.Counter()
    for where, _ in sass_lines(cubin):
        owner = "(no line info)"
        for frame in where:
            name, line = frame.rsplit(":", 1)
            hit = [f for a, b, f in spans.get(name, []) if a <= int(line) <= b]
            if hit:
                owner = f"{name}:{hit[0]}"
                break
        counts[owner] += 1
    return counts


def main() -> None:
    where = "--where" in sys.argv
    sizes = "--sizes" in sys.argv
    wp.config.quiet = True
    wp.config.lineinfo = where or sizes
    wp.init()
    ptxas = find_tool("ptxas")
    work = tempfile.mkdtemp(prefix="wf_registers_")
    try:
        for name in MODULES:
            out = os.path.join(work, name)
            module = __import__(name, fromlist=["_"])
            wp.compile_aot_module(module, arch=90, module_dir=out, use_ptx=True)
            ptx = glob.glob(os.path.join(out, "*.ptx"))[0]
            clean = ptx + ".clean.ptx"  # Warp's PTX ends in a NUL byte, which ptxas rejects
            pathlib.Path(clean).write_bytes(pathlib.Path(ptx).read_bytes().replace(b"\0", b""))
            cubin = ptx + ".cubin"
            done = subprocess.run([ptxas, "-arch=sm_90", "-v", *(["-lineinfo"] if where or sizes else []), clean, "-o",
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
            if sizes and name.endswith(".step"):
                counts = code_sizes(cubin)
                print(f"    machine code: {sum(counts.values())} instructions, {16 * sum(counts.values()) / 1024:.1f} KB")
                for owner, n in counts.most_common():
                    print(f"    {n:6d} instructions {16 * n / 1024:6.1f} KB  {owner}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
