"""Stepping driver: advances a batch of worlds in chunks and exposes forces and shapes as numpy.

On CUDA a chunk of steps is captured once into a CUDA graph (the list rebuild inside it is a
conditional node, so there is no host round trip per step) and replayed; on the CPU the recorded
launches are replayed directly. Nothing is read back from the device between output intervals.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .forward import Pipeline
from .kernels import collision, step
from .kernels.common import (
    OVERFLOW_BARRIER, OVERFLOW_CELL, OVERFLOW_FIBER_CONTACTS, OVERFLOW_NEIGHBOURS, OVERFLOW_SEGMENTS, OVERFLOW_STALE,
    check_interval,
)
from .model import Data, Model, Physics, Scene

FRAME_LAG_BLOCKS = 8  # blocks of steps launched on a GPU before a viewer frame's copy is waited for (see Simulation)

OVERFLOW_MESSAGES = {
    int(OVERFLOW_CELL): "too many grains in one binning cell (a grain left the bed or grains overlap strongly)",
    int(OVERFLOW_NEIGHBOURS): "a grain has more neighbour candidates than the list holds (strong overlaps?)",
    int(OVERFLOW_SEGMENTS): "a grain is near more fiber segments than the list holds",
    int(OVERFLOW_FIBER_CONTACTS): "a grain touches the fiber at more places than the history table holds",
    int(OVERFLOW_STALE): ("something moved more than skin / 2 between two list checks "
                          "(velocities far above physical: the run is unstable)"),
    int(OVERFLOW_BARRIER): ("the blocks of a launch holding several steps did not all run at once (another program "
                            "using the GPU?); the state is invalid: rerun with one launch a step "
                            "(WARPFIBER_MULTI_STEP=0 in the environment, or Simulation(multi_step=False))"),
}


class SimulationError(RuntimeError):
    """The state became invalid (instability, table overflow); the message names the likely cause."""


def resolve_device(name: str | None = "auto") -> str:
    """'auto' -> 'cuda' when a GPU is available, else 'cpu'; other names pass through (checked)."""
    if name in (None, "auto"):
        return "cuda" if wp.is_cuda_available() else "cpu"
    if name.startswith("cuda") and not wp.is_cuda_available():
        raise SimulationError(f"run.device = {name!r}: no CUDA device is available here (use 'cpu' or 'auto')")
    return name


class Simulation:
    """A batch of worlds stepped together. Single-world use: pass one Scene and one Physics."""

    def __init__(self, scenes: Scene | list[Scene], physics: Physics | list[Physics], device: str | None = "auto",
                 chunk: int = 200, slot_threads: int | None = None, block_dim: int | None = None,
                 items_per_thread: int | None = None, multi_step: bool | None = None):
        if chunk < 2 or chunk % 2:
            raise ValueError(f"chunk = {chunk}: must be an even number of steps, at least 2 (a chunk leaves the "
                             "grains' state in the buffer it found it in)")
        scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
        physics = [physics] * len(scenes) if isinstance(physics, Physics) else list(physics)
        self.device = resolve_device(device)
        with wp.ScopedDevice(self.device):
            self.m = Model(scenes, physics, self.device, slot_threads, block_dim, items_per_thread, multi_step)
            self.d = Data(self.m, scenes)
            self.pipeline = Pipeline(self.m, self.d)
        self.chunk = chunk
        self.step_count = 0
        self._graphs = {}  # captured chunk of steps, by the grains' buffer it starts from
        self._use_graph = wp.get_device(self.device).is_cuda
        # blocks of steps launched between starting a snapshot and waiting for it (`snapshot`): on
        # a GPU, enough queued work (8 x 200 steps, ~20 ms) that the device stays busy while the
        # host finishes a frame and a viewer thread holds the GIL; the CPU steps synchronously
        self.frame_lag = FRAME_LAG_BLOCKS if self._use_graph else 1
        self._host = None  # host buffers of `snapshot`
        self._host_radius = None  # grain radii (constant), read once by `snapshot`

    # ---- stepping -------------------------------------------------------------------------
    def _capture(self) -> None:
        with wp.ScopedDevice(self.device):
            for module in (collision, step):  # the variant of the launches' block size only
                wp.load_module(module, device=self.device, block_dim=self.m.block_dim)
            with wp.ScopedCapture(force_module_load=False) as cap:
                self._advance(0, self.chunk)
            self._graphs[self.d.parity] = cap.graph

    @property
    def check_every(self) -> int:
        """Steps between two list-rebuild checks (`check_interval` of the smallest dt and skin)."""
        return check_interval(min(p.dt for p in self.m.physics), min(p.skin for p in self.m.physics))

    @property
    def steps_per_launch(self) -> int:
        """Steps one launch of the step kernel holds: a check interval's where `Model.multi_step`, else 1."""
        return self.check_every if self.m.multi_step else 1

    def step(self, n: int = 1) -> None:
        """Advance n time steps (graph replays on CUDA, recorded launches on the CPU)."""
        with wp.ScopedDevice(self.device):
            left = n
            if self._use_graph and left >= self.chunk:
                if self.d.parity not in self._graphs:
                    self._capture()
                for _ in range(left // self.chunk):
                    wp.capture_launch(self._graphs[self.d.parity])
                left %= self.chunk
            self._advance(self.step_count + n - left, left)
        self.step_count += n

    def _advance(self, start: int, n: int) -> None:
        """Steps start ... start + n - 1, the lists checked before every step that is a multiple of
        `check_every`."""
        every = self.check_every
        while n > 0:
            k = min(n, every - start % every)
            self.pipeline.advance(k, check=start % every == 0)
            start, n = start + k, n - k

    def synchronize(self) -> None:
        wp.synchronize_device(self.device)

    def check(self) -> None:
        """Raise SimulationError if a table overflowed or the state holds NaN / escaped grains."""
        flags = int(self.d.overflow.numpy()[0])
        if flags:
            causes = "; ".join(msg for bit, msg in OVERFLOW_MESSAGES.items() if flags & bit)
            raise SimulationError(f"at step {self.step_count}: {causes}")
        x = self.d.grain_x.numpy()
        nodes = self.d.node_x.numpy()
        if not (np.isfinite(x).all() and np.isfinite(nodes).all()):
            raise SimulationError(f"at step {self.step_count}: positions are NaN/inf (time step above critical?)")
        top = self.m.ny * self.m.cell_width.min()
        if (x[..., 1] < -1.0).any() or (x[..., 1] > top).any():
            raise SimulationError(
                f"at step {self.step_count}: a grain left the box (y outside [-1, {top:.1f}]); "
                "the time step may be above critical or the contacts too soft")

    # ---- parameters -----------------------------------------------------------------------
    def set_physics(self, world: int | None = None, **changes) -> None:
        every = self.check_every
        self.m.set_physics(world, **changes)
        if self.check_every != every:  # the captured steps check the lists at the old interval
            self._graphs = {}

    def set_fiber_mode(self, kinematic: np.ndarray, drive_v=(0.0, 0.0)) -> None:
        """Choose which nodes are kinematic and the velocity they move with (all worlds)."""
        kin = np.broadcast_to(np.asarray(kinematic, np.int32), (self.m.nworld, self.m.n_nodes))
        self.m.set_kinematic(kin)
        self.d.drive_v.assign(np.broadcast_to(np.asarray(drive_v, np.float64), (self.m.nworld, 2)).copy())
        nv = self.d.node_v.numpy()
        nv[kin != 0] = np.asarray(drive_v, np.float64)
        self.d.node_v.assign(nv)

    # ---- read-back (numpy) ----------------------------------------------------------------
    def grain_positions(self, world: int = 0) -> np.ndarray:
        return self.d.grain_x.numpy()[world]

    def grain_velocities(self, world: int = 0) -> np.ndarray:
        return self.d.grain_v.numpy()[world]

    def grain_spins(self, world: int = 0) -> np.ndarray:
        return self.d.grain_w.numpy()[world]

    def grain_forces(self, world: int = 0) -> np.ndarray:
        """Contact force on each grain at the last step (gravity excluded), (n, 2)."""
        return self.d.grain_f.numpy()[world]

    def node_positions(self, world: int = 0) -> np.ndarray:
        return self.d.node_x.numpy()[world]

    def node_velocities(self, world: int = 0) -> np.ndarray:
        return self.d.node_v.numpy()[world]

    def snapshot(self, world: int = 0):
        """Start copying one world's grain positions, velocities, contact forces and radii, fiber
        nodes and top wall to host memory without waiting for the device (pinned buffers, queued
        behind the steps launched so far); returns a function that waits for that copy and gives
        the arrays as a dict of numpy copies. Steps launched in between keep the device busy, so a
        viewer frame costs the run no stall. Finish one snapshot before starting the next."""
        names = ("grain_x", "grain_v", "grain_f", "node_x", "wall_y")
        cuda = wp.get_device(self.device).is_cuda
        with wp.ScopedDevice(self.device):
            if self._host is None:
                self._host = {n: wp.empty_like(getattr(self.d, n), device="cpu", pinned=cuda) for n in names}
                self._host_radius = self.m.grain_radius.numpy()
            for n in names:
                wp.copy(self._host[n], getattr(self.d, n))
            event = wp.record_event() if cuda else None

        def finish() -> dict[str, np.ndarray]:
            if event is not None:
                wp.synchronize_event(event)
            out = {n: self._host[n].numpy()[world].copy() for n in names}
            out["grain_radius"] = self._host_radius[world].copy()
            return out

        return finish

    def take_segment_force_sum(self) -> np.ndarray:
        """Sum over the steps since the last call of the force from grains on each segment,
        (nworld, n_seg, 2); the accumulator is cleared."""
        s = self.d.seg_acc.numpy().copy()
        self.d.seg_acc.zero_()
        return s

    def take_floor_force_sum(self) -> np.ndarray:
        """Sum over the steps since the last call of the floor's normal force, (nworld,)."""
        s = self.d.floor_acc.numpy().sum(axis=1)
        self.d.floor_acc.zero_()
        return s

    def kinetic_energy(self, world: int = 0) -> float:
        """Translational + rotational kinetic energy of the grains (m g d)."""
        m = 1.0 / self.m.grain_inv_mass.numpy()[world]
        inertia = 1.0 / self.m.grain_inv_inertia.numpy()[world]
        v = self.grain_velocities(world)
        w = self.grain_spins(world)
        return float(0.5 * (m * (v**2).sum(axis=1)).sum() + 0.5 * (inertia * w**2).sum())

    def state(self) -> dict[str, np.ndarray]:
        """Checkpoint arrays (state, plus the kinematic flags and step count)."""
        s = self.d.state()
        s["node_kinematic"] = self.m.node_kinematic.numpy().copy()
        s["step_count"] = np.array([self.step_count], np.int64)
        return s

    def load_state(self, arrays: dict[str, np.ndarray]) -> None:
        self.d.load_state(arrays)
        self.m.set_kinematic(arrays["node_kinematic"])
        self.step_count = int(arrays["step_count"][0])
