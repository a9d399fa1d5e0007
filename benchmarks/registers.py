"""Registers, stack and spills of the CUDA kernels, without a GPU: each Warp module with kernels
(collision, step) is compiled to PTX for sm_90 by NVRTC (`wp.compile_aot_module`) and assembled
by ptxas -v. A kernel that spills (local-memory stores and loads of values that did not fit the
255 registers) pays them in every thread that passes there: the step kernel's 360 bytes of spills
cost it 8% of its time at 10k grains, 18% at 40k (README). With --where, each module's
local-memory stores and loads (spills, and arrays indexed at run time) are listed by the Python
lines they were inlined from, innermost first (needs nvdisasm beside ptxas).

    python benchmarks/registers.py [--where]

ptxas and nvdisasm come from the CUDA toolkit, or without one from pip:
`pip install nvidia-cuda-nvcc nvidia-cuda-nvdisasm` (PTXAS=path if neither is found)."""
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


def spill_lines(cubin: str) -> collections.Counter:
    """(STL|LDL, innermost-to-outermost .py lines) -> count, from nvdisasm's inline line info."""
    sass = subprocess.run([find_tool("nvdisasm"), "-gi", "-c", cubin], capture_output=True, text=True,
                          check=True).stdout
    counts, block, where, fresh = collections.Counter(), [], (), False
    for line in sass.splitlines():
        if "//##" in line:
            block = block if fresh else []
            fresh = True
            block += [f"{pathlib.Path(f).name}:{n}" for f, n in re.findall(r'"([^"]+\.py)", line (\d+)', line)]
            continue
        if fresh:
            where, fresh = tuple(dict.fromkeys(block)), False
        op = re.search(r"\b(STL|LDL)\b", line)
        if op:
            counts[(op.group(1), where)] += 1
    return counts


def main() -> None:
    where = "--where" in sys.argv
    wp.config.quiet = True
    wp.config.lineinfo = where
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
            log = subprocess.run([ptxas, "-arch=sm_90", "-v", *(["-lineinfo"] if where else []), clean, "-o", cubin],
                                 capture_output=True, text=True, check=True).stderr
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
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
