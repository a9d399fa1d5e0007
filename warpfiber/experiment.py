"""A drag experiment end to end: preparation, drag with incremental HDF5 output, checkpoints,
resume, instability detection, steady-state summary (SPEC §2-4), for one run or for a batch of
runs stepped together as the worlds of one simulation.

    from warpfiber.config import load_config
    from warpfiber.experiment import run, run_batch
    summary = run(load_config("configs/quick.toml", ["fiber.eta=1.0"]), device="cpu")
    results = run_batch([cfg_a, cfg_b], ["a.h5", "b.h5"], device="cuda")

Each run of a batch lives its own life (`WorldRun`): its relaxation with the fiber held rigid,
its drag, its file, its checkpoints, its failure. A world steps exactly as the same run alone
(its own list checks, its own padding-free state), so its file is bitwise a lone run's on the
CPU; a world that fails is held still and its file marked failed, and the others go on.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from . import __version__
from .analysis import analyze_file, chi as elastogranular_number
from .config import Config
from .exact import fsum
from .frame import Frame
from .model import STATE_VERSION
from .plan import RunPlan, plan_run
from .prepare import Relaxation, drag_kinematics, insert_fiber, prepare_beds, relaxation_key
from .progress import Progress, eta_text, stop_point, stop_requested
from .runfile import STATUS_FINISHED, Recorder, claim_output, open_run
from .scene import driven_node, make_scene
from .simulation import Simulation, SimulationError, Staged, resolve_device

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


class WorldRun:
    """One run's life as world `world` of a batch: relaxation with the fiber held rigid (phase
    "relax"), then the drag ("drag"), until "done" or "failed". `next_step` is the world's own
    step count at which it next needs the host (a relaxation check or the end of an output
    interval); `event()` does what is due then: what reads or changes the simulation at once, its
    file's writes queued (`pending`, done by `flush` while the device steps on)."""

    def __init__(self, plan: RunPlan, sim: Simulation, world: int, path: Path, progress: Progress | None = None,
                 phi: float = math.nan, n_removed: int = -1, t_start: float = 0.0, resume_sample: int | None = None,
                 recorder: Recorder | None = None, lock=None, relax: bool = True):
        self.plan, self.cfg, self.sim, self.world, self.path = plan, plan.cfg, sim, world, path
        self.progress = progress
        self.phi, self.n_removed, self.t_start = phi, n_removed, t_start
        self.rec = recorder
        self.lock = lock  # the claim on a new run's file (`runfile.claim_output`), until the file is created
        self.error = ""
        self.summary: dict | None = None
        self.pending: list = []  # (function, args) of the file writes of the last event, in order
        self.followers: list[WorldRun] = []  # worlds that take this one's relaxed state (`follow`)
        self.checkpoint_due = False  # a checkpoint of the current step wanted (`queue_checkpoints`)
        self.saved = resume_sample  # the output interval of the file's latest checkpoint
        self.last_seg = np.zeros((sim.m.node_counts[world] - 1, 2))
        self.drag_now = self.lift_now = math.nan
        if resume_sample is not None:
            self.resume_drag(resume_sample)
            return
        if not relax:  # a simulation already set up for its drag (`drag`): the file from this step on
            self.record_from_here()
            return
        self.phase = "relax"
        self.relaxation = Relaxation(sim, self.cfg, "fiber inserted (held rigid)", plan.relax_steps, world=world,
                                     fiber=True, progress=progress)
        self.next_step = sim.world_step(world) + plan.relax_steps

    @property
    def live(self) -> bool:
        return self.phase in ("relax", "drag")

    def lead(self, follower: WorldRun) -> None:
        """`follower` relaxes as this world does (the same `prepare.relaxation_key`): it is held
        still (phase "follow") until this world is relaxed, then takes its state (`follow`)."""
        follower.phase = "follow"
        self.sim.hold(follower.world)
        self.followers.append(follower)

    def follow(self, leader: WorldRun) -> None:
        """Take the relaxed state of `leader` (at its own step count, which is this world's) and
        start the drag from it, as this run alone would have from its own relaxation."""
        self.sim.copy_world(leader.world, self.world)
        self.sim.activate(self.world)
        self.start_drag()

    @property
    def n_seg(self) -> int:
        return int(self.sim.m.node_counts[self.world]) - 1

    # ---- the drag
    def start_drag(self) -> None:
        """The fiber released (drive on, drag physics), the run file created, sample 0 written."""
        sim, w, plan = self.sim, self.world, self.plan
        sim.set_physics(w, **dataclasses.asdict(plan.drag_physics()))
        sim.set_fiber_mode(drag_kinematics(self.cfg, sim.m.node_counts[w]), drive_v=(self.cfg.drag.velocity, 0.0),
                           world=w)
        self.record_from_here()

    def record_from_here(self) -> None:
        """The force accumulators cleared, the run file created (its layout, attributes, the state
        as its checkpoint template), the bed's snapshot 0 written, the drag's output intervals
        counted from this step."""
        sim, w, plan = self.sim, self.world, self.plan
        sim.clear_force_sums([w])
        state = sim.state(w)
        self.rec = Recorder.create(
            self.path, attrs=run_attrs(plan, sim, w, self.phi, self.n_removed, time.perf_counter() - self.t_start),
            radii=sim.grain_radii(w), n_nodes=int(sim.m.node_counts[w]), n_segments=self.n_seg,
            checkpoint_template={k: (v.shape, v.dtype) for k, v in state.items()}, checkpoint_scalars=SCALARS,
            lock=self.lock)
        self.lock = None
        self.rec.append_snapshot(0.0, sim.grain_positions(w))
        self.resume_drag(0)

    def resume_drag(self, sample: int) -> None:
        """Go on with the drag from output interval `sample` (the file open for writing)."""
        self.phase, self.sample = "drag", sample
        self.origin_step = self.sim.world_step(self.world) - sample * self.plan.steps_per_sample
        self.next_step = self.sim.world_step(self.world) + self.plan.steps_per_sample

    def displacement_now(self) -> float:
        """The drive's displacement at the current step (d), for viewer frames."""
        return self.displacement_at(self.sim.world_step(self.world))

    def displacement_at(self, step: int) -> float:
        """The drive's displacement at this world's own step `step` (d)."""
        return (step - self.origin_step) * self.cfg.drag.velocity * self.plan.dt

    def pass_interval(self) -> None:
        """The drag has reached the end of an output interval (`next_step`): the interval counted,
        a checkpoint marked due where one is, the next interval's end scheduled, or after the last
        the world held still. Counters only, done before the steps after it are launched; the
        interval's data are recorded from what the event staged (`record_sample`)."""
        plan = self.plan
        self.sample += 1
        if self.checkpoints_at(self.sample):
            self.checkpoint_due = True
        if self.sample >= plan.n_samples:
            self.sim.hold(self.world)
        else:
            self.next_step += plan.steps_per_sample

    def checkpoints_at(self, sample: int) -> bool:
        """Whether the drag keeps a checkpoint at the end of output interval `sample` (every
        checkpoint_every-th, the last one excepted)."""
        return sample % self.plan.checkpoint_every == 0 and sample < self.plan.n_samples

    def event(self, failure: str | None, staged: Staged) -> bool:
        """What is due at `next_step`, from the state staged there: a relaxation check, or the
        record of the output interval just passed (`pass_interval`); a world whose state became
        invalid (`failure`) fails instead. True if a sample was written."""
        if failure is not None:
            step = staged.world_step(self.world)
            where = ""
            if self.phase == "drag":
                where = f"displacement {self.displacement_at(step):.3f} d; "
            dt = self.sim.m.physics[self.world].dt
            self.fail(f"at step {step}: {failure} ({where}dt = {dt:.3g}, critical step {self.plan.critical_dt:.3g})")
            return False
        if self.phase == "relax":
            try:
                relaxed = self.relaxation.check(staged)
            except SimulationError as e:
                self.fail(str(e))
                return False
            if relaxed:
                for f in self.followers:
                    f.follow(self)
                self.followers = []
                self.start_drag()
            else:
                self.next_step += self.plan.relax_steps
            return False
        self.record_sample(staged)
        return True

    def record_sample(self, staged: Staged) -> None:
        """The output interval just passed, from the staged state: its mean local forces, the fiber's
        nodes, every snapshot_every-th interval the grains' positions, queued for the file."""
        plan, rec = self.plan, self.rec
        # local (f_d, f_l): force from grains opposing the drag (-x) and lifting (+y), per segment
        seg = staged.segment_force_sum(self.world) / plan.steps_per_sample * (-1.0, 1.0)
        disp = plan.displacement(self.sample)
        drag, lift = fsum(seg, axis=0)
        t = disp / self.cfg.drag.velocity
        self.later(rec.append_sample, t, disp, float(drag), float(lift), staged.node_positions(self.world), seg)
        self.last_seg = seg
        self.drag_now, self.lift_now = float(drag), float(lift)
        if self.sample % plan.snapshot_every == 0:
            self.later(rec.append_snapshot, t, staged.grain_positions(self.world))
        if self.sample >= plan.n_samples:
            self.finish()

    def later(self, write, *args) -> None:
        """Queue a write of this run's file (its arguments already read from the simulation)."""
        self.pending.append((write, args))

    def flush(self) -> None:
        """Do the queued writes, in order."""
        while self.pending:
            write, args = self.pending.pop(0)
            write(*args)

    def checkpoint_scalars(self, step: int) -> dict:
        """A checkpoint's scalars at the end of the current output interval, the world's own step `step`."""
        disp = self.plan.displacement(self.sample)
        return {"sample": self.sample, "step": step, "time": disp / self.cfg.drag.velocity,
                "displacement": disp, "state_version": STATE_VERSION}

    # ---- the end
    def finish(self) -> None:
        """The drag's last output interval is recorded (the world held still since it passed it):
        its file, once the queued writes are done, marked finished, closed and its summary written."""
        self.phase = "done"
        self.later(self._close_finished)

    def _close_finished(self) -> None:
        self.rec.mark_finished()
        self.rec.close()
        self.summary = analyze_file(self.path, write=True)

    def fail(self, message: str) -> None:
        """Stop this world: held still, its file (if any) marked failed with the reason."""
        self.phase, self.error = "failed", message
        self.checkpoint_due = False
        self.sim.hold(self.world)
        for f in self.followers:  # their relaxation was this one
            f.fail(message)
        self.followers = []
        if self.rec is not None:
            self.flush()
            self.rec.mark_failed(message)
            self.rec.close()
        self.release()

    def interrupt(self, message: str, interrupted: bool) -> None:
        """The batch stops (Ctrl-C, SIGTERM: `interrupted`; an error of the batch: failed). Writes
        still queued are dropped: a resume continues from the file's last checkpoint."""
        if self.rec is not None and (self.live or self.pending):
            self.pending.clear()
            (self.rec.mark_interrupted if interrupted else self.rec.mark_failed)(message)
            self.rec.close()
        self.release()

    def release(self) -> None:
        """Give up the claim on a file never created (the run ended before its drag)."""
        if self.lock is not None:
            self.lock.release(remove_empty=True)
            self.lock = None


def frame(sim: Simulation, cfg: Config, seg: np.ndarray, displacement: float = 0.0, t: float = 0.0):
    """Start a viewer frame of the current state (`Simulation.snapshot`); returns the function that
    finishes it as a Frame of plain numpy arrays."""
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


def run_attrs(plan: RunPlan, sim: Simulation, world: int, phi: float, n_removed: int, prep_seconds: float) -> dict:
    """Root attributes of a run file (the HDF5 layout's, plus what analysis and the viewer need)."""
    cfg, fc = plan.cfg, plan.fiber
    rho = phi * cfg.bed.density
    g = cfg.gravity.g
    h_eff = cfg.fiber.depth + cfg.bed.top_pressure / (rho * g)
    disk = cfg.fiber.kind == "disk"
    d_f = cfg.fiber.disk_diameter if disk else cfg.fiber.diameter
    l_f = cfg.fiber.disk_diameter if disk else cfg.fiber.length
    return {
        "config": cfg.to_toml(), "version": __version__, "device": sim.device, "dt": plan.dt,
        "critical_dt": plan.critical_dt, "fiber_substeps": plan.fiber_substeps, "phi": phi, "rho": rho,
        "chi": elastogranular_number(fc.E_f, rho, g, h_eff, d_f, l_f) if not disk else 0.0,
        "n_grains": int(sim.m.grain_counts[world]), "n_nodes": int(sim.m.node_counts[world]), "fiber_length": l_f,
        "fiber_diameter": d_f, "E_f": fc.E_f, "gravity": g, "depth_effective": h_eff,
        "steady_from": cfg.drag.steady_from, "steady_to": cfg.drag.distance, "bed_length": cfg.bed.length,
        "bed_height": cfg.bed.height, "driven_node": plan.driven_node, "grains_removed": n_removed,
        "prep_seconds": prep_seconds,
    }


def _fresh_batch(plans: list[RunPlan], paths: list[Path], device: str, progress: Progress | None, force: bool):
    """The batch's simulation from each run's (cached) bed with its fiber inserted, and its worlds.
    Every output file is claimed first (`runfile.claim_output`: refused while another process
    writes it, and if it holds a finished run unless force)."""
    t0 = time.perf_counter()
    locks = []
    try:
        for path in paths:
            locks.append(claim_output(path, force))
        return _prepared_batch(plans, paths, device, progress, locks, t0)
    except BaseException:
        for lock in locks:
            lock.release(remove_empty=True)
        raise


def _prepared_batch(plans, paths, device, progress, locks, t0):
    for dt, crit, n in dict.fromkeys((p.dt, p.critical_dt, p.fiber_substeps) for p in plans):
        chain = f", the fiber's chain sub-stepped {n} times" if n > 1 else ""
        progress.note(f"time step dt = {dt:.3g} (critical step {crit:.3g}, ratio {dt / crit:.3f}){chain}")
    beds = prepare_beds([p.cfg for p in plans], device, progress)
    if progress:
        for bed in {bed.key: bed for bed in beds}.values():
            progress.note(f"bed {'from cache' if bed.cached else 'prepared'}: {len(bed.r)} grains, phi = {bed.phi:.3f}")
    scenes, removed = [], []
    for plan, bed in zip(plans, beds):
        scene, n_removed = insert_fiber(plan.cfg, bed)
        scenes.append(scene)
        removed.append(n_removed)
    physics = [p.prep_physics() for p in plans]
    sim = Simulation(scenes, physics, device=device)
    worlds = [WorldRun(p, sim, w, path, progress if len(plans) == 1 else None, bed.phi, n, t0, lock=lock)
              for w, (p, path, bed, n, lock) in enumerate(zip(plans, paths, beds, removed, locks))]
    leaders = {}  # the runs that relax alike relax once (their fibers differ only in stiffness)
    for run, scene, phys in zip(worlds, scenes, physics):
        leader = leaders.setdefault(relaxation_key(scene, phys, run.cfg), run)
        if leader is not run:
            leader.lead(run)
    return sim, worlds


def checkpoint_simulation(paths, device: str | None = None, resume: bool = False, **options):
    """(plans, sim, recorders, scalars): one simulation holding, as its worlds, the state of the
    latest checkpoint of each run file in `paths` (one path: a one-world simulation), on `device`
    (None: the first run's). With resume the files are reopened for writing (`Recorder.resume`),
    else only read (recorders None). options: Simulation's."""
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    plans, loaded, recs, scenes = [], [], [], []
    try:
        for path in paths:
            with open_run(path) as f:
                cfg = f.config()
                radii = f.read("bed/radii")
                if device is None:
                    device = str(f.attrs["device"])
                if not resume:
                    arrays, scalars, _ = f.checkpoint()
            rec = None
            if resume:
                rec, arrays, scalars = Recorder.resume(path, resolve_device(device))
            recs.append(rec)
            if int(scalars["state_version"]) != STATE_VERSION:
                raise SimulationError(f"{path}: checkpoint layout {int(scalars['state_version'])}, this warpfiber "
                                      f"reads layout {STATE_VERSION}: resume it with the warpfiber version that "
                                      "wrote it")
            plans.append(plan_run(cfg))
            loaded.append((arrays, scalars))
            scenes.append(make_scene(cfg, arrays["grain_x"][0], radii, arrays["node_x"][0],
                                     kinematic=arrays["node_kinematic"][0]))
    except BaseException as e:  # the files reopened so far go back to interrupted, unchanged otherwise
        for rec in recs:
            if rec is not None:
                rec.mark_interrupted(f"not resumed ({e}); continue with `warpfiber run --resume FILE`")
                rec.close()
        raise
    sim = Simulation(scenes, [p.drag_physics() for p in plans], device=resolve_device(device), **options)
    for w, (arrays, _) in enumerate(loaded):
        sim.load_state(arrays, world=w)
    return plans, sim, recs, [s for _, s in loaded]


def _resumed_batch(paths: list[Path], device: str | None, progress: Progress | None):
    plans, sim, recs, scalars = checkpoint_simulation(paths, device, resume=True)
    worlds = []
    for w, (plan, path, rec, sc) in enumerate(zip(plans, paths, recs, scalars)):
        if progress:
            progress.note(f"resuming {path} at displacement {sc['displacement']:.3f} d (step {int(sc['step'])})")
        worlds.append(WorldRun(plan, sim, w, path, progress if len(paths) == 1 else None,
                               resume_sample=int(sc["sample"]), recorder=rec))
    return sim, worlds


class BatchProgress:
    """The progress line of a batch: one run's own line, or the slowest and fastest run's
    displacement, how many runs go on, steps/s and the cost of a world-step (a time step of one
    run going on: the runs done or failed are held still and cost nothing) over the latest
    `WINDOW` seconds, and the ETA of the slowest at that rate."""

    WINDOW = 30.0  # s: long enough to average over several output intervals, short enough to follow the runs ending

    def __init__(self, worlds: list[WorldRun], progress: Progress, viewer=None):
        self.worlds, self.progress, self.viewer = worlds, progress, viewer
        self.restart()

    def restart(self) -> None:
        """Count steps/s from now (a run's drag starts)."""
        self.live = sum(w.live for w in self.worlds)
        self.marks = [(time.perf_counter(), self.worlds[0].sim.step_count, 0)]  # (time, steps, world-steps)

    def relaxing(self) -> None:
        """After a relaxation check of a batch's fibers: how many relaxations go on (a lone run's
        `Relaxation` prints its own line)."""
        relax = [w for w in self.worlds if w.phase == "relax"]
        if len(self.worlds) == 1 or not relax:
            return
        following = sum(len(w.followers) for w in relax)
        dragging = sum(w.phase == "drag" for w in self.worlds)
        self.progress.update(
            f"batch of {len(self.worlds)}: {len(relax)} fiber relaxation(s) going on (held rigid, t = "
            f"{max(w.relaxation.t for w in relax):.2f}; {following} more run(s) take their state), {dragging} dragging")

    def rates(self, steps: int) -> tuple[float, float]:
        """(steps/s, seconds a world-step) at batch step `steps` (the event's, which the device has
        done: not the steps launched ahead of it) over the latest WINDOW s (at least the last
        update's interval), this update kept as the window's newest mark: the steps since each
        update counted for the runs that went on at it. Called once an update."""
        t = time.perf_counter()
        t1, steps1, ws1 = self.marks[-1]
        self.marks.append((t, steps, ws1 + (steps - steps1) * self.live))
        self.live = sum(w.live for w in self.worlds)
        while len(self.marks) > 2 and t - self.marks[1][0] >= self.WINDOW:
            self.marks.pop(0)
        (t0, steps0, ws0), (_, _, ws) = self.marks[0], self.marks[-1]
        return (steps - steps0) / max(t - t0, 1e-9), (t - t0) / (ws - ws0) if ws > ws0 else math.nan

    def update(self, steps: int) -> None:
        """After an output interval of some run, read at batch step `steps`."""
        sim = self.worlds[0].sim
        rate, world_step = self.rates(steps)
        live = [w for w in self.worlds if w.live]
        left = max([(w.plan.n_samples - w.sample) * w.plan.steps_per_sample for w in live if w.phase == "drag"] or [0])
        left /= max(rate, 1e-9)
        if len(self.worlds) == 1:
            w = self.worlds[0]
            disp = w.plan.displacement(w.sample)
            self.progress.update(
                f"drag: {disp:7.2f} / {w.cfg.drag.distance:g} d  F_d = {w.drag_now:9.2f}  F_l = {w.lift_now:9.2f}  "
                f"{rate:9.0f} steps/s  ETA {eta_text(left)}", force=w.phase == "done")
            if self.viewer is not None:
                self.viewer.info.update(step=sim.step_count, displacement=disp, steps_per_s=rate)
            return
        disps = [w.plan.displacement(w.sample) for w in self.worlds if w.rec is not None]
        failed = sum(w.phase == "failed" for w in self.worlds)
        cost = f" ({1e6 * world_step:.2f} µs a world-step)" if math.isfinite(world_step) else ""
        self.progress.update(
            f"batch of {len(self.worlds)}: drag {min(disps):6.2f} .. {max(disps):6.2f} d (slowest .. fastest), "
            f"{len(live)} going on, {failed} failed  {rate:8.0f} steps/s{cost}  ETA {eta_text(left)}", force=not live)


def _drive(sim: Simulation, worlds: list[WorldRun], progress: Progress, viewer=None, until_drag: bool = False) -> None:
    """Step the batch from event to event (each world's next relaxation check or output interval)
    until no world goes on (until_drag: until none is relaxing); with a viewer (one world),
    frames between blocks of steps. At an event the state the worlds due read is staged
    (`Simulation.stage`, with the checkpoints due there) and their counters advanced
    (`WorldRun.pass_interval`); where the event decides nothing from the state (no relaxation check
    or stop due: the whole drag) the steps to the next event are launched before the staged state
    is read, so that on a GPU the host records the event while the device steps on; a world found
    failed then is stopped one block of steps later, which touches no other world. The file
    writes of an event are done once the steps to the next are launched."""
    bar = BatchProgress(worlds, progress, viewer)
    one = worlds[0]
    launched = False  # the steps to this event launched at the last one
    while True:
        live = [w for w in worlds if w.live]
        if not live or (until_drag and not any(w.phase == "relax" for w in live)):
            for w in worlds:
                w.flush()
            return
        if not launched:
            _launch(sim, live, viewer, one)
        due = [w for w in live if w.next_step == sim.world_step(w.world)]
        checks = any(w.phase == "relax" for w in due)
        saved = [w.world for w in due if w.phase == "drag" and w.checkpoints_at(w.sample + 1)]
        staged = sim.stage([w.world for w in due], motion=checks, states=saved)
        for w in due:
            if w.phase == "drag":
                w.pass_interval()
        going = [w for w in live if w.next_step > sim.world_step(w.world)]
        launched = viewer is None and not until_drag and not checks and bool(going) and not stop_requested()
        if launched:
            _launch(sim, going, None, one)
        for w in worlds:
            w.flush()
        state = staged()
        failures = state.failures()
        sampled = False
        for w in live:
            if w in due or w.world in failures:
                relaxing = w.phase == "relax"
                sampled |= w.event(failures.get(w.world), state)
                if relaxing and w.phase == "drag":
                    bar.restart()
                if viewer is not None and w.phase in ("drag", "done") and w.sample > 0:
                    viewer.append_series(w.plan.displacement(w.sample), w.drag_now, w.lift_now)
        if sampled:
            bar.update(state.step)
        if checks:
            bar.relaxing()
        queue_checkpoints(sim, worlds, state)
        if not launched and stop_requested() and checkpoint_at_stop(sim, worlds):  # asked between blocks
            raise KeyboardInterrupt


def _launch(sim: Simulation, going: list[WorldRun], viewer, one: WorldRun) -> None:
    """Launch the steps to the next event of the worlds `going` (with a viewer, in blocks with
    frames between them)."""
    k = min(w.next_step - sim.world_step(w.world) for w in going)
    if viewer is not None and one.phase == "drag":
        advance(sim, k, min(k, sim.chunk), viewer,
                lambda: frame(sim, one.cfg, one.last_seg, one.displacement_now(),
                              one.displacement_now() / one.cfg.drag.velocity))
    else:
        sim.step(k)


def queue_checkpoints(sim: Simulation, worlds: list[WorldRun], staged: Staged | None = None) -> None:
    """Queue the checkpoints due (`WorldRun.checkpoint_due`): of the state `staged` holds for a world
    (staged at the event, `Simulation.stage`), else of the state now, read together."""
    due = [w for w in worlds if w.checkpoint_due]
    now = [w.world for w in due if staged is None or w.world not in staged.states]
    fresh = sim.stage(states=now)() if now else None
    for w in due:
        src = fresh if w.world in now else staged
        w.checkpoint_due = False
        w.saved = w.sample
        w.later(w.rec.write_checkpoint, src.states[w.world], w.checkpoint_scalars(src.world_step(w.world)))


def checkpoint_at_stop(sim: Simulation, worlds: list[WorldRun]) -> bool:
    """On a stop request, at each event: a checkpoint of every dragging world that has just ended
    an output interval and has none there (the state at an interval's end is what the periodic
    checkpoints hold: the segment accumulator just emptied), every queued write done. True once
    every dragging world has its checkpoint at the last interval it ended, each within one
    interval of the request: then the batch can stop, and its resume repeats no interval."""
    for w in worlds:
        if (w.live and w.phase == "drag" and w.saved != w.sample
                and w.next_step - sim.world_step(w.world) == w.plan.steps_per_sample):
            w.checkpoint_due = True
    queue_checkpoints(sim, worlds)
    for w in worlds:
        w.flush()
    return all(w.saved == w.sample for w in worlds if w.live and w.phase == "drag")


def run_batch(cfgs: list[Config] | None = None, outs=None, *, device: str | None = None, resume=None,
              progress: bool | Progress = True, viewer=None, on_start=None, force: bool = False) -> list[dict | Exception]:
    """Prepare (or resume) and drag several runs as the worlds of one simulation; write each
    run's HDF5 file; return each run's steady-state summary, or the error it failed with.
    progress: whether to show progress lines on stderr, or the `Progress` to show them with.

    cfgs and outs: the runs' configs and files (outs None: each config's run.out); resume: run
    files to continue instead (a finished one is left as it is: its stored summary). A new run's
    file is refused while another process writes it, and if it holds a finished run unless
    force. Any runs can share a batch (each world has its own time step, list checks and sizes);
    runs of a similar size and time step waste the least. viewer (one run only): a
    warpfiber.viewer.frames.FrameBuffer that receives frames and the force series; on_start(viewer)
    is called once its run info is set."""
    prog = Progress.of(progress)
    if resume:
        paths = [Path(p) for p in ([resume] if isinstance(resume, (str, Path)) else resume)]
        finished = {}
        for path in paths:
            with open_run(path) as f:
                if f.status == STATUS_FINISHED:
                    prog.note(f"{path} is finished: nothing to resume (its summary below)")
                    finished[path] = f.summary or analyze_file(path, write=False)
        todo = [p for p in paths if p not in finished]
        if not todo:
            return [finished[p] for p in paths]
        if finished:
            results = dict(zip(todo, run_batch(resume=todo, device=device, progress=progress)))
            return [finished.get(p) or results[p] for p in paths]
        sim, worlds = _resumed_batch(paths, device, prog)
    else:
        plans = [plan_run(c) for c in cfgs]
        paths = [Path(o) if o else c.out_path for o, c in zip(outs or [None] * len(cfgs), cfgs)]
        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
        dev = resolve_device(device or cfgs[0].run.device)
        sim, worlds = _fresh_batch(plans, paths, dev, prog, force)
    if viewer is not None and len(worlds) != 1:
        raise ValueError("the live viewer shows one run: run a batch without it")
    try:
        if viewer is not None:
            _drive(sim, worlds, prog, until_drag=True)  # the run file exists from the drag on
            viewer.info.update(run_info(worlds[0].cfg, worlds[0].path))
            if on_start is not None:
                on_start(viewer)
        _drive(sim, worlds, prog, viewer)
    except KeyboardInterrupt:
        for w in worlds:
            w.interrupt("interrupted; continue with `warpfiber run --resume FILE`", interrupted=True)
        raise
    except Exception as e:
        for w in worlds:
            w.interrupt(str(e), interrupted=False)
        raise
    results = []
    for w in worlds:
        if w.phase == "done":
            prog.note(f"wrote {w.path}")
            if abs(w.summary.get("floor_slip", 0.0)) > 0.05:
                prog.note(f"warning: {w.path}: the bottom layer of grains slides at {w.summary['floor_slip']:.2f} v in "
                          "the steady window: the flat floor does not hold the bed; use a longer or deeper bed "
                          "(bed.length, bed.height)")
            results.append(w.summary)
        else:
            results.append(SimulationError(w.error))
    return results


def drag(plan: RunPlan, sim: Simulation, out, phi: float = math.nan, progress: bool | Progress = True) -> dict:
    """Drag a one-world simulation that the caller built (its drive on, at the plan's dt: e.g. a
    bed given from outside) from its current state, recorded into a new run file `out` exactly as
    a run's drag; returns the steady-state summary. Raises SimulationError if the world fails."""
    world = WorldRun(plan, sim, 0, Path(out), Progress.of(progress), phi=phi, lock=claim_output(out, force=True),
                     relax=False)
    _drive(sim, [world], world.progress)
    if world.phase != "done":
        raise SimulationError(world.error)
    return world.summary


def run(cfg: Config | None = None, *, out: str | None = None, device: str | None = None, resume: str | None = None,
        progress: bool | Progress = True, viewer=None, on_start=None, force: bool = False) -> dict:
    """Prepare (or resume) and drag one run; write its HDF5 file; return the steady-state summary
    (a batch of one: `run_batch`). Raises SimulationError if the run fails. The output file is
    refused while another process writes it, and if it holds a finished run unless force;
    resuming a finished run does nothing and returns its stored summary.

    viewer: a warpfiber.viewer.frames.FrameBuffer that receives frames and the force series;
    on_start(viewer) is called once its run info is set, before the drag (e.g. to serve it)."""
    result = run_batch(None if resume else [cfg], None if resume else [out], device=device, resume=resume,
                       progress=progress, viewer=viewer, on_start=on_start, force=force)[0]
    if isinstance(result, Exception):
        raise result
    return result


def run_info(cfg: Config, path: Path) -> dict:
    """Static run description for the viewer panels."""
    with open_run(path) as f:
        a = dict(f.attrs)
    return dict(name=cfg.run.name, L_f=a["fiber_length"], eta=cfg.fiber.eta, chi=a["chi"], h=a["depth_effective"],
                L_x=cfg.bed.length, L_y=cfg.bed.height, d_f=a["fiber_diameter"], steady_from=cfg.drag.steady_from,
                steady_to=cfg.drag.distance, n_grains=int(a["n_grains"]), n_nodes=int(a["n_nodes"]), rho=a["rho"],
                distance=cfg.drag.distance)
