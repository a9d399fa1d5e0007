#!/usr/bin/env bash
# One device call of the study session (run from the repo root with Warp on PYTHONPATH):
#   bash benchmarks/gpu_study.sh OUT SECONDS [SWEEP]   (SWEEP: configs/sweeps/NAME.toml, default the main study)
# Everything ends within SECONDS: 1. the CPU/CUDA agreement tests (CPU side from
# .whl/cpu_reference.npz; once per machine), 2. the main study's sweep until 60 s before the end
# (SIGTERM: its runs keep their checkpoints; the next call resumes them), 3. the report of what is
# finished, the sweep's CSV and a compact copy of every run's series and of the reference run.
# Here, before: `bash ../shared/device-kit/stage.sh`, `rm -f .whl/warpfiber-*.whl && pip wheel
# --no-deps . -w .whl && python tests/test_gpu.py .whl/cpu_reference.npz` (the kit has no CPU
# compiler); then device call 1 `bash .kit1/recv1.sh` (carry .kit1), call 2 `bash .kit2/recv2.sh &&
# export PYTHONPATH=/root/kit/site && [BENCH=1] bash benchmarks/gpu_study.sh $OUT 540 [SWEEP]`
# (carry .kit2 and .whl); later calls on the warm machine: the same without recv2 (the runs are
# kept in /root/runs and resumed).
set -u
OUT=$1; END=$(( $(date +%s) + ${2:-540} )); SWEEP=${3:-configs/sweeps/fig2_fig4_eta_length.toml}
NAME=$(basename "$SWEEP" .toml); RUNS=runs/$(python3 -c "import tomllib,sys; print(tomllib.load(open(sys.argv[1],'rb'))['sweep']['out_dir'].split('/')[-1])" "$SWEEP")
export PYTHONUNBUFFERED=1 WARPFIBER_CACHE=/root/runs/beds
mkdir -p "$OUT" /root/runs/beds
# the package (built here with `pip wheel --no-deps . -w .whl`) on top of the kit's warp; the runs
# stay in /root/runs of the warm machine between calls
rm -rf /tmp/wf
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/wf .whl/warpfiber-*.whl || exit 1
export PYTHONPATH=/tmp/wf:${PYTHONPATH:-}
python() { python3 -P "$@"; }  # -P: never import the source tree (its warpfiber/ lacks the kernels mapping)
cp "$SWEEP" /root/runs/
cp -r tests /root/runs/ 2>/dev/null
cd /root/runs
{ nvidia-smi --query-gpu=name,driver_version --format=csv; python -c "import warp; print('warp', warp.__version__)"; } > "$OUT/env.txt" 2>&1
if [ ! -f .gpu_tests_done ] && [ -z "${SKIP_TESTS:-}" ]; then
  WARPFIBER_CPU_REFERENCE=$OLDPWD/.whl/cpu_reference.npz timeout 240 python -m pytest -q -x -p no:cacheprovider tests/test_gpu.py > "$OUT/gpu_tests.txt" 2>&1 && touch .gpu_tests_done
fi
RESERVE=$(( ${BENCH:+150} + 60 ))  # seconds kept for the report, the copies and the bench
timeout -s TERM $(( END - RESERVE - $(date +%s) )) python3 -P -m warpfiber.cli sweep "$NAME.toml" > "$OUT/sweep.log" 2>&1
echo "sweep exit $?" >> "$OUT/sweep.log"
python -m warpfiber.cli report "$RUNS" --out runs/report > "$OUT/report.log" 2>&1
cp "$RUNS/sweep.csv" "$OUT/" 2>/dev/null
tar czf "$OUT/report.tgz" runs/report 2>/dev/null
python - "$OUT" "$RUNS" <<'PY'
import sys, glob, json, h5py, numpy as np
out = {}
for p in sorted(glob.glob(sys.argv[2] + "/*.h5")):
    try:
        with h5py.File(p, "r", swmr=True) as f:
            d = {k: f[k][()] for k in ("series/displacement", "series/drag", "series/lift")}
            nodes = f["fiber/nodes"]
            d["nodes_every_50"] = nodes[::50]
            d["segment_force_last"] = f["fiber/segment_force"][-100:] if nodes.shape[0] else nodes[:0]
            d["status"] = np.array(int(f["status"][()]))
            d["summary"] = np.array(json.dumps({k: float(v) for k, v in f["summary"].attrs.items()}))
            d["attrs"] = np.array(json.dumps({k: (v if isinstance(v, str) else float(v)) for k, v in f.attrs.items()
                                              if k not in ("config",)}, default=str))
            d["config"] = np.array(f.attrs["config"])
        name = p.split("/")[-1][:-3]
        for k, v in d.items():
            out[f"{name}/{k}"] = v
    except Exception as e:
        print("skip", p, e)
np.savez_compressed(sys.argv[1] + "/study_series.npz", **out)
PY
python - "$OUT" "$RUNS" <<'PY'
# a compact copy of the reference run (L_f = 20.5, eta = 0.1): everything but the bed snapshots
# (only the last kept), gzip'd: the real state that `warpfiber bench` times by default
import sys, h5py
import os
src = next(p for p in (sys.argv[2] + "/length=20.5,eta=0.1.h5", sys.argv[2] + "/eta=0.1.h5", sys.argv[2] + "/seed=0.h5")
           if os.path.exists(p))
with h5py.File(src, "r", swmr=True) as f, h5py.File(sys.argv[1] + "/reference_state.h5", "w", libver="latest") as g:
    g.attrs.update(dict(f.attrs))
    def copy(name, obj):
        if isinstance(obj, h5py.Group):
            g.require_group(name).attrs.update(dict(obj.attrs))
            return
        data = obj[-1:] if name in ("bed/positions", "bed/snapshot_time") else obj[()]
        kw = dict(compression="gzip", shuffle=True) if getattr(data, "size", 1) > 256 else {}
        g.create_dataset(name, data=data, **kw).attrs.update(dict(obj.attrs))
    f.visititems(copy)
PY
if [ -n "${BENCH:-}" ]; then  # the engine's speed: 1 / 4 / 16 / 64 worlds of the reference run's state, then of the lattice
  for bed in "--from-run $OUT/reference_state.h5" ""; do
    for n in 1 4 16 64; do
      [ $(( END - $(date +%s) )) -gt 25 ] || break
      timeout $(( END - 10 - $(date +%s) )) python3 -P -m warpfiber.cli bench --device cuda --json $bed --worlds $n \
        --steps $(( 20000 / (n < 16 ? 1 : n / 8) )) 2>>"$OUT/bench.err" | tail -1 >> "$OUT/bench.jsonl"
    done
  done
fi
ls -la "$OUT"
