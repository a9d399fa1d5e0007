"""One result per config on every machine: the CPU result does not depend on which vector units
numpy uses (its SIMD sums and vectorised functions differ in the last bits between CPUs)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

from test_experiment import TINY

# the vector-unit code paths numpy would pick on this CPU above its baseline (AVX2/FMA3 on an
# x86-64-v3 machine, AVX-512 on newer ones): switched off in the second run
FEATURES = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]

RUN = """
import json, sys, h5py, numpy as np
from warpfiber.config import bed_cache_path, load_config
from warpfiber.experiment import run
cfg = load_config(None, json.loads(sys.argv[1]))
run(cfg, out=sys.argv[2], progress=False)
bed = np.load(bed_cache_path(cfg.bed_key()))
with h5py.File(sys.argv[2], "r") as f:
    out = {k: f[k][()].tobytes().hex() for k in ("series/drag", "series/lift", "fiber/nodes", "bed/positions")}
    out["dt"] = float(f.attrs["dt"]).hex()
    out["summary"] = {k: float(v).hex() for k, v in f["summary"].attrs.items()}
out["bed"] = {k: bed[k].tobytes().hex() for k in ("x", "r", "phi")}
print(json.dumps(out))
"""


def run_in_subprocess(tmp_path, name, env_extra):
    env = dict(os.environ, WARPFIBER_CACHE=str(tmp_path / f"beds-{name}"), **env_extra)
    done = subprocess.run([sys.executable, "-c", RUN, json.dumps(TINY), str(tmp_path / f"{name}.h5")], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.skipif(not FEATURES, reason="numpy uses no vector-unit code above its baseline on this CPU: "
                                         "nothing to switch off")
def test_same_result_without_numpys_vector_code(tmp_path):
    """The tiny run from a fresh bed cache, once as numpy chooses and once with every vector-unit
    code path above numpy's baseline switched off: bitwise the same bed, dt, series and summary."""
    normal = run_in_subprocess(tmp_path, "normal", {})
    plain = run_in_subprocess(tmp_path, "plain", {"NPY_DISABLE_CPU_FEATURES": " ".join(FEATURES)})
    assert normal["bed"] == plain["bed"] and normal["dt"] == plain["dt"]
    for k in ("series/drag", "series/lift", "fiber/nodes", "bed/positions", "summary"):
        assert normal[k] == plain[k], k
    assert np.isfinite(float.fromhex(normal["summary"]["drag_mean"]))
