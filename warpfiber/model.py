"""Model (constants) and Data (state) of a batch of worlds: plain structs of Warp arrays.

The first axis of every array is the world, so several independent runs (other eta, L_f, h,
seed) share the same arrays and kernels; kernels are launched with dim=(nworld, n). The arrays
are sized for the batch's largest world: a world with fewer grains or fiber nodes has padding
items past its own counts (`Model.grain_count`, `node_count`), which no kernel touches. A `Scene`
is the numpy description of one world, `Physics` its scalar constants.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import warp as wp

from .kernels.common import (
    CELL_CAPACITY, CHECK_PERIOD, MAX_BLOCK_DIM, MAX_FIBER_CONTACTS, MAX_NEIGHBOURS, MAX_SEGMENTS, Params, check_interval,
)
from .kernels.fiber import fiber_items

# CUDA threads per block of the engine's launches and threads per grain of the step launch (see
# Model): with one launch for several steps, and with one launch a step (a batch too large for one)
BLOCK_DIM = 256
BATCH_BLOCK_DIM = 128
CUDA_SLOT_THREADS = 2
BATCH_SLOT_THREADS = 1
# resident blocks an SM that a batch's step kernel is compiled for (`kernels.step.step_kernel`; 0:
# the kernel as it is, 255 registers a thread, 2 blocks of 128): 3 blocks of 128 (168 registers,
# the rest spilled) step 32 reference worlds 8 % faster on an H100, 4 (128 registers) 8 % slower
# (docs/performance.md, "A batch's step kernel with a register bound")
BATCH_MIN_BLOCKS = 3
# how a world's grains are laid out in the device's arrays (`Model.grain_order`): as the scene lists
# them, or along a Z curve of the bed (`spatial_order`), the default of a CUDA batch's launches of one
# step: 64 reference worlds 9 % faster on an H200, 32 worlds 9 %, 16 worlds 5 %, 4 worlds 1 % slower;
# one world's launch of several steps 14 % slower (likely: its few grains at the fiber, the step's
# longest work, then share warps and run their branches in turn) (docs/performance.md, "The grains' order")
GRAIN_ORDERS = ("given", "spatial")
# where a batch's launch of one step runs a world's fiber block (`Model.fiber_launch`): in the
# grains' launch (its first block), or in a launch of its own before it, the grains' kernel then
# compiled without the fiber's code (168 registers with 180 B of spills instead of 792 B,
# `kernels.step.step_kernel`), its blocks of MAX_BLOCK_DIM threads, the default from
# OWN_FIBER_LAUNCH_WORLDS worlds on: on an H200, 16 reference worlds 11 % faster, 8 worlds 6 %; 4
# worlds 7 % slower (the fiber's launch then runs alone before the grains') (docs/performance.md,
# "A batch's loads ahead and the fiber's own launch", "The own fiber launch in blocks of 256")
FIBER_LAUNCHES = ("shared", "own")
OWN_FIBER_LAUNCH_WORLDS = 8
SLOT_THREADS = tuple(2**p for p in range(5) if 2**p <= MAX_NEIGHBOURS)  # allowed threads per grain
CPU_ITEMS_PER_THREAD = 16  # consecutive grains per CPU thread of the contact kernels (see Model)
FIBER_LANES = 4  # CUDA threads testing one grain's fiber-segment candidates (`contact.fiber_grain_contacts`)

# Bumped whenever the layout of the state arrays changes (checkpoints of another layout are refused).
STATE_VERSION = 3


@dataclasses.dataclass
class Physics:
    """Scalar constants of one world (dimensionless units, SPEC §1-2)."""

    dt: float
    young: float = 5e7
    kt_ratio: float = 2.0 / 7.0
    damping_ratio: float = 0.3
    gamma: float | None = None
    mu_grain: float = 0.6
    mu_fiber: float = 0.6
    gravity: tuple[float, float] = (0.0, -1.0)
    local_damping: float = 0.0
    skin: float = 0.2
    top_pressure: float = 0.0
    fiber_substeps: int = 1  # the fiber's chain springs stepped n times a step (`integrate.advance_nodes`)


@dataclasses.dataclass
class Scene:
    """Numpy description of one world: grains, fiber nodes, top wall, drive."""

    box_length: float
    grain_x: np.ndarray  # (n, 2) positions, x in [0, L_x)
    grain_radius: np.ndarray  # (n,)
    grain_density: float  # rho_g (sphere mass 4/3 pi r^3 rho_g)
    node_x: np.ndarray  # (n_nodes, 2), not wrapped
    node_mass: np.ndarray  # (n_nodes,)
    fiber_radius: float  # r_f (disk: D/2)
    rest_length: float  # l_f (0 for a disk)
    k_axial: float  # E_f A_f / l_f (0 for a disk)
    k_bend: float  # E_f I_f / l_f (0 for a disk)
    node_kinematic: np.ndarray | None = None  # (n_nodes,) 1 = moves with drive_v
    drive_v: tuple[float, float] = (0.0, 0.0)
    grain_v: np.ndarray | None = None
    grain_w: np.ndarray | None = None
    node_v: np.ndarray | None = None
    wall_y: float = math.inf  # top wall height (used when Physics.top_pressure > 0)
    wall_mass: float = 1.0
    bed_top: float = 0.0  # height the binning grid must cover (0: the highest grain top)

    @property
    def n_grains(self) -> int:
        return len(self.grain_radius)

    @property
    def n_nodes(self) -> int:
        return len(self.node_mass)

    def grain_mass(self) -> np.ndarray:
        r = self.grain_radius
        return 4.0 / 3.0 * np.pi * r * r * r * self.grain_density  # r * r * r: numpy's power differs by CPU


def pad_stack(rows: list, n: int, fill: float) -> np.ndarray:
    """The worlds' arrays stacked along a new first axis, each padded along its first axis to n
    with `fill` (a smaller world's padding items)."""
    out = []
    for a in rows:
        a = np.asarray(a)
        pad = np.full((n - len(a),) + a.shape[1:], fill, dtype=a.dtype)
        out.append(np.concatenate([a, pad]))
    return np.stack(out)


def spatial_order(x: np.ndarray, cell: float = 1.0) -> np.ndarray:
    """The grains at positions x (n, 2), in d, along a Z (Morton) curve over square cells of `cell`
    d: the index of the grain at each place of the order. Grains near each other in the bed then
    sit near each other in memory, so that the threads of one warp (consecutive grains) read
    partners that share cache lines. Integer keys and a stable sort: the same order on every
    machine."""
    cells = np.floor(np.maximum(x, 0.0) / cell).astype(np.int64)
    if cells.size and cells.max() >= 1 << 20:
        raise ValueError(f"spatial_order: a bed of more than {1 << 20} cells of {cell} d a side")
    key = np.zeros(len(x), np.int64)
    for bit in range(20):  # x's bits at the even places of the key, y's at the odd ones
        key |= ((cells[:, 0] >> bit) & 1) << (2 * bit)
        key |= ((cells[:, 1] >> bit) & 1) << (2 * bit + 1)
    return np.argsort(key, kind="stable")


def sphere_inertia(mass: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Moment of inertia of a solid sphere, 2/5 m r^2."""
    return 0.4 * mass * radius**2


def whole_blocks(items: int, block_dim: int | None, slot_threads: int) -> int:
    """Item groups of a world's step launch, rounded up to whole CUDA blocks of block_dim threads
    (items itself without blocks: the CPU)."""
    if block_dim is None:
        return items
    group = block_dim // slot_threads
    return -(-items // group) * group


def launch_layout(nworld: int, items: int, sm_count: int, multi_step: bool | None = None,
                  slot_threads: int | None = None, block_dim: int | None = None) -> tuple[bool, int, int]:
    """(multi_step, slot_threads, block_dim) of a CUDA step launch of nworld worlds of `items` grain
    items (and a fiber's block each) on a GPU of sm_count SMs, the ones given kept. multi_step, one
    launch holding all the steps between two list checks (`common.post_step`, `await_step`): where
    every block of the launch is resident at once (the step kernel takes at most 255 registers a
    thread, so an SM's 64k registers hold 256 of its threads). slot_threads, the threads per grain,
    each taking every slot_threads-th list slot, the last one advancing the grain (a power of two,
    so that a grain's threads share a warp; 1 and 2 give bitwise the same result,
    `contact.grain_contacts`, more threads the same up to round-off), and block_dim, the CUDA
    threads per block of every launch: a launch of several steps (one world) lasts as long as the
    chain of its slowest grain, so 2 threads a grain in blocks of 256 (faster than 1 and 4, and than
    128 and 64); a batch's launch of one step is bound by how much work its resident warps keep in
    flight, so 1 thread a grain (half the warps, each with its grain's whole list) in blocks of 128
    (a block's warps wait at its barrier for its slowest one): on an H100 the main study's 32 runs
    step in 232 µs, against 236 in blocks of 64 and 245 in blocks of 256, and 64 reference worlds in
    394 µs (64: 404; 2 threads a grain in blocks of 256 on an H200: 529) (docs/performance.md), with
    the step kernel as it is; a batch's, compiled for 3 resident blocks an SM (`Model.min_blocks`),
    8 % faster."""
    if multi_step is None:  # a world's blocks: its grains', its fiber's
        dim, threads = block_dim or BLOCK_DIM, slot_threads or CUDA_SLOT_THREADS
        multi_step = 256 // dim * sm_count >= nworld * (whole_blocks(items, dim, threads) * threads // dim + 1)
    if slot_threads is None:
        slot_threads = CUDA_SLOT_THREADS if multi_step else BATCH_SLOT_THREADS
    if block_dim is None:
        block_dim = BLOCK_DIM if multi_step else BATCH_BLOCK_DIM
    return bool(multi_step), slot_threads, block_dim


class Model:
    """Constants of the batch: sizes, per-world parameters, grain and node masses."""

    def __init__(self, scenes: list[Scene], physics: list[Physics], device, slot_threads: int | None = None,
                 block_dim: int | None = None, items_per_thread: int | None = None, multi_step: bool | None = None,
                 min_blocks: int | None = None, grain_order: str | None = None, fiber_launch: str | None = None):
        self.device = device
        self.nworld = len(scenes)
        # each world's own grain and node counts; the arrays hold the largest
        self.grain_counts = np.array([s.n_grains for s in scenes], np.int32)
        self.node_counts = np.array([s.n_nodes for s in scenes], np.int32)
        self.n_grains = int(self.grain_counts.max())
        self.n_nodes = int(self.node_counts.max())
        self.n_seg = self.n_nodes - 1
        cuda = wp.get_device(device).is_cuda
        # consecutive grains per thread of the contact kernels: 1 on a GPU; CPU_ITEMS_PER_THREAD on
        # the CPU, where each call of a large kernel has a fixed cost before any work (the generated
        # C++ zero-initialises its vector locals at entry) and threads run one after the other
        # anyway; bitwise the same result
        if items_per_thread is None:
            items_per_thread = 1 if cuda else CPU_ITEMS_PER_THREAD
        if items_per_thread < 1:
            raise ValueError(f"items_per_thread = {items_per_thread}: must be at least 1")
        self.items_per_thread = items_per_thread
        if slot_threads is not None and slot_threads not in SLOT_THREADS:
            raise ValueError(f"slot_threads = {slot_threads}: must be one of {', '.join(map(str, SLOT_THREADS))}")
        if block_dim is not None and not (block_dim % 32 == 0 and 32 <= block_dim <= MAX_BLOCK_DIM):
            raise ValueError(f"block_dim = {block_dim}: must be a multiple of 32 from 32 to {MAX_BLOCK_DIM}")
        # the step launch of a world: its fiber's block (the grains' fiber contacts, the fiber's
        # springs and its self-contact candidates, of n_fiber_items items at most, the nodes), then its grains,
        # in groups of items_per_thread x slot_threads threads, whole CUDA blocks
        self.n_fiber_items = max(self.n_nodes, fiber_items(self.n_seg))
        items = -(-self.n_grains // items_per_thread)
        if cuda:
            multi_step, slot_threads, block_dim = launch_layout(
                self.nworld, items, wp.get_device(device).sm_count, multi_step, slot_threads, block_dim)
        elif slot_threads is None:
            slot_threads = 1
        self.slot_threads = slot_threads
        # a thread loads its next list slot's partner before the law of the one before on a GPU, to
        # overlap the load's latency; a CPU core overlaps them itself, and loads ahead cost it 5 %
        self.load_ahead = int(cuda)
        self.block_dim = block_dim
        if multi_step and not cuda:
            raise ValueError("multi_step: several steps per launch need CUDA (a CPU launch runs its threads in turn)")
        self.multi_step = bool(multi_step)
        # the step kernel's register bound (`kernels.step.step_kernel`): for a CUDA batch's
        # launches of one step only
        if min_blocks is None:
            min_blocks = BATCH_MIN_BLOCKS if cuda and not self.multi_step else 0
        if min_blocks and (self.multi_step or not cuda):
            raise ValueError(f"min_blocks = {min_blocks}: a bound for a CUDA batch's launches of one step only")
        if min_blocks and not 0 < min_blocks <= 65536 // (64 * block_dim):
            raise ValueError(f"min_blocks = {min_blocks}: from 0 to {65536 // (64 * block_dim)} for blocks of "
                             f"{block_dim} threads (at least 64 registers a thread)")
        self.min_blocks = int(min_blocks)
        if fiber_launch is not None and fiber_launch not in FIBER_LAUNCHES:
            raise ValueError(f"fiber_launch = {fiber_launch!r}: must be one of {', '.join(FIBER_LAUNCHES)}")
        if fiber_launch == "own" and self.multi_step:
            raise ValueError("fiber_launch = 'own': for launches of one step only (a launch of several steps holds "
                             "the fiber's block beside the grains')")
        if fiber_launch is None:
            own = cuda and not self.multi_step and self.nworld >= OWN_FIBER_LAUNCH_WORLDS
            fiber_launch = "own" if own else "shared"
        self.fiber_launch = fiber_launch
        # the fiber's block: one CUDA block (of the grains' size; in a launch of its own MAX_BLOCK_DIM
        # threads, so that its grains' candidates take one pass), one thread on the CPU;
        # FIBER_LANES threads test a grain's segment candidates together on CUDA
        self.fiber_threads = (MAX_BLOCK_DIM if fiber_launch == "own" else block_dim) if cuda else 1
        self.fiber_groups = -(-self.fiber_threads // slot_threads)
        self.fiber_lanes = FIBER_LANES if cuda else 1
        self.n_blocks = self.fiber_groups + whole_blocks(items, block_dim, slot_threads)
        self._set_grain_order(scenes, grain_order or ("spatial" if cuda and not self.multi_step else "given"))
        r_max = max(float(s.grain_radius.max()) for s in scenes)
        skin = max(p.skin for p in physics)
        self.box_lengths = np.array([s.box_length for s in scenes])
        # cells exactly span L_x (the grid wraps with the box); at least 3 columns
        self.nx = int(min(np.floor(self.box_lengths / (2.0 * r_max + skin))))
        if self.nx < 3:
            raise ValueError(f"bed.length must be at least {3 * (2 * r_max + skin):.2f} d (3 binning cells)")
        width = self.box_lengths / self.nx
        # grid height: the scene's bed_top when given (fixed for a run, so a resumed run bins alike)
        top = max(s.bed_top if s.bed_top > 0 else float((s.grain_x[:, 1] + s.grain_radius).max()) for s in scenes)
        self.ny = int(np.ceil(1.25 * top / width.min())) + 4
        self.physics = list(physics)
        self._scenes = scenes
        self.cell_width = width
        self.params = wp.array([self._params(s, p, w) for s, p, w in zip(scenes, physics, width)], dtype=Params, device=device)
        # padding grains and nodes get unit radius and mass (never used, but finite)
        rad = self.to_slots(pad_stack([s.grain_radius for s in scenes], self.n_grains, 1.0))
        mass = self.to_slots(pad_stack([s.grain_mass() for s in scenes], self.n_grains, 1.0))
        self.grain_inv_inertia = wp.array(1.0 / sphere_inertia(mass, rad), dtype=wp.float64, device=device)
        # (radius, inverse mass) of each grain, the step's reads of them in one load
        self.grain_rm = wp.array(np.stack([rad, 1.0 / mass], axis=-1), dtype=wp.vec2d, device=device)
        self.grain_count = wp.array(self.grain_counts, dtype=wp.int32, device=device)
        self.node_count = wp.array(self.node_counts, dtype=wp.int32, device=device)
        self.active = wp.ones(self.nworld, dtype=wp.int32, device=device)  # 0: the world is held still
        # each world's list-check interval (steps) and the offset of its own step count from the batch's
        self.check_every = wp.zeros(self.nworld, dtype=wp.int32, device=device)
        self.check_offset = wp.zeros(self.nworld, dtype=wp.int32, device=device)
        self.check_offsets = np.zeros(self.nworld, np.int64)
        self._set_check_intervals()
        self.node_mass = pad_stack([s.node_mass for s in scenes], self.n_nodes, 1.0)
        kin = pad_stack([np.zeros(s.n_nodes, np.int32) if s.node_kinematic is None else s.node_kinematic
                         for s in scenes], self.n_nodes, 0).astype(np.int32)
        self.node_kinematic = wp.array(kin, dtype=wp.int32, device=device)
        self.node_inv_mass = wp.zeros((self.nworld, self.n_nodes), dtype=wp.float64, device=device)
        self.set_kinematic(kin)

    def _set_grain_order(self, scenes: list[Scene], order: str) -> None:
        """Where each world's grains sit in the device's arrays: `grain_at[w, s]` is the grain (the
        scene's index) at slot s, `slot_of` its inverse; the padding slots keep their place. Only
        the layout: a grain's sums run over its list in the order of the grains' own indices
        (`grain_id`, which the collider sorts by), so a world's result does not depend on it but
        for the order of the atomics on fiber nodes and the top wall (on CUDA arbitrary anyway).
        Every array the host reads or writes is in the scenes' order (`to_grains`, `to_slots`)."""
        if order not in GRAIN_ORDERS:
            raise ValueError(f"grain_order = {order!r}: must be one of {', '.join(GRAIN_ORDERS)}")
        self.grain_order = order
        self.grain_at = np.tile(np.arange(self.n_grains, dtype=np.int32), (self.nworld, 1))
        if order == "spatial":
            for w, s in enumerate(scenes):
                self.grain_at[w, :s.n_grains] = spatial_order(s.grain_x)
        self.slot_of = np.argsort(self.grain_at, axis=1).astype(np.int32)
        self.grain_id = wp.array(self.grain_at, dtype=wp.int32, device=self.device)
        self.grain_slot = wp.array(self.slot_of, dtype=wp.int32, device=self.device)

    @property
    def reordered(self) -> bool:
        """Whether the device's slots hold the grains in another order than the scenes'."""
        return self.grain_order != "given"

    def own_grains(self, a: np.ndarray, world: int) -> np.ndarray:
        """World `world`'s own grains of its per-grain array a (n_grains, ...) as on the device, in
        its scene's order (a copy)."""
        return a[self.slot_of[world, :self.grain_counts[world]]]

    def to_slots(self, a: np.ndarray) -> np.ndarray:
        """A per-grain array of the batch, (nworld, n_grains, ...) in the scenes' order, laid out
        as on the device."""
        return a[np.arange(self.nworld)[:, None], self.grain_at] if self.reordered else a

    def to_grains(self, a: np.ndarray) -> np.ndarray:
        """The inverse of `to_slots`: a per-grain array as on the device, in the scenes' order."""
        return a[np.arange(self.nworld)[:, None], self.slot_of] if self.reordered else a

    def _params(self, s: Scene, p: Physics, width: float) -> Params:
        q = Params()
        q.box_length = s.box_length
        q.cell_width = width
        q.skin = p.skin
        q.dt = p.dt
        q.gravity = wp.vec2d(*p.gravity)
        q.young = p.young
        q.kt_ratio = p.kt_ratio
        q.damping_ratio = p.damping_ratio
        q.gamma = -1.0 if p.gamma is None else p.gamma
        q.mu_grain = p.mu_grain
        q.mu_fiber = p.mu_fiber
        q.local_damping = p.local_damping
        q.fiber_radius = s.fiber_radius
        q.k_axial = s.k_axial
        q.k_bend = s.k_bend
        q.rest_length = s.rest_length
        q.top_pressure = p.top_pressure
        q.wall_mass = s.wall_mass
        q.fiber_substeps = p.fiber_substeps
        return q

    def set_physics(self, world: int | None = None, **changes) -> None:
        """Change scalar constants in place (e.g. dt, local_damping) of one world or of all."""
        worlds = range(self.nworld) if world is None else [world]
        for w in worlds:
            self.physics[w] = dataclasses.replace(self.physics[w], **changes)
        fresh = [self._params(s, p, c) for s, p, c in zip(self._scenes, self.physics, self.cell_width)]
        self.params.assign(wp.array(fresh, dtype=Params, device=self.device))
        self._set_check_intervals()

    def _set_check_intervals(self) -> None:
        """Each world's list-check interval from its time step and skin (`common.check_interval`)."""
        self.check_intervals = np.array([check_interval(p.dt, p.skin) for p in self.physics], np.int64)
        self.check_every.assign(self.check_intervals.astype(np.int32))

    def set_check_offset(self, world: int, offset: int) -> None:
        """World `world`'s own step count is the batch's plus `offset` (a run resumed in a batch)."""
        self.check_offsets[world] = offset
        self.check_offset.assign((self.check_offsets % CHECK_PERIOD).astype(np.int32))

    def check_step(self, world: int) -> int:
        """A batch step (in 0 .. CHECK_PERIOD - 1) at which world `world` checks its lists, as
        `collision.mark_due` counts them."""
        return int(-(self.check_offsets[world] % CHECK_PERIOD) % self.check_intervals[world])

    def set_kinematic(self, kinematic: np.ndarray, world: int | None = None) -> None:
        """Mark fiber nodes kinematic (moved with the drive velocity, infinite mass for contacts):
        kinematic is (nworld, n_nodes) for all worlds, or one world's (its own node count)."""
        if world is None:
            kin = np.asarray(kinematic, dtype=np.int32).reshape(self.nworld, self.n_nodes)
        else:
            kin = self.node_kinematic.numpy().copy()
            kin[world] = 0
            kin[world, :self.node_counts[world]] = np.asarray(kinematic, dtype=np.int32)
        self.node_kinematic.assign(kin)
        self.node_inv_mass.assign(np.where(kin != 0, 0.0, 1.0 / self.node_mass))


class Data:
    """State of the batch (positions, velocities, histories, lists, accumulators)."""

    # arrays saved in a checkpoint (scratch arrays rebuilt at each list build are left out)
    STATE = (
        "grain_x", "grain_v", "grain_w", "node_x", "node_v", "node_f", "node_f_ext", "wall_y", "wall_v", "wall_f", "drive_v",
        "nbr", "nbr_hist", "nbr_count", "seg_cand", "seg_count", "fc_seg", "fc_hist", "wall_hist", "self_hist",
        "grain_x_build", "node_x_build", "rebuild", "overflow", "floor_acc", "seg_acc",
    )

    def __init__(self, m: Model, scenes: list[Scene]):
        self.m = m
        dev = m.device
        nw, ng, nn, ns = m.nworld, m.n_grains, m.n_nodes, m.n_seg

        def arr(values, dtype):
            return wp.array(np.asarray(values), dtype=dtype, device=dev)

        def zeros(shape, dtype):
            return wp.zeros(shape, dtype=dtype, device=dev)

        def stack(attr, nodes, shape):
            """The scenes' per-grain (or, with nodes, per-node) arrays `attr` (zeros where None), padded
            (the grains' laid out as on the device)."""
            rows = [getattr(s, attr) if getattr(s, attr) is not None else
                    np.zeros(((s.n_nodes if nodes else s.n_grains),) + shape) for s in scenes]
            return pad_stack(rows, nn, 0.0) if nodes else m.to_slots(pad_stack(rows, ng, 0.0))

        # the grains' state, double-buffered: a step reads [parity] and writes [1 - parity]
        x0 = stack("grain_x", False, (2,))
        self.grain_x_buf = arr(np.stack([x0, np.zeros_like(x0)]), wp.vec2d)  # (2, nworld, n_grains)
        self.grain_v_buf = arr(np.stack([stack("grain_v", False, (2,)), np.zeros((nw, ng, 2))]), wp.vec2d)
        self.grain_w_buf = arr(np.stack([stack("grain_w", False, ()), np.zeros((nw, ng))]), wp.float64)
        self.parity = 0  # which buffer holds the current state
        self.grain_f = zeros((nw, ng), wp.vec2d)
        self.node_x = arr(stack("node_x", True, (2,)), wp.vec2d)
        self.node_v = arr(stack("node_v", True, (2,)), wp.vec2d)
        self.node_f = zeros((nw, nn), wp.vec2d)
        self.node_f_ext = zeros((nw, nn), wp.vec2d)  # external load on the nodes (tests, pulling studies)
        self.wall_y = arr([s.wall_y if math.isfinite(s.wall_y) else 1e30 for s in scenes], wp.float64)
        self.wall_v = zeros(nw, wp.float64)
        self.wall_f = zeros(nw, wp.float64)
        self.drive_v = arr([s.drive_v for s in scenes], wp.vec2d)
        # the lists slot by slot: [w, k, i] is grain i's slot k, so that a warp's grains read one
        # slot of theirs from consecutive addresses (the host's copies: [w, i, k], `LISTS`)
        self.nbr = arr(np.full((nw, MAX_NEIGHBOURS, ng), -1, np.int32), wp.int32)
        self.nbr_hist = zeros((nw, MAX_NEIGHBOURS, ng), wp.float64)
        self.nbr_count = zeros((nw, ng), wp.int32)
        self.nbr_old = zeros((nw, MAX_NEIGHBOURS, ng), wp.int32)
        self.nbr_hist_old = zeros((nw, MAX_NEIGHBOURS, ng), wp.float64)
        self.nbr_count_old = zeros((nw, ng), wp.int32)
        self.seg_cand = zeros((nw, ng, MAX_SEGMENTS), wp.int32)
        self.seg_count = zeros((nw, ng), wp.int32)
        # the grains with segment candidates, whose fiber contacts the fiber's block evaluates (derived
        # from seg_count: `DERIVED`), and their force and torque from the fiber in a step
        self.fiber_grains = zeros((nw, ng), wp.int32)
        self.fiber_grain_count = zeros(nw, wp.int32)
        self.grain_fib = zeros((nw, ng), wp.vec3d)
        # the CPU's scratch of `common.group_sum` and `group_or`: thread g's part of grain i's contact
        # force and torque, of its fiber candidates' bits, at [w, g, i] (CUDA sums by warp shuffles:
        # one unused element there)
        cpu = not wp.get_device(dev).is_cuda
        self.lane_f = zeros((nw, m.slot_threads, ng) if cpu else (1, 1, 1), wp.vec3d)
        self.lane_bits = zeros((nw, m.slot_threads, ng) if cpu else (1, 1, 1), wp.int32)
        self.fc_seg = arr(np.full((nw, ng, MAX_FIBER_CONTACTS), -1, np.int32), wp.int32)
        self.fc_hist = zeros((nw, ng, MAX_FIBER_CONTACTS), wp.float64)
        self.wall_hist = zeros((nw, ng, 2), wp.float64)
        self.self_hist = zeros((nw, ns, ns), wp.float64)
        # the fiber items of the self-contact pairs that may touch before the next build (derived:
        # every pair after a load, `DERIVED`), which the fiber's block evaluates with items < n_seg
        self.self_cand = zeros((nw, m.n_fiber_items), wp.int32)
        self.self_count = zeros(nw, wp.int32)
        self.cell_count = zeros((nw, m.ny, m.nx), wp.int32)
        self.cell_items = zeros((nw, m.ny, m.nx, CELL_CAPACITY), wp.int32)
        self.grain_x_build = zeros((nw, ng), wp.vec2d)
        self.node_x_build = zeros((nw, nn), wp.vec2d)
        # rebuild[0]: some world's lists are due; rebuild[1 + w]: world w's (built before its first step)
        self.rebuild = arr(np.ones(nw + 1, np.int32), wp.int32)
        self.rebuild_any = self.rebuild[0:1]  # the condition of the collider's conditional launch
        self.due = zeros(nw, wp.int32)  # per world: 1 if the collider rebuilds its lists now (`collision.mark_due`)
        # per world: threads (blocks on CUDA) done with the grains' part of the step; steps of the launch
        # whose grains and wall, whose grain-fiber forces are written (`common.last_to_arrive`, `post_step`)
        self.barrier = zeros((nw, 3), wp.int32)
        self.overflow = zeros(nw, wp.int32)  # per world: the OVERFLOW_* bits of what went wrong
        self.floor_acc = zeros((nw, ng), wp.float64)  # per grain, summed on the host when read
        self.seg_acc = zeros((nw, ns), wp.vec2d)

    @property
    def grain_x(self) -> wp.array:
        """Grain positions (d), current buffer."""
        return self.grain_x_buf[self.parity]

    @property
    def grain_v(self) -> wp.array:
        """Grain velocities (sqrt(g d)), current buffer."""
        return self.grain_v_buf[self.parity]

    @property
    def grain_w(self) -> wp.array:
        """Grain angular velocities (sqrt(g / d)), current buffer."""
        return self.grain_w_buf[self.parity]

    def swap(self, steps: int = 1) -> None:
        """After `steps` steps: the buffer the last one wrote becomes the current one."""
        self.parity ^= steps & 1

    # how each STATE array's axes after the world are cut to one world's own counts
    GRAIN_AXES = ("grain_x", "grain_v", "grain_w", "nbr", "nbr_hist", "nbr_count", "seg_cand", "seg_count", "fc_seg",
                  "fc_hist", "wall_hist", "grain_x_build", "floor_acc")
    NODE_AXES = ("node_x", "node_v", "node_f", "node_f_ext", "node_x_build")

    def _world_index(self, key: str, w: int) -> tuple:
        """Index of world w's own part of array `key` (without its padding), keeping a world axis of 1."""
        ng, nn = int(self.m.grain_counts[w]), int(self.m.node_counts[w])
        if key == "rebuild":
            return (slice(1 + w, 2 + w),)
        if key in self.GRAIN_AXES:
            return slice(w, w + 1), slice(0, ng)
        if key in self.NODE_AXES:
            return slice(w, w + 1), slice(0, nn)
        if key == "seg_acc":
            return slice(w, w + 1), slice(0, nn - 1)
        if key == "self_hist":
            return slice(w, w + 1), slice(0, nn - 1), slice(0, nn - 1)
        return (slice(w, w + 1),)

    def _reorder(self, arrays: dict[str, np.ndarray], w: int, at: int, to_slots: bool) -> None:
        """In place: world w's grains in `arrays` (STATE arrays, the world at index `at` of their
        first axis, its first n grains along the second: all the batch's or its own) from the
        device's slots to the scenes' order, or back with to_slots; the lists' entries as well."""
        m = self.m
        if not m.reordered:
            return
        n = arrays["grain_x"].shape[1]
        rows, ids = (m.grain_at, m.slot_of) if to_slots else (m.slot_of, m.grain_at)
        rows, ids = rows[w, :n], ids[w, :n]
        for k in self.GRAIN_AXES:
            arrays[k][at] = arrays[k][at][rows]
        listed = arrays["nbr"][at]
        arrays["nbr"][at] = np.where(listed >= 0, ids[np.maximum(listed, 0)], -1)

    # the STATE arrays whose device layout is [w, slot, grain] and host layout [w, grain, slot]
    LISTS = ("nbr", "nbr_hist")

    def _host(self, key: str, a: np.ndarray) -> np.ndarray:
        """STATE array `key` as read from the device, in the host's layout (a view)."""
        return np.swapaxes(a, 1, 2) if key in self.LISTS else a

    def state(self) -> dict[str, np.ndarray]:
        """Every array needed to continue the batch exactly (plain numpy, float64 / int32), the
        grains in the scenes' order."""
        out = {k: self._host(k, getattr(self, k).numpy()).copy() for k in self.STATE}
        for w in range(self.m.nworld):
            self._reorder(out, w, w, to_slots=False)
        return out

    def states(self, worlds: list[int], full: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
        """Each world's part of `full` (the STATE arrays as read from the device, at least these
        worlds' parts of them: `Simulation.stage`) in the layout of a lone run (a world axis of 1,
        no padding, the grains in its scene's order), which is what a run file's checkpoint holds."""
        out = []
        for w in worlds:
            s = {k: self._host(k, full[k])[self._world_index(k, w)].copy() for k in self.STATE}
            self._reorder(s, w, 0, to_slots=False)
            out.append(s)
        return out

    # arrays derived from STATE ones: the grains at the fiber, from seg_count (`list_fiber_grains`);
    # the self-contact candidates, until the next build every pair (`list_every_self_pair`)
    DERIVED = ("fiber_grains", "fiber_grain_count", "self_cand", "self_count")

    def list_fiber_grains(self) -> None:
        """The grains at the fiber (those with segment candidates) of every world, in slot order, as
        the collider lists them on the CPU: after seg_count was loaded from the host."""
        counts = self.seg_count.numpy()
        grains = np.zeros(counts.shape, np.int32)
        n = np.zeros(len(counts), np.int32)
        for w, row in enumerate(counts):
            at = np.flatnonzero(row > 0)
            grains[w, :len(at)] = at
            n[w] = len(at)
        self.fiber_grains.assign(grains)
        self.fiber_grain_count.assign(n)

    def list_every_self_pair(self) -> None:
        """Every self-contact pair of each world as a candidate (the fiber items n_seg ..
        fiber_items(n_seg) - 1), in item order: after a load, which holds no list of them; the
        step then evaluates them all, as if each may touch, until the collider lists them."""
        cand = np.zeros(self.self_cand.shape, np.int32)
        n = np.zeros(self.m.nworld, np.int32)
        for w, nodes in enumerate(self.m.node_counts):
            n_seg = max(int(nodes) - 1, 0)
            items = np.arange(n_seg, fiber_items(n_seg), dtype=np.int32)
            cand[w, :len(items)] = items
            n[w] = len(items)
        self.self_cand.assign(cand)
        self.self_count.assign(n)

    def copy_world(self, src: int, dst: int) -> None:
        """World dst takes world src's whole state, copied on the device (two worlds of one size
        and grain order: their padding copied as well)."""
        for k in self.STATE + self.DERIVED:
            a = getattr(self, k)
            if k == "rebuild":  # [0]: some world's lists are due a rebuild
                flags = a.numpy().copy()
                flags[1 + dst] = flags[1 + src]
                flags[0] |= flags[1 + dst]
                a.assign(flags)
                continue
            n = a.size // a.shape[0]
            wp.copy(a, a, dest_offset=dst * n, src_offset=src * n, count=n)

    def load_state(self, arrays: dict[str, np.ndarray], world: int | None = None) -> None:
        """Load `state()`'s arrays: the whole batch's, or one world's (a lone run's layout)."""
        if self.m.reordered:  # a copy, laid out as on the device
            arrays = {k: np.array(arrays[k]) for k in self.STATE}
            for w in range(self.m.nworld) if world is None else [world]:
                self._reorder(arrays, w, w if world is None else 0, to_slots=True)
        for k in self.STATE:
            a = getattr(self, k)
            if world is None:
                a.assign(np.ascontiguousarray(self._host(k, np.asarray(arrays[k]))))
                continue
            full = a.numpy().copy()
            self._host(k, full)[self._world_index(k, world)] = arrays[k]
            if k == "rebuild":
                full[0] = full[0] | full[1 + world]
            a.assign(full)
        self.list_fiber_grains()
        self.list_every_self_pair()
