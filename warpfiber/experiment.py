"""A drag experiment end to end: preparation, drag with incremental HDF5 output, checkpoints,
resume, instability detection, steady-state summary (SPEC §2-4).

    from warpfiber.config import load_config
    from warpfiber.experiment import run
    summary = run(load_config("configs/quick.toml", ["fiber.eta=1.0"]), device="cpu")
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from . import __version__
from .analysis import analyze_file, chi as elastogranular_number
from .config import Config
from .model import STATE_VERSION
from .prepare import Prepared, drag_kinematics, prepare_run
from .progress import Progress, eta_text, stop_point
from .runfile import STATUS_FINISHED, Recorder, claim_output, open_run
from .scene import choose_dt, driven_node, fiber_constants, make_scene, physics_from_config
from .simulation import Simulation, SimulationError, resolve_device

SCALARS = ["sample", "step", "time", "displacement", "state_version"]


def advance(sim: Simulation, n: int, block: int, viewer=None, make_frame=None, lag: int | None = None) -> int:
    """Advance n steps in blocks of `block`; when the viewer asks for a frame, start one
    (make_frame() returns the function that finishes it) and publish it after `lag` more blocks are
    launched (default `sim.frame_lag`), so the device never waits for it. Returns the number of
    frames published."""
    lag = sim.frame_lag if lag is None else lag
    frames = 0
    pending, due = None, 0
    while n > 0:
        k = min(n, block)
        sim.step(k)
        stop_point()
        n -= k
        if pending is not None:
            due -= 1
            if due == 0:
                viewer.publish(pending())
                frames += 1
                pending = None
        if pending is None and viewer is not None and viewer.wanted():
            pending, due = make_frame(), lag
    if pending is not None:
        viewer.publish(pending())
        frames += 1
    return frames


class Drag:
    """The drag phase of one run: steps the simulation, averages the forces over each output
    interval and writes samples, snapshots and checkpoints."""

    def __init__(self, cfg: Config, sim: Simulation, recorder: Recorder, dt: float, critical: float,
                 start_sample: int = 0, viewer=None, progress: Progress | None = None):
        self.cfg, self.sim, self.rec, self.dt, self.critical = cfg, sim, recorder, dt, critical
        v = cfg.drag.velocity
        self.steps_per_sample = max(1, int(round(cfg.output.sample_every / (v * dt))))
        self.sample_disp = self.steps_per_sample * v * dt
        self.n_samples = int(math.ceil(cfg.drag.distance / self.sample_disp - 1e-9))
        self.snapshot_every = max(1, int(round(cfg.output.snapshot_every / self.sample_disp)))
        self.checkpoint_every = max(1, int(round(cfg.output.checkpoint_every / self.sample_disp)))
        self.sample = start_sample
        self.viewer = viewer
        self.progress = progress
        # with a viewer, a frame can be handed over after every chunk of steps (one CUDA graph):
        # 10-30 frames/s at the viewer's request; without one, a sample's steps go in one call
        self.block = min(self.steps_per_sample, sim.chunk) if viewer is not None else self.steps_per_sample
        self.origin_step = sim.step_count - start_sample * self.steps_per_sample  # step count at displacement 0

    def displacement(self, sample: int) -> float:
        return sample * self.sample_disp

    def _frame(self):
        disp = (self.sim.step_count - self.origin_step) * self.cfg.drag.velocity * self.dt
        return frame(self.sim, self.cfg, self._last_seg, disp, disp / self.cfg.drag.velocity)

    def run(self) -> None:
        sim, rec = self.sim, self.rec
        self._last_seg = np.zeros((sim.m.n_seg, 2))
        if self.sample == 0:
            rec.append_snapshot(0.0, sim.grain_positions())
        t0, s0 = time.perf_counter(), self.sample
        while self.sample < self.n_samples:
            advance(sim, self.steps_per_sample, self.block, self.viewer, self._frame)
            # local (f_d, f_l): force from grains opposing the drag (-x) and lifting (+y), per segment
            seg = sim.take_segment_force_sum()[0] / self.steps_per_sample * (-1.0, 1.0)
            self.sample += 1
            disp = self.displacement(self.sample)
            try:
                sim.check()
            except SimulationError as e:
                raise SimulationError(
                    f"{e} (displacement {disp:.3f} d; dt = {self.dt:.3g}, critical step {self.critical:.3g})") from None
            drag, lift = seg.sum(axis=0)
            nodes = sim.node_positions()
            rec.append_sample(disp / self.cfg.drag.velocity, disp, float(drag), float(lift), nodes, seg)
            self._last_seg = seg
            if self.viewer is not None:
                self.viewer.append_series(disp, float(drag), float(lift))
            if self.sample % self.snapshot_every == 0:
                rec.append_snapshot(disp / self.cfg.drag.velocity, sim.grain_positions())
            if self.sample % self.checkpoint_every == 0 and self.sample < self.n_samples:
                self.checkpoint()
            if self.progress:
                rate = (self.sample - s0) * self.steps_per_sample / max(time.perf_counter() - t0, 1e-9)
                left = (self.n_samples - self.sample) * self.steps_per_sample / rate
                self.progress.update(
                    f"drag: {disp:7.2f} / {self.cfg.drag.distance:g} d  F_d = {drag:9.2f}  F_l = {lift:9.2f}  "
                    f"{rate:9.0f} steps/s  ETA {eta_text(left)}", force=self.sample == self.n_samples)
                if self.viewer is not None:
                    self.viewer.info.update(step=sim.step_count, displacement=disp, steps_per_s=rate)

    def checkpoint(self) -> None:
        self.rec.write_checkpoint(self.sim.state(), {
            "sample": self.sample, "step": self.sim.step_count, "time": self.displacement(self.sample) / self.cfg.drag.velocity,
            "displacement": self.displacement(self.sample), "state_version": STATE_VERSION})


def frame(sim: Simulation, cfg: Config, seg: np.ndarray, displacement: float = 0.0, t: float = 0.0):
    """Start a viewer frame of the current state (`Simulation.snapshot`); returns the function that
    finishes it as a Frame of plain numpy arrays."""
    from .viewer.frames import Frame

    done = sim.snapshot()
    step, seg = sim.step_count, np.asarray(seg).copy()

    def finish() -> Frame:
        s = done()
        return Frame(
            step=step, time=t, displacement=displacement, grain_pos=s["grain_x"], grain_radius=s["grain_radius"],
            grain_speed=np.hypot(*s["grain_v"].T), grain_force=np.hypot(*s["grain_f"].T), nodes=s["node_x"],
            segment_force=seg, driven_node=driven_node(cfg),
            top_wall=float(s["wall_y"]) if cfg.bed.top_pressure > 0 else None,
        )

    return finish


def run_attrs(cfg: Config, prepared: Prepared | None, sim: Simulation, dt: float, critical: float, phi: float) -> dict:
    """Root attributes of the run file (SPEC §4 plus what analysis and the viewer need)."""
    fc = fiber_constants(cfg)
    rho = phi * cfg.bed.density
    g = cfg.gravity.g
    h_eff = cfg.fiber.depth + cfg.bed.top_pressure / (rho * g)
    disk = cfg.fiber.kind == "disk"
    d_f = cfg.fiber.disk_diameter if disk else cfg.fiber.diameter
    l_f = cfg.fiber.disk_diameter if disk else cfg.fiber.length
    return {
        "config": cfg.to_toml(), "version": __version__, "device": sim.device, "dt": dt, "critical_dt": critical,
        "phi": phi, "rho": rho, "chi": elastogranular_number(fc["E_f"], rho, g, h_eff, d_f, l_f) if not disk else 0.0,
        "n_grains": sim.m.n_grains, "n_nodes": sim.m.n_nodes, "fiber_length": l_f, "fiber_diameter": d_f,
        "E_f": fc["E_f"], "gravity": g, "depth_effective": h_eff, "steady_from": cfg.drag.steady_from,
        "steady_to": cfg.drag.distance, "bed_length": cfg.bed.length, "bed_height": cfg.bed.height,
        "driven_node": driven_node(cfg), "grains_removed": prepared.n_removed if prepared else -1,
        "prep_seconds": prepared.prep_seconds if prepared else -1.0,
    }


def _start(cfg: Config, device: str, out: Path, progress: Progress | None, lock):
    dt, critical = choose_dt(cfg)
    if progress:
        progress.note(f"time step dt = {dt:.3g} (critical step {critical:.3g}, ratio {dt / critical:.3f})")
    prepared = prepare_run(cfg, device, progress)
    sim = prepared.sim
    sim.set_physics(dt=dt, local_damping=0.0)
    sim.set_fiber_mode(drag_kinematics(cfg, sim.m.n_nodes), drive_v=(cfg.drag.velocity, 0.0))
    sim.take_segment_force_sum()
    sim.take_floor_force_sum()
    state = sim.state()
    rec = Recorder.create(
        out, attrs=run_attrs(cfg, prepared, sim, dt, critical, prepared.bed.phi),
        radii=sim.m.grain_radius.numpy()[0], n_nodes=sim.m.n_nodes, n_segments=sim.m.n_seg,
        checkpoint_template={k: (v.shape, v.dtype) for k, v in state.items()}, checkpoint_scalars=SCALARS, lock=lock)
    return sim, rec, dt, critical, 0


def checkpoint_simulation(path: Path, device: str | None = None, resume: bool = False, **options):
    """(cfg, sim, recorder, dt, critical, scalars): a Simulation in the state of the latest
    checkpoint of a run file, on `device` (None: the run's). With resume the file is reopened for
    writing (`Recorder.resume`), else only read (recorder None). options: Simulation's."""
    with open_run(path) as f:
        cfg = f.config()
        radii = f.read("bed/radii")
        dt, critical = float(f.attrs["dt"]), float(f.attrs["critical_dt"])
        device = resolve_device(device or str(f.attrs["device"]))
        if not resume:
            arrays, scalars, _ = f.checkpoint()
    rec = None
    if resume:
        rec, arrays, scalars = Recorder.resume(path, device)
    if int(scalars["state_version"]) != STATE_VERSION:
        raise SimulationError(f"{path}: checkpoint layout {int(scalars['state_version'])}, this warpfiber reads layout "
                              f"{STATE_VERSION}: resume it with the warpfiber version that wrote it")
    scene = make_scene(cfg, arrays["grain_x"][0], radii, arrays["node_x"][0], kinematic=arrays["node_kinematic"][0])
    sim = Simulation(scene, physics_from_config(cfg, dt), device=device, **options)
    sim.load_state(arrays)
    return cfg, sim, rec, dt, critical, scalars


def _resume(path: Path, device: str | None, progress: Progress | None):
    cfg, sim, rec, dt, critical, scalars = checkpoint_simulation(path, device, resume=True)
    if progress:
        progress.note(f"resuming {path} at displacement {scalars['displacement']:.3f} d (step {int(scalars['step'])})")
    return cfg, sim, rec, dt, critical, int(scalars["sample"])


def run(cfg: Config | None = None, *, out: str | None = None, device: str | None = None, resume: str | None = None,
        progress: bool = True, viewer=None, on_start=None, force: bool = False) -> dict:
    """Prepare (or resume) and drag; write the HDF5 file; return the steady-state summary.

    The output file is claimed before anything starts (runfile.claim_output): refused while
    another process writes it, and if it holds a finished run unless force. Resuming a finished
    run does nothing and returns its stored summary.
    viewer: a warpfiber.viewer.frames.FrameBuffer that receives frames and the force series;
    on_start(viewer) is called once its run info is set, before the drag (e.g. to serve it)."""
    prog = Progress(enabled=progress)
    if resume:
        path = Path(resume)
        with open_run(path) as f:
            if f.status == STATUS_FINISHED:
                prog.note(f"{path} is finished: nothing to resume (its summary below)")
                return f.summary or analyze_file(path, write=False)
        cfg, sim, rec, dt, critical, start = _resume(path, device, prog)
    else:
        path = Path(out) if out else cfg.out_path
        path.parent.mkdir(parents=True, exist_ok=True)
        dev = resolve_device(device or cfg.run.device)
        lock = claim_output(path, force)
        try:
            sim, rec, dt, critical, start = _start(cfg, dev, path, prog, lock)
        except BaseException:
            lock.release(remove_empty=True)
            raise
    if viewer is not None:
        viewer.info.update(run_info(cfg, path))
        if on_start is not None:
            on_start(viewer)
    drag = Drag(cfg, sim, rec, dt, critical, start, viewer, prog)
    with rec:
        try:
            drag.run()
        except KeyboardInterrupt:
            rec.mark_interrupted("interrupted; continue with `warpfiber run --resume FILE`")
            raise
        except Exception as e:
            rec.mark_failed(str(e))
            raise
        rec.mark_finished()
    summary = analyze_file(path, write=True)
    prog.note(f"wrote {path}")
    if abs(summary.get("floor_slip", 0.0)) > 0.05:
        prog.note(f"warning: the bottom layer of grains slides at {summary['floor_slip']:.2f} v in the steady window: "
                  "the flat floor does not hold the bed; use a longer or deeper bed (bed.length, bed.height)")
    return summary


def run_info(cfg: Config, path: Path) -> dict:
    """Static run description for the viewer panels."""
    with open_run(path) as f:
        a = dict(f.attrs)
    return dict(name=cfg.run.name, L_f=a["fiber_length"], eta=cfg.fiber.eta, chi=a["chi"], h=a["depth_effective"],
                L_x=cfg.bed.length, L_y=cfg.bed.height, d_f=a["fiber_diameter"], steady_from=cfg.drag.steady_from,
                steady_to=cfg.drag.distance, n_grains=int(a["n_grains"]), n_nodes=int(a["n_nodes"]), rho=a["rho"],
                distance=cfg.drag.distance)
