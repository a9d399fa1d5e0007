"""Parameter sweeps: many runs from one sweep file (``warpfiber sweep SWEEP.toml``).

A sweep file names a base config, fixed overrides, a grid and explicit cases::

    [sweep]
    name = "fig4-lambda-chi"
    base = "reference.toml"        # relative to the sweep file; optional (default: paper reference)
    out_dir = "runs/fig4"          # relative to the current directory (default: runs/<name>)
    workers = 1                    # local worker processes (spawned, one fresh process per run)
    devices = ["cuda:0", "cuda:1"] # cycled over the workers; optional (default: each run's run.device)
    batch = "auto"                 # runs stepped together as the worlds of one simulation, one
                                   # batch per worker: "auto" (up to 64 on CUDA, 8 on the CPU, of
                                   # runs with the same bed size and time steps, no more than would
                                   # fill half the device's free memory) or an integer
    scheduler = ""                 # "" = local; "dask://HOST:PORT" = a dask.distributed scheduler

    [set]                          # overrides for every run
    "drag.distance" = 60

    [grid]                         # cartesian product of the listed values
    "fiber.eta" = [1e-3, 1e-2, 1e-1, 1, 10]
    "fiber.length" = [7.5, 20.5, 30.5]

    [[case]]                       # explicit cases, appended after the grid
    "fiber.kind" = "disk"
    "fiber.disk_diameter" = [2, 4, 8]   # a list inside a case expands that case (product)

Keys are ``"section.key"`` (quoted) or nested tables (``[set.drag]``). A case's keys override
``[set]``. ``run.name`` and ``run.out`` are set by the sweep: each run is named from its varied
values (``eta=0.001,length=7.5``) and writes ``<out_dir>/<name>.h5``. Every run's Config is
built and validated by :func:`load_sweep`, before anything runs.

:func:`run_sweep` skips runs whose file is finished, resumes unfinished ones before it starts
new ones (a fresh run if the resume fails), records a failing run and goes on, prints a
progress line per run with the time elapsed and an ETA (:func:`sweep_eta`, each task weighted by its planned steps,
:func:`task_steps`; local workers: also each task's own progress lines, "[k/n] ..." for the
k-th of n tasks), and writes ``<out_dir>/sweep.csv``. A file that exists with a different
config is never touched (the run fails with a message). Each local worker process gets its
own Warp kernel cache (``WARP_CACHE_PATH`` = ``~/.cache/warpfiber/warp-worker-<k>``). Runs that
share a prepared bed that is not cached yet wait until the first of them has prepared it, so
each bed is prepared once. With dask, the out paths (made absolute) and the bed cache
(``$WARPFIBER_CACHE``) must be on a file system that the dask workers share.
"""
from __future__ import annotations

import csv
import fnmatch
import heapq
import importlib
import itertools
import math
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from .config import Config, ConfigError, bed_cache_path, load_config, tomllib
from .runfile import STATUS_FINISHED, FileBusy, open_run, read_checkpoint, read_status
from .progress import clear_stop

__all__ = ["SweepError", "Sweep", "load_sweep", "run_sweep", "write_csv", "exit_code",
           "CSV_SUMMARY_KEYS"]

CSV_SUMMARY_KEYS = ("drag_mean", "drag_sem", "lift_mean", "lift_sem", "lambda", "Rg", "chi",
                    "Cd", "Cl")
_SWEEP_KEYS = ("name", "base", "out_dir", "workers", "devices", "scheduler", "batch")
BATCH_LIMIT = {"cuda": 64, "cpu": 8}  # worlds of one batch at most with batch = "auto"
WORLD_BYTES_PER_GRAIN = 1024  # a bound on one world's Model and Data per grain (tests/test_batch.py)
MEMORY_SHARE = 0.5  # of the device's free memory that batch = "auto" fills at most
_TABLES = ("sweep", "set", "grid", "case")
_RESERVED = ("run.name", "run.out")
POLL_SECONDS = 2.0   # how often a run held back for its bed checks the bed cache
WORKER_PROGRESS_SECONDS = 30.0  # the least time between two progress lines of a local worker


class SweepError(ConfigError):
    """Invalid sweep file; str() names the file, the part (``[grid]``, ``[[case]] 2``) and the key."""


def _err(path, where: str, key: str, message: str) -> SweepError:
    return SweepError(key, message, label=f"{path}: {where}: {key}" if where else f"{path}: {key}")


@dataclass
class Sweep:
    """A loaded sweep. ``runs``: list of (name, Config, out_path), all validated."""

    path: Path
    name: str
    out_dir: Path
    workers: int = 1
    devices: list[str] | None = None
    scheduler: str = ""
    varied: list[str] = field(default_factory=list)   # "section.key" of every varied key
    batch: int | str = "auto"  # runs stepped together as the worlds of one batch
    runs: list[tuple[str, Config, Path]] = field(default_factory=list)


# ----------------------------------------------------------------------------- loading
def _flat(table: Any, where: str, path) -> dict[str, Any]:
    """``{"fiber": {"eta": 1}}`` or ``{"fiber.eta": 1}`` -> ``{"fiber.eta": 1}``."""
    if not isinstance(table, dict):
        raise _err(path, "", where, "must be a table")
    out = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": vv for kk, vv in _flat(v, where, path).items()})
        else:
            out[k] = v
    return out


def _expand(point: dict[str, Any], where: str, path) -> list[dict[str, Any]]:
    """Cartesian product over the list-valued keys of ``point`` (scalars kept)."""
    for k, v in point.items():
        if isinstance(v, list) and not v:
            raise _err(path, where, k, "empty list of values")
    keys = list(point)
    values = [v if isinstance(v, list) else [v] for v in point.values()]
    return [dict(zip(keys, combo)) for combo in itertools.product(*values)]


def _apply(cfg: Config, overrides: dict[str, Any], where: str, path) -> Config:
    try:
        return cfg.replace(**overrides)
    except ConfigError as e:
        raise _err(path, where, e.key, e.message) from None


def _value_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "._=,+-" else "_" for c in text)


def load_sweep(path) -> Sweep:
    """Read and validate a sweep file; builds every run's Config (errors name file, case, key)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SweepError(str(path), f"cannot read sweep file: {e}") from None
    for k in data:
        if k not in _TABLES:
            raise _err(path, "", k, "unknown table; allowed: [sweep], [set], [grid], [[case]]")
    meta = data.get("sweep", {})
    if not isinstance(meta, dict):
        raise _err(path, "", "sweep", "must be a table [sweep]")
    for k in meta:
        if k not in _SWEEP_KEYS:
            raise _err(path, "", f"sweep.{k}", "unknown key; allowed: " + ", ".join(_SWEEP_KEYS))

    def get(key, default, ok, allowed):
        v = meta.get(key, default)
        if not ok(v):
            raise _err(path, "", f"sweep.{key}", f"must be {allowed}, got {v!r}")
        return v

    name = get("name", path.stem, lambda v: isinstance(v, str) and v, "a non-empty string")
    base = get("base", "", lambda v: isinstance(v, str), "a path (string)")
    out_dir = get("out_dir", f"runs/{name}", lambda v: isinstance(v, str) and v, "a path (string)")
    workers = get("workers", 1, lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                  "an integer >= 1")
    devices = get("devices", None, lambda v: v is None or (isinstance(v, list) and v and all(
        isinstance(d, str) for d in v)), 'a non-empty list of device strings ("cuda:0", ...)')
    scheduler = get("scheduler", "", lambda v: isinstance(v, str) and (
        v == "" or (v.startswith("dask://") and len(v) > 7)), '"" or "dask://HOST:PORT"')
    batch = get("batch", "auto", lambda v: v == "auto" or (isinstance(v, int) and not isinstance(v, bool) and v >= 1),
                '"auto" or an integer >= 1 (runs stepped together as the worlds of one batch)')
    for d in devices or []:
        try:
            Config().replace(**{"run.device": d})
        except ConfigError as e:
            raise _err(path, "", "sweep.devices", e.message) from None

    try:
        cfg0 = load_config(path.parent / base if base else None)
    except ConfigError as e:
        raise SweepError(e.key, e.message, label=f"{path}: base {base}: {e.label}") from None
    fixed = _flat(data.get("set", {}), "set", path)
    grid = _flat(data.get("grid", {}), "grid", path)
    for k, v in grid.items():
        if not isinstance(v, list):
            raise _err(path, "[grid]", k, f"must be a list of values, got {v!r}")
    cases = data.get("case", [])
    if not isinstance(cases, list):
        raise _err(path, "", "case", "must be an array of tables [[case]]")
    points: list[tuple[str, dict]] = []
    if grid:
        points += [("[grid]", p) for p in _expand(grid, "[grid]", path)]
    for i, case in enumerate(cases, 1):
        where = f"[[case]] {i}"
        points += [(where, p) for p in _expand(_flat(case, where, path), where, path)]
    for where, p in [("[set]", fixed)] + points:
        for k in p:
            if k in _RESERVED:
                raise _err(path, where, k, "is set by the sweep (from out_dir and the varied "
                           "values); remove it")
    cfg0 = _apply(cfg0, fixed, "[set]", path)
    if not points:
        points = [("[set]", {})]

    varied = list(dict.fromkeys(k for _, p in points for k in p))
    shorts = [k.rpartition(".")[2] for k in varied]
    label = {k: (s if shorts.count(s) == 1 else k) for k, s in zip(varied, shorts)}
    sweep = Sweep(path=path, name=name, out_dir=Path(out_dir), workers=workers, devices=devices,
                  scheduler=scheduler, varied=varied, batch=batch)
    used: set[str] = set()
    for where, p in points:
        run_name = _safe(",".join(f"{label[k]}={_value_text(v)}" for k, v in p.items())) \
            or (name if len(points) == 1 else "base")
        unique, n = run_name, 1
        while unique in used:
            n += 1
            unique = f"{run_name}-{n}"
        used.add(unique)
        out = sweep.out_dir / f"{unique}.h5"
        desc = where + (" (" + ", ".join(f"{k}={_value_text(v)}" for k, v in p.items()) + ")"
                        if p else "")
        cfg = _apply(cfg0, {**p, "run.name": unique, "run.out": str(out)}, desc, path)
        sweep.runs.append((unique, cfg, out))
    return sweep


def select_runs(sweep: Sweep, patterns: list[str]) -> Sweep:
    """The sweep with only the runs whose names match one of the shell-style patterns (fnmatch:
    "*length=7.5*", "eta=1,*"), in the file's order: a study run in parts with the same file, its
    out_dir and run names unchanged (the part run later skips the files of the earlier one).
    SweepError for a pattern that matches no run."""
    for p in patterns:
        if not any(fnmatch.fnmatchcase(name, p) for name, _, _ in sweep.runs):
            raise SweepError("--only", f"{p!r} matches none of its {len(sweep.runs)} runs (`warpfiber sweep "
                                       f"--dry-run` lists them)", label=f"{sweep.path}: --only")
    runs = [r for r in sweep.runs if any(fnmatch.fnmatchcase(r[0], p) for p in patterns)]
    return replace(sweep, runs=runs)


# ----------------------------------------------------------------------------- one run
def _cache_root() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "warpfiber"


def _flat_cfg(cfg: Config) -> dict[str, Any]:
    return {f"{s}.{k}": v for s, d in cfg.to_dict().items() for k, v in d.items()}


def _stored_mismatch(path: Path, cfg: Config) -> list[str]:
    """Keys where the config stored in ``path`` differs from ``cfg`` (`Config.differences`)."""
    try:
        with open_run(path) as f:
            stored = f.config()
    except Exception:
        return []
    return stored.differences(cfg)


def _plan(cfg: Config, out: Path) -> tuple[str, str]:
    """("new" | "resume" | "skip" | "conflict", message) for one run's output file."""
    if not out.exists():
        return "new", ""
    diff = _stored_mismatch(out, cfg)
    if diff:
        return "conflict", (f"{out} exists with a different config ({', '.join(diff)}); delete "
                            f"it or use another out_dir")
    try:
        status, _ = read_status(out)
    except Exception:
        return "resume", ""
    return ("skip", "") if status == STATUS_FINISHED else ("resume", "")


def _read_summary(out: Path, attempts: int = 3, wait: float = 1.0) -> tuple[dict, str]:
    """(the /summary attrs of a finished file, computed if absent; "") or ({}, why) if it cannot
    be read after `attempts` tries `wait` s apart (a file another process still closes reads
    on a later try)."""
    for attempt in range(attempts):
        try:
            with open_run(out) as f:
                s = f.summary
            if "drag_mean" not in s:
                from .analysis import analyze_file
                s = analyze_file(out, write=False)
            return dict(s), ""
        except Exception as e:
            why = f"its summary could not be read ({_error_text(e)})"
            if attempt + 1 < attempts:
                time.sleep(wait)
    return {}, why


def _runner_spec(runner) -> str | None:
    """A runner as "module:function" text (what a spawned process can import)."""
    if runner is None or isinstance(runner, str):
        return runner
    mod, qual = getattr(runner, "__module__", None), getattr(runner, "__qualname__", "")
    if not mod or "<" in qual:
        raise ValueError(f"runner {runner!r} must be a module-level function")
    return f"{mod}:{qual}"


def _load_runner(spec: str | None) -> Callable[..., dict]:
    if spec is None:
        from .experiment import run
        return run
    mod, _, attr = spec.partition(":")
    obj = importlib.import_module(mod)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def _error_text(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def _execute(task: dict) -> dict:
    """Run (or resume) one run; never raises for an ordinary exception. Returns the result dict."""
    if task.get("dask") and "warp" not in sys.modules:
        os.environ.setdefault("WARP_CACHE_PATH", str(_cache_root() / f"warp-dask-{os.getpid()}"))
    t0 = time.time()
    res = _result(task, task["device"], "failed")
    cfg, out, dev, prog = task["cfg"], task["out"], task["device"], task["progress"]
    try:
        run = _load_runner(task["runner"])
        if dev:
            cfg = cfg.replace(**{"run.device": dev})
        summary, status = None, "finished"
        if task["plan"] == "resume":
            try:
                summary, status = run(cfg, resume=out, device=dev, progress=prog), "resumed"
            except FileBusy:
                raise  # another process is still running it: never start it again over its file
            except Exception as e:
                res["note"] = f"resume failed ({_error_text(e)}); ran from the start"
                print(f"warpfiber sweep: {task['name']}: {res['note']}", file=sys.stderr)
        if summary is None:
            summary = run(cfg, out=out, device=dev, progress=prog)
        res.update(status=status, summary=dict(summary or {}))
    except Exception as e:
        traceback.print_exc()
        res["error"] = _error_text(e)
    res["seconds"] = time.time() - t0
    return res


def _execute_batch(task: dict) -> list[dict]:
    """Run (or resume) the runs of a batch task as the worlds of one simulation
    (`experiment.run_batch`); if the batch as a whole cannot start, each run on its own."""
    from .experiment import run_batch

    members = task["members"]
    dev = task["device"]
    if len(members) == 1:
        return [_execute({**members[0], "device": dev, "progress": task["progress"]})]
    t0 = time.time()
    cfgs = [m["cfg"].replace(**{"run.device": dev}) if dev else m["cfg"] for m in members]
    outs = [m["out"] for m in members]
    try:
        if task["plan"] == "resume":
            results = run_batch(resume=outs, device=dev, progress=task["progress"])
        else:
            results = run_batch(cfgs, outs, device=dev, progress=task["progress"])
    except FileBusy:
        raise
    except Exception as e:
        traceback.print_exc()
        print(f"warpfiber sweep: batch of {len(members)} failed to run together ({_error_text(e)}); "
              "running its runs one by one", file=sys.stderr)
        return [_execute({**m, "device": dev, "progress": task["progress"]}) for m in members]
    seconds, note = time.time() - t0, f"in a batch of {len(members)}"
    done = "resumed" if task["plan"] == "resume" else "finished"
    return [_result(m, dev, done, summary=dict(r), note=note, seconds=seconds) if isinstance(r, dict) else
            _result(m, dev, "failed", error=_error_text(r), note=note, seconds=seconds)
            for m, r in zip(members, results)]


def _result(run: dict, device: str | None, status: str, summary: dict | None = None, error: str = "",
            note: str = "", seconds: float = 0.0) -> dict:
    """The result of one run of a task (name, out, status, summary, error, note, device, seconds)."""
    return {"name": run["name"], "out": run["out"], "status": status, "summary": summary or {}, "error": error,
            "note": note, "device": device or "", "seconds": seconds}


def _execute_task(task: dict) -> list[dict]:
    """A task's results: one run's, or a batch's."""
    return _execute_batch(task) if "members" in task else [_execute(task)]


def _batches(tasks: list[dict], batch, devices) -> list[dict]:
    """The sweep's tasks packed into batch tasks: runs of the same plan (new or resume), bed size
    and time steps (`RunPlan.batch_key`), at most `batch` of them ("auto": `auto_batch_size`)
    each. A group larger than that is dealt out over as few batches as hold it, of
    sizes differing by at most one, in turn (run k to batch k mod n): a batch steps until its
    slowest run is done, and each batch then holds runs from the whole grid, not one corner.
    Within a batch the runs with the most chain sub-steps come first (stable otherwise): a
    world's last block sub-steps its chain after the world's grains, and a launch's blocks start
    in world order, so a first world's sub-steps run beside the later worlds' grains, a last
    world's after everything (6 of 16 worlds sub-stepped 8 times: +0.4 % a step first, +16 %
    last, H200: docs/performance.md)."""
    from .plan import plan_run

    groups: dict[tuple, list[dict]] = {}
    device: dict[tuple, str] = {}  # the device a group's size is planned for: its first run's
    substeps: dict[int, int] = {}
    for t in tasks:
        dev = (devices[0] if devices else t["cfg"].run.device) or "auto"
        if dev == "auto":
            dev = "cuda" if _cuda_available() else "cpu"
        plan = plan_run(t["cfg"])
        substeps[id(t)] = plan.fiber_substeps
        key = (t["plan"], "cpu" if dev == "cpu" else "cuda", plan.batch_key())
        groups.setdefault(key, []).append(t)
        device.setdefault(key, dev)
    out = []
    for key, members in groups.items():
        plan = key[0]
        size = auto_batch_size(members[0]["cfg"], device[key]) if batch == "auto" else batch
        n = -(-len(members) // size)
        for k in range(n):
            chunk = sorted(members[k::n], key=lambda t: -substeps[id(t)])
            out.append({"members": chunk, "name": chunk[0]["name"], "out": chunk[0]["out"], "plan": plan,
                        "device": None, "progress": False, "bed": chunk[0]["bed"],
                        "index": chunk[0]["index"]})
    return out


def auto_batch_size(cfg: Config, device: str) -> int:
    """Worlds of `cfg`'s bed size in one batch with batch = "auto" on `device` ("cpu", "cuda",
    "cuda:N"): BATCH_LIMIT of the device kind, and at most as many as fill MEMORY_SHARE of the
    device's free memory at WORLD_BYTES_PER_GRAIN times the bed's `scene.grain_capacity`; at least 1."""
    from .scene import grain_capacity

    world = WORLD_BYTES_PER_GRAIN * grain_capacity(cfg.bed.length, cfg.bed.height)
    kind = "cpu" if device == "cpu" else "cuda"
    return max(1, min(BATCH_LIMIT[kind], int(MEMORY_SHARE * _free_memory(device) // world)))


def _free_memory(device: str) -> int:
    """Free memory of `device` in bytes (the CPU's: the OS's available physical pages)."""
    if device == "cpu":
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    import warp as wp

    return wp.get_device(device).free_memory


def _batch_line(batches: list[dict]) -> str:
    """'N batch(es) of a, b, ... run(s)'."""
    return f"{len(batches)} batch(es) of {', '.join(str(len(t['members'])) for t in batches)} run(s)"


def _cuda_available() -> bool:
    import warp as wp

    return wp.is_cuda_available()


def _child(task: dict, conn) -> None:
    """Entry point of a spawned worker process: one task, results sent back through ``conn``; a
    task's progress label (a str) becomes whole progress lines on stderr that start with it, at
    most one every WORKER_PROGRESS_SECONDS. SIGTERM (the sweep stopping it) stops its runs as it
    stops a lone run: their files closed and marked interrupted."""
    from .progress import Progress, terminate

    signal.signal(signal.SIGTERM, terminate)
    if isinstance(task["progress"], str):
        task["progress"] = Progress(every=WORKER_PROGRESS_SECONDS, prefix=task["progress"], plain=True)
    t0 = time.time()
    try:
        conn.send(_execute_task(task))
    except KeyboardInterrupt:  # its runs closed their files as interrupted: say so, not "died"
        try:
            conn.send(_failure(task, "stopped by a signal (resumable)", time.time() - t0, "interrupted"))
        except OSError:    # the sweep itself is stopping and closed its end
            pass
        sys.exit(1)
    conn.close()


# ----------------------------------------------------------------------------- executors
def _failure(task: dict, error: str, seconds: float = 0.0, status: str = "failed") -> list[dict]:
    """The failed (or interrupted) results of a task's runs (one run's, or each of a batch's)."""
    return [_result(t, task["device"], status, error=error, seconds=seconds) for t in task.get("members", [task])]


def _bed_cached(task: dict) -> bool:
    """Whether the run's prepared bed is in the bed cache."""
    return bed_cache_path(task["bed"]).exists()


def _next_task(queue: list[dict], running: list[dict]) -> int | None:
    """Index of the first queued run that may start: its bed is cached, or no running run
    shares its bed (so parallel workers prepare each bed once)."""
    busy = {t["bed"] for t in running}
    for i, t in enumerate(queue):
        if t["bed"] not in busy or _bed_cached(t):
            return i
    return None


def _run_local(tasks, workers, devices, done, progress: bool = False, may_start=lambda task: True) -> None:
    """Run tasks in up to ``workers`` spawned processes (a fresh one per task); with progress,
    each prints its progress lines with the task's place among all, "[k/n] ". A task for which
    may_start(task) is false is not started, nor any after it."""
    ctx = mp.get_context("spawn")
    for k, task in enumerate(tasks):
        task["progress"] = f"[{k + 1}/{len(tasks)}] " if progress else False
    queue, free, running = list(tasks), list(range(workers)), {}
    try:
        while queue or running:
            while free and (i := _next_task(queue, [r[1] for r in running.values()])) is not None:
                if not may_start(queue[i]):
                    queue.clear()
                    break
                slot, task = free.pop(0), queue.pop(i)
                task["started"] = time.time()
                task["device"] = devices[slot % len(devices)] if devices else None
                cache = _cache_root() / f"warp-worker-{slot}"
                cache.mkdir(parents=True, exist_ok=True)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(task, send), daemon=True,
                                   name=f"warpfiber-sweep-{slot}")
                old = os.environ.get("WARP_CACHE_PATH")
                os.environ["WARP_CACHE_PATH"] = str(cache)   # inherited by the spawned child
                try:
                    proc.start()
                finally:
                    if old is None:
                        os.environ.pop("WARP_CACHE_PATH", None)
                    else:
                        os.environ["WARP_CACHE_PATH"] = old
                send.close()
                running[recv] = (proc, task, slot, time.time())
            if not running:                                  # none started, none left to start
                continue
            held = bool(queue and free)                      # waiting for a bed: poll the cache
            for recv in mp.connection.wait(list(running), timeout=POLL_SECONDS if held else None):
                proc, task, slot, t0 = running.pop(recv)
                try:
                    res = recv.recv()
                except (EOFError, OSError):
                    res = None
                recv.close()
                proc.join()
                free.append(slot)
                done(res or _failure(task, f"worker process died (exit code {proc.exitcode})",
                                     time.time() - t0))
    finally:
        for proc, *_ in running.values():
            proc.terminate()
            proc.join()


def _dask_client(scheduler: str):
    try:
        from dask.distributed import Client
    except ImportError:
        raise SweepError("sweep.scheduler", f"{scheduler!r} needs dask.distributed, which is not "
                         "installed (pip install 'dask[distributed]')") from None
    return Client("tcp://" + scheduler[len("dask://"):])


def _run_dask(tasks, client, devices, done) -> None:
    """Submit tasks to a dask cluster (runs sharing an unprepared bed wait for the first)."""
    from dask.distributed import wait
    for i, task in enumerate(tasks):
        task.update(dask=True, device=devices[i % len(devices)] if devices else None)
    queue, pending = list(tasks), {}
    while queue or pending:
        while (i := _next_task(queue, list(pending.values()))) is not None:
            task = queue.pop(i)
            task["started"] = time.time()
            pending[client.submit(_execute_task, task, pure=False)] = task
        try:
            finished = wait(list(pending), timeout=POLL_SECONDS if queue else None,
                            return_when="FIRST_COMPLETED").done
        except TimeoutError:
            finished = []
        for fut in finished:
            task = pending.pop(fut)
            try:
                res = fut.result()
            except Exception as e:
                res = _failure(task, _error_text(e))
            done(res)


# ----------------------------------------------------------------------------- sweep
def task_steps(task: dict) -> int:
    """A task's planned cost in world-steps (time steps of one world): a run's drag steps left,
    (drag.distance - the displacement of the checkpoint it resumes from) / (drag.velocity x dt),
    dt being time.dt or, for "auto", `plan.time_steps`' (which imports Warp, without initialising
    it); a batch's: the most of its runs' (it steps until its slowest run is done) x its number of
    runs. The preparation is not counted: its length is not planned (it goes on until the bed
    relaxes) and each bed is prepared once."""
    steps = []
    for run in task.get("members", [task]):
        cfg = run["cfg"]
        dt = cfg.time.dt
        if dt == "auto":
            from .plan import time_steps
            dt = time_steps(cfg).dt
        left = cfg.drag.distance - (_dragged(run["out"]) if run.get("plan") == "resume" else 0.0)
        steps.append(max(1, round(left / (cfg.drag.velocity * dt))))
    return len(steps) * max(steps)


def _dragged(out) -> float:
    """The drag displacement (d) at the latest checkpoint of a run file to resume; 0 where it has
    none that reads (the run then starts again)."""
    try:
        return float(read_checkpoint(out)[1].get("displacement", 0.0))
    except Exception:
        return 0.0


def sweep_eta(seconds_done: float, steps_done: float, steps_left: list[float], workers: int,
              running: list[tuple[float, float]] = ()) -> float:
    """Seconds until the tasks left are done (nan while none is done): each task takes
    `seconds_done / steps_done` (seconds of one worker per world-step, over the tasks done) times
    its steps. `running`: (world-steps, seconds since it started) of each task in flight, which
    keeps its worker busy for what is left of it; the tasks not started (`steps_left`
    world-steps each, `task_steps`, in queue order) go to whichever of `workers` workers is free
    first; the ETA is when the last one ends. Equal tasks, none in flight: the mean seconds of a
    task done x ceil(tasks left / workers)."""
    if not steps_left and not running:
        return 0.0
    if steps_done <= 0:
        return math.nan
    rate = seconds_done / steps_done
    busy = [max(0.0, steps - elapsed / rate) for steps, elapsed in running]  # world-steps left
    ends = sorted(busy + [0.0] * max(0, min(workers, len(busy) + len(steps_left)) - len(busy)))
    for s in steps_left:
        heapq.heapreplace(ends, ends[0] + s)
    return rate * max(ends)


def task_seconds(task: dict, done: list[tuple[int, int, float]]) -> float:
    """Seconds a task will take, judged by the tasks done in this sweep (worlds, world-steps
    (`task_steps`), seconds each, their preparation included), erring long: at the seconds per
    world-step of those of at most its number of worlds (a smaller batch costs no less a
    world-step), else at the seconds per step of the larger ones (a smaller batch steps no slower);
    nan while none is done."""
    worlds, steps = len(task.get("members", [task])), task_steps(task)
    small = [(s, t) for n, s, t in done if n <= worlds]
    if small:
        return sum(t for _, t in small) / sum(s for s, _ in small) * steps
    if done:
        return max(t * n / s for n, s, t in done) * steps / worlds
    return math.nan


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    if s < 60:
        return f"{s:.1f}s"
    m, sec = divmod(int(s), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{sec:02d}s"


def _params(sweep: Sweep, cfg: Config) -> dict[str, Any]:
    flat = _flat_cfg(cfg)
    return {k: flat.get(k) for k in sweep.varied}


def write_csv(sweep: Sweep, results: list[dict], path=None) -> Path:
    """Write ``<out_dir>/sweep.csv``: name, varied keys, status, summary values, out, error."""
    path = Path(path) if path else sweep.out_dir / "sweep.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["name", *sweep.varied, "status", *CSV_SUMMARY_KEYS, "out", "error"])
        for r in results:
            s = r["summary"]
            w.writerow([r["name"], *(_value_text(r["params"][k]) for k in sweep.varied),
                        r["status"], *(_missing(s.get(k, "")) for k in CSV_SUMMARY_KEYS), r["out"],
                        r["error"]])
    return path


def _missing(v: Any) -> Any:
    """A summary value for the table and CSV: "n/a" where it is missing (nan)."""
    return "n/a" if isinstance(v, float) and not math.isfinite(v) else v


def _gaps(results: list[dict]) -> list[str]:
    """One line per run whose summary misses values (the steady window too short for them)."""
    out = []
    for r in results:
        if r["status"] == "skipped" and r["error"]:
            out.append(f"warning: {r['name']}: {r['error']}")
            continue
        keys = [k for k in CSV_SUMMARY_KEYS if _missing(r["summary"].get(k)) == "n/a"]
        if keys:
            out.append(f"warning: {r['name']}: {', '.join(keys)} n/a (missing): its steady window is too short "
                       "for them (`warpfiber analyze` says why)")
    return out


def _table(results: list[dict]) -> str:
    width = max([4] + [len(r["name"]) for r in results])
    head = (f"{'name':<{width}}  {'status':<8} {'F_d':>10} {'±':>8} {'F_l':>10} {'±':>8} "
            f"{'lambda':>8} {'chi':>9} {'C_d':>7}")
    lines = [head, "-" * len(head)]

    def num(s, k, w, fmt=".4g"):
        v = _missing(s.get(k))
        return f"{v:>{w}{fmt}}" if isinstance(v, (int, float)) else f"{v or '':>{w}}"

    for r in results:
        s = r["summary"]
        lines.append(f"{r['name']:<{width}}  {r['status']:<8} {num(s, 'drag_mean', 10)} "
                     f"{num(s, 'drag_sem', 8, '.2g')} {num(s, 'lift_mean', 10)} "
                     f"{num(s, 'lift_sem', 8, '.2g')} {num(s, 'lambda', 8)} {num(s, 'chi', 9)} "
                     f"{num(s, 'Cd', 7, '.3g')}".rstrip())
    return "\n".join(lines)


def run_sweep(sweep: Sweep, *, dry_run: bool = False, progress: bool = True,
              runner: Callable[..., dict] | str | None = None, time_limit: float | None = None) -> list[dict]:
    """Run every run of ``sweep``; return one dict per run (in sweep order).

    time_limit (seconds, e.g. a scheduler's wall time less a margin): at that time the runs in
    progress stop (files closed, marked interrupted, resumable; with one local worker each at the
    end of its current output interval, with a checkpoint there, else as at SIGTERM), and before it no
    task (a run or a batch) is started that would end after it, judged by the tasks done
    (`task_seconds`; the first task always starts); the runs not done are "interrupted". With a
    dask scheduler only the stop at the limit applies.

    Each dict: name, out, params (varied key -> value), status ("finished", "resumed",
    "skipped", "failed", "interrupted"; with dry_run "new", "resume", "skip" or "failed"), summary (the
    /summary values, {} if none), error ("" if none), note (e.g. a resume that fell back to a
    fresh run), device, seconds. ``runner`` replaces
    :func:`warpfiber.experiment.run` (a module-level function or "module:function").
    """
    say = (lambda *a: print(*a, flush=True)) if progress else (lambda *a: None)
    runner = _runner_spec(runner)
    results, tasks = _triage(sweep, dry_run, runner)
    n = len(sweep.runs)
    where = sweep.scheduler or f"{sweep.workers} local worker(s)"
    if dry_run:
        say(f"sweep {sweep.name}: {n} run(s) -> {sweep.out_dir} ({where}, devices "
            f"{sweep.devices or 'from each config'})")
        for r in results:
            say(f"  {r['status']:<7} {r['out']}" + (f"  ({r['error']})" if r["error"] else ""))
        if runner is None and tasks:
            planned = tasks if sweep.batch == 1 else _batches(tasks, sweep.batch, sweep.devices)
            how = f"{len(tasks)} run(s) one by one" if sweep.batch == 1 else f"in {_batch_line(planned)}"
            say(f"would run {how}: {sum(map(task_steps, planned)):.3g} world-steps of drag (the preparation not "
                "counted; a world-step costs what `warpfiber bench --worlds N` says for a batch of N)")
        return results  # type: ignore[return-value]

    client = _dask_client(sweep.scheduler) if sweep.scheduler and tasks else None
    say(f"sweep {sweep.name}: {n} run(s), {len(tasks)} to run, {where} -> {sweep.out_dir}")
    t_start = time.time()
    count = {"done": 0}  # runs reported
    record: list[tuple[int, int, float]] = []  # (worlds, world-steps, seconds) of each task done
    deadline = None if time_limit is None else t_start + time_limit

    def in_time(task: dict) -> bool:
        """Whether the task may start: no time limit, or it would end before it."""
        if deadline is None:
            return True
        need, left = task_seconds(task, record), deadline - time.time()
        if need <= left or not math.isfinite(need):
            return True
        runs = len(task.get("members", [task]))
        say(f"time limit: not starting {'a batch of ' + str(runs) + ' runs' if runs > 1 else task['name']} "
            f"(about {_duration(need)} needed, {_duration(max(left, 0.0))} left)")
        return False
    index_of = {t["name"]: t["index"] for t in tasks}
    steps_left: dict[str, int] = {}  # task name -> its world-steps (`task_steps`), tasks not done, in order
    task_of: dict[str, str] = {}  # run name -> the name of the task that runs it

    def report(r: dict, eta: float) -> None:
        count["done"] += 1
        extra = "".join(f" ({r[k]})" for k in ("note", "error") if r.get(k))
        say(f"[{count['done']}/{n}] {r['name']}: {r['status']} in {_duration(r['seconds'])}; "
            f"elapsed {_duration(time.time() - t_start)}, ETA {_duration(eta)}{extra}")

    for r in results:
        if r is not None:
            report(r, math.nan)

    def done(task_results: list[dict]) -> None:
        record.append((len(task_results), steps_left.pop(task_of[task_results[0]["name"]]),
                       max(r["seconds"] for r in task_results)))
        parallel = max(1, len(tasks) if sweep.scheduler else min(sweep.workers, len(tasks)))
        now = time.time()
        running = [(steps_left[t["name"]], now - t["started"]) for t in tasks
                   if "started" in t and t["name"] in steps_left]
        queued = [steps for name, steps in steps_left.items() if "started" not in task_by[name]]
        eta = sweep_eta(sum(t for *_, t in record), sum(s for _, s, _ in record), queued, parallel, running)
        for res in task_results:
            i = index_of[res["name"]]
            results[i] = {**res, "params": _params(sweep, sweep.runs[i][1])}
            report(results[i], eta)

    if tasks:
        sweep.out_dir.mkdir(parents=True, exist_ok=True)
    if client is not None:
        for t in tasks:
            t["out"] = str(Path(t["out"]).resolve())
            t["cfg"] = t["cfg"].replace(**{"run.out": t["out"]})
    # unfinished runs first: they are the nearest done, so a time limit ends with the most runs finished
    tasks.sort(key=lambda t: t["plan"] != "resume")
    if runner is None and sweep.batch != 1 and tasks:
        tasks = _batches(tasks, sweep.batch, sweep.devices)
        say(f"in {_batch_line(tasks)}")
    task_by = {t["name"]: t for t in tasks}  # "started": when a worker took it (set by the executors)
    for t in tasks:
        steps_left[t["name"]] = task_steps(t)
        task_of.update((m["name"], t["name"]) for m in t.get("members", [t]))
    # soft where the work runs in this process (one local worker): each run stops at the end of
    # its output interval, checkpointed there, and loses none; with several workers or dask at
    # once, as SIGTERM
    in_process = client is None and not (sweep.workers > 1 and len(tasks) > 1)
    alarm = _alarm(time_limit, soft=in_process) if time_limit is not None and tasks else None
    try:
        if client is not None:
            with client:
                _run_dask(tasks, client, sweep.devices, done)
        elif sweep.workers > 1 and len(tasks) > 1:
            _run_local(tasks, sweep.workers, sweep.devices, done, progress, in_time)
        else:
            for t in tasks:
                if not in_time(t):
                    break
                t["device"] = sweep.devices[0] if sweep.devices else None
                t["progress"] = progress
                t["started"] = time.time()
                done(_execute_task(t))
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM, the time limit: sweep.csv holds what is done, the rest "interrupted"
        _stopped(sweep, results, "time limit" if alarm and alarm["rang"] else "interrupted", say)
        if alarm and alarm["rang"]:
            return results  # type: ignore[return-value]
        raise
    finally:
        if alarm:
            alarm["stop"]()
            if alarm["rang"]:  # the stop was the limit's (taken by the work or, soft, by none of it):
                clear_stop()   # the next work of this process goes on
    if any(r is None for r in results):  # tasks not started before the time limit
        _stopped(sweep, results, "time limit", say)
        return results  # type: ignore[return-value]
    _conclude(sweep, results, t_start, say)
    return results  # type: ignore[return-value]


def _stopped(sweep: Sweep, results: list[dict | None], why: str, say) -> None:
    """A sweep stopped before its end (`why`: "interrupted", "time limit"): each run without a
    result "interrupted" (stopped, or not started), sweep.csv written, one line said."""
    for i, (name, cfg, out) in enumerate(sweep.runs):
        if results[i] is None:
            results[i] = {**_result({"name": name, "out": str(out)}, None, "interrupted"),
                          "params": _params(sweep, cfg)}
    path = write_csv(sweep, results)
    say(f"{why}: {sum(r['status'] != 'interrupted' for r in results)}/{len(results)} run(s) done; wrote {path} "
        "(the same `warpfiber sweep` continues the rest)")


STOP_GRACE = 30.0  # seconds a soft stop of the time limit waits for the work to stop itself


def _alarm(seconds: float, soft: bool = False) -> dict:
    """SIGALRM after `seconds`, handled as SIGTERM (`progress.terminate`: the work in progress
    stops, its files closed and marked interrupted); soft: first only a stop request, which the
    drag loop takes by stepping each run on to the end of its current output interval and
    checkpointing it there (`experiment.checkpoint_at_stop`: the resumes repeat no interval), and
    SIGTERM's stop STOP_GRACE seconds later if the work has not stopped by then. "rang" says
    whether it did, "stop" cancels it and restores the handler before. Unix, main thread."""
    from .progress import request_stop, terminate

    state = {"rang": False}

    def ring(signum, frame):
        if soft and not state["rang"]:
            state["rang"] = True
            request_stop()
            signal.setitimer(signal.ITIMER_REAL, STOP_GRACE)
            return
        state["rang"] = True
        terminate(signum, frame)

    try:
        previous = signal.signal(signal.SIGALRM, ring)
    except ValueError:
        raise SweepError("time_limit", "needs the main thread (it stops the sweep with SIGALRM)") from None
    signal.setitimer(signal.ITIMER_REAL, max(seconds, 1e-3))

    def stop():
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)

    state["stop"] = stop
    return state


def _triage(sweep: Sweep, dry_run: bool, runner: str | None) -> tuple[list[dict | None], list[dict]]:
    """(results, tasks): a result for each run that needs no running (a config conflict, finished,
    or all of them with dry_run), a task for each run to run or resume (also with dry_run, which
    lists their batches)."""
    results: list[dict | None] = [None] * len(sweep.runs)
    tasks = []
    for i, (name, cfg, out) in enumerate(sweep.runs):
        plan, msg = _plan(cfg, out)
        base = {"name": name, "out": str(out), "params": _params(sweep, cfg), "summary": {},
                "error": "", "note": "", "device": "", "seconds": 0.0}
        if plan == "conflict":
            results[i] = {**base, "status": "failed", "error": msg}
        elif plan == "skip":
            summary, why = _read_summary(out)
            results[i] = {**base, "status": "skip" if dry_run else "skipped", "summary": summary, "error": why}
        else:
            if dry_run:
                results[i] = {**base, "status": plan}
            tasks.append({"index": i, "name": name, "cfg": cfg, "out": str(out), "plan": plan,
                          "runner": runner, "device": None, "progress": False,
                          "bed": cfg.bed_key()})
    return results, tasks


def _conclude(sweep: Sweep, results: list[dict], t_start: float, say) -> None:
    """sweep.csv, the table of the runs, their missing values and failures, the closing line."""
    n = len(results)
    csv_path = write_csv(sweep, results)
    say("")
    say(_table(results))
    for line in _gaps(results):
        say(line)
    failed = [r for r in results if r["status"] == "failed"]
    for r in failed:
        say(f"FAILED {r['name']}: {r['error']}")
    stopped = sum(r["status"] == "interrupted" for r in results)  # a worker stopped by a signal
    left = f", {stopped} interrupted (the same `warpfiber sweep` continues them)" if stopped else ""
    say(f"{n - len(failed) - stopped}/{n} run(s) ok{left} in {_duration(time.time() - t_start)}; wrote {csv_path}")


def exit_code(results: list[dict]) -> int:
    """Process exit status for a sweep: 1 if any run failed, else 3 if any is not done (a time
    limit stopped the sweep: the same sweep continues them), else 0."""
    if any(r["status"] == "failed" for r in results):
        return 1
    return 3 if any(r["status"] == "interrupted" for r in results) else 0
