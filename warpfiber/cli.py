"""The `warpfiber` command line: run, view, analyze, sweep, report, bench, export."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import warnings

from .progress import clear_stop, terminate


def _run(args) -> int:
    from .config import load_config
    from .experiment import run, run_batch

    if args.resume and len(args.resume) > 1:  # several runs resumed as the worlds of one batch
        if args.view:
            raise ValueError("--view shows one run: resume one file, or several without the viewer")
        code = 0
        for path, result in zip(args.resume, run_batch(resume=args.resume, device=args.device)):
            print(f"{path}: {result}" if isinstance(result, Exception) else f"{path}:\n{format_result(result)}")
            code = 1 if isinstance(result, Exception) else code
        return code
    args.resume = args.resume[0] if args.resume else None
    if args.resume:
        cfg = None
    else:
        if not args.config:
            raise SystemExit("warpfiber run: give a CONFIG file (or --resume FILE)")
        overrides = list(args.set or [])
        if args.device:
            overrides.append(f"run.device={args.device}")
        cfg = load_config(args.config, overrides)
    viewer, apps = None, []
    if args.view:
        from .viewer.app import serve_live
        from .viewer.frames import FrameBuffer

        viewer = FrameBuffer()

        def start(buffer):
            apps.append(serve_live(buffer, host=args.host, port=args.port))
    try:
        summary = run(cfg, out=args.out, device=args.device, resume=args.resume, viewer=viewer,
                      on_start=start if args.view else None, force=args.force)
        print(format_result(summary))
        if apps and args.keep_open:
            print(f"run finished; viewer still at {apps[0].url} (Ctrl-C to quit)")
            _wait_forever()
    finally:
        for app in apps:
            app.stop()
    return 0


def format_result(summary: dict) -> str:
    from .analysis import format_summary

    head = (f"steady drag F_d = {summary['drag_mean']:.3f} +- {summary['drag_sem']:.3f}   "
            f"lift F_l = {summary['lift_mean']:.3f} +- {summary['lift_sem']:.3f}   (m g, "
            f"window {summary['steady_from']:g}-{summary['steady_to']:g} d)")
    return head + "\n" + format_summary(summary)


def _wait_forever() -> None:
    import time

    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass


def _view(args) -> int:
    from .viewer.app import serve_replay

    serve_replay(args.file, host=args.host, port=args.port, block=True)
    return 0


def _analyze(args) -> int:
    from .analysis import analyze_file, to_json

    summary = analyze_file(args.file, write=not args.no_write, steady_from=args.steady_from,
                           steady_to=args.steady_to)
    if args.json:
        print(to_json(summary))
    else:
        print(format_result(summary))
    if args.plot:
        from .plots import plot_run

        print(f"figure: {plot_run(args.file, args.plot, summary['steady_from'], summary['steady_to'])}")
    return 0


def _seconds(text: str) -> float:
    """A duration: seconds, or a number with s, m or h ("50m", "1.5h")."""
    scale = {"s": 1.0, "m": 60.0, "h": 3600.0}.get(text[-1:].lower())
    try:
        value = float(text[:-1] if scale else text) * (scale or 1.0)
    except ValueError:
        value = math.nan
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a duration > 0: {text!r} (seconds, or with m or h: 50m, 2h)")
    return value


def _sweep(args) -> int:
    from .sweep import exit_code, load_sweep, run_sweep, select_runs

    sweep = load_sweep(args.file)
    if args.only:
        sweep = select_runs(sweep, args.only)
    return exit_code(run_sweep(sweep, dry_run=args.dry_run, time_limit=args.time_limit))


def _report(args) -> int:
    from .plots import report

    for path in report(args.sources, args.out):
        print(path)
    return 0


def _bench(args) -> int:
    from .bench import bench

    result = bench(device=args.device, n_grains=args.grains, steps=args.steps, view=args.view, profile=args.profile,
                   view_client=args.view_client, worlds=args.worlds, slot_threads=args.slot_threads,
                   block_dim=args.block_dim, view_repeats=args.view_repeats, multi_step=args.multi_step,
                   from_run=args.from_run, lattice=args.lattice, skin=args.skin, min_blocks=args.min_blocks,
                   grain_order=args.grain_order, fiber_launch=args.fiber_launch)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>18}: {v:.4g}" if isinstance(v, float) else f"{k:>18}: {v}")
    return 0


def _export(args) -> int:
    from .export import export_run

    for path in export_run(args.file, args.to):
        print(path)
    return 0


def parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="warpfiber", description=__doc__)
    p.add_argument("--version", action="version", version=f"warpfiber {__version__}", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="prepare and drag one run from a TOML config")
    r.add_argument("config", nargs="?", help="TOML config (see configs/)")
    r.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a config key (repeatable)")
    r.add_argument("--out", help="HDF5 output file (default: run.out or <run.name>.h5)")
    r.add_argument("--device", help='"auto", "cpu", "cuda" or "cuda:N" (overrides run.device)')
    r.add_argument("--resume", metavar="FILE", nargs="+",
                   help="continue a killed run from its last checkpoint (several: as the worlds of one batch)")
    r.add_argument("--force", action="store_true", help="overwrite an output file that holds a finished run")
    r.add_argument("--view", action="store_true", help="serve the live browser viewer while running")
    r.add_argument("--host", default="127.0.0.1", help="viewer host (default 127.0.0.1)")
    r.add_argument("--port", type=int, default=8080, help="viewer port (default 8080, next free if busy)")
    r.add_argument("--keep-open", action="store_true", help="keep the viewer running after the run ends")
    r.set_defaults(func=_run)

    v = sub.add_parser("view", help="replay a recorded run in the browser")
    v.add_argument("file", help="run file (HDF5), finished or still being written")
    v.add_argument("--host", default="127.0.0.1", help="viewer host (default 127.0.0.1)")
    v.add_argument("--port", type=int, default=8080, help="viewer port (default 8080, next free if busy)")
    v.set_defaults(func=_view)

    a = sub.add_parser("analyze", help="steady-state summary of a run file (also stored in /summary)")
    a.add_argument("file", help="run file (HDF5)")
    a.add_argument("--steady-from", type=float, help="window start, d (default: drag.steady_from)")
    a.add_argument("--steady-to", type=float, help="window end, d (default: drag.distance)")
    a.add_argument("--no-write", action="store_true", help="do not store the summary in the file")
    a.add_argument("--json", action="store_true", help="print the summary as JSON")
    a.add_argument("--plot", metavar="PNG", help="also draw the run's figure (forces, shapes, local forces)")
    a.set_defaults(func=_analyze)

    s = sub.add_parser("sweep", help="run many configs from a sweep file")
    s.add_argument("file", help="sweep file (TOML: [sweep], [set], [grid], [[case]])")
    s.add_argument("--dry-run", action="store_true", help="list the runs without running them")
    s.add_argument("--only", action="append", metavar="PATTERN",
                   help="only the runs whose names match this shell pattern (repeatable; e.g. '*length=7.5*')")
    s.add_argument("--time-limit", type=_seconds, metavar="TIME",
                   help="stop by then (seconds, or with m or h: 50m, 2h): start no batch that would end later "
                        "(judged by those done) and stop the runs in progress at it as SIGTERM does; exit 3 "
                        "if runs are left (the same command continues them)")
    s.set_defaults(func=_sweep)

    rp = sub.add_parser("report", help="the paper's figures and laws refitted to a "
                        "directory of runs (fits.csv, report.md)")
    rp.add_argument("sources", nargs="+", metavar="DIR",
                    help="directory of run files (searched recursively for *.h5); several directories and "
                    "run files: one study put together from several sweeps")
    rp.add_argument("--out", help="output directory (default: the run directory; needed with several)")
    rp.set_defaults(func=_report)

    b = sub.add_parser("bench", help="engine speed on the reference run's state (or a lattice, or a run file)")
    b.add_argument("--device", default="auto", help='"auto", "cpu", "cuda" or "cuda:N" (default auto)')
    b.add_argument("--lattice", action="store_true",
                   help="time a lattice bed of --grains grains (few fiber contacts) instead of the reference "
                        "run's state")
    b.add_argument("--grains", type=int, help="grains of the lattice bed (default 10000; implies --lattice)")
    b.add_argument("--steps", type=int, help="timed steps (default 20000 on CUDA, 2000 on the CPU)")
    b.add_argument("--worlds", type=int, help="copies of the bed stepped together in one batch (default 1; with "
                   "several --from-run files one world each)")
    b.add_argument("--view", action="store_true", help="also measure the cost of a live viewer")
    b.add_argument("--view-client", choices=("browser", "socket"), default="browser",
                   help="client of --view: headless Chromium, or a websocket client without a browser")
    b.add_argument("--view-repeats", type=int, default=3,
                   help="runs with the viewer, each alternated with one without (default 3; the median counts)")
    b.add_argument("--profile", action="store_true", help="also time each kernel of a step alone")
    b.add_argument("--slot-threads", type=int,
                   help="threads per grain of the contact slots: 1, 2, 4, 8 or 16 (default on CUDA 2 where one "
                        "launch holds several steps, else 1; 1 on the CPU)")
    b.add_argument("--block-dim", type=int, help="CUDA threads per block of every launch: a multiple of 32 up to 256 "
                   "(default 256 where one launch holds several steps, else 128)")
    b.add_argument("--min-blocks", type=int, metavar="N",
                   help="a batch's launches of one step: the step kernel compiled for N resident blocks an SM, "
                        "so at most 64k / (N x block size) registers a thread (0: 255; default "
                        "warpfiber.model.BATCH_MIN_BLOCKS)")
    b.add_argument("--fiber-launch", choices=("shared", "own"),  # model.FIBER_LAUNCHES
                   help="a batch's launches of one step: each world's fiber block in the grains' launch, or in a "
                        "launch of its own before it, the grains' kernel then without the fiber's code (default: "
                        "own from warpfiber.model.OWN_FIBER_LAUNCH_WORLDS worlds on)")
    b.add_argument("--grain-order", choices=("given", "spatial"),  # model.GRAIN_ORDERS
                   help="the grains' layout in the device's arrays: as the bed lists them, or along a Z curve of the "
                        "bed (default: spatial in a CUDA batch's launches of one step, else given)")
    b.add_argument("--one-step-launches", dest="multi_step", action="store_const", const=False,
                   help="one launch of the step kernel a step (default on CUDA: the steps between two list checks in "
                        "one launch when the launch fits on the GPU at once)")
    b.add_argument("--from-run", metavar="FILE", nargs="+",
                   help="time the latest checkpoint of this run file (its bed, fiber and contacts as the run left "
                        "them, its dt; the file is only read; --worlds copies of it); of several files, a batch of "
                        "them, one world each (a sweep's batch); default: the reference run's state shipped with "
                        "warpfiber")
    b.add_argument("--skin", type=float, metavar="D",
                   help="the Verlet lists' skin in d instead of the bed's (at most the bed's): fewer list entries, "
                        "more checks and rebuilds")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_bench)

    e = sub.add_parser("export", help="write a run as time series that ParaView opens (VTKHDF; docs/export.md)")
    e.add_argument("file", help="run file (HDF5) with at least one bed snapshot")
    e.add_argument("--to", metavar="DIR", help="output directory (default: RUN-paraview beside RUN.h5)")
    e.set_defaults(func=_export)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from .config import ConfigError
    from .runfile import DamagedFile, RunFileError
    from .simulation import SimulationError

    clear_stop()
    previous = {sig: signal.signal(sig, terminate) for sig in (signal.SIGTERM, signal.SIGINT)}
    shown = warnings.showwarning
    warnings.showwarning = lambda message, *_, **__: print(f"warpfiber {args.command}: warning: {message}",
                                                          file=sys.stderr)
    try:
        return args.func(args)
    except (ConfigError, SimulationError, RunFileError, DamagedFile, ValueError, OSError) as e:
        print(f"warpfiber {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"warpfiber {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        warnings.showwarning = shown
        clear_stop()


if __name__ == "__main__":
    sys.exit(main())
