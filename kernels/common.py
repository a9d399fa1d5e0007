"""Shared types and device functions: per-world parameters, periodic geometry, the contact law,
and the few lines of thread cooperation the one-launch step needs.

Nothing here is a kernel, so this module is never compiled on its own: its functions are
compiled into the two modules with kernels (collision, step) through the stage modules
(contact, fiber, integrate) that use them.
Units are the dimensionless ones of SPEC §1 (length d, mass m, time sqrt(d/g)).
"""

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no init banner or module-load lines on the terminal of a run

ZERO = wp.constant(wp.float64(0.0))
HALF = wp.constant(wp.float64(0.5))
ONE = wp.constant(wp.float64(1.0))
TWO = wp.constant(wp.float64(2.0))

# Capacities of the fixed-width tables (per grain or per cell). Overflow sets a flag the driver checks.
MAX_NEIGHBOURS = 16  # grain-grain Verlet candidates per grain
MAX_SEGMENTS = 12  # fiber-segment Verlet candidates per grain
MAX_FIBER_CONTACTS = 4  # simultaneous grain-fiber contacts (tangential history slots) per grain
CELL_CAPACITY = 8  # grains per cell of the binning grid
MAX_BLOCK_DIM = 256  # CUDA threads per block at most (the step kernel's launch bound)

vec16i = wp.types.vector(length=MAX_NEIGHBOURS, dtype=wp.int32)
vec4i = wp.types.vector(length=MAX_FIBER_CONTACTS, dtype=wp.int32)
vec4d = wp.types.vector(length=MAX_FIBER_CONTACTS, dtype=wp.float64)

# overflow flag bits
OVERFLOW_CELL = wp.constant(1)
OVERFLOW_NEIGHBOURS = wp.constant(2)
OVERFLOW_SEGMENTS = wp.constant(4)
OVERFLOW_FIBER_CONTACTS = wp.constant(8)
OVERFLOW_STALE = wp.constant(16)
OVERFLOW_BARRIER = wp.constant(32)

# A list rebuild is due once something moved REBUILD_FRACTION x skin since the last build (skin / 2
# would make a list miss a contact; detected anyway). The lists are checked every `check_interval`
# steps: a body at CHECK_SPEED (sqrt(g d); free fall from 50 d) covers less than the margin
# (1/2 - REBUILD_FRACTION) skin between two checks. The intervals divide the driver's 200-step chunk;
# on CUDA one launch can hold the steps of an interval (`post_step`, `await_step`), so longer is faster.
REBUILD_FRACTION = wp.constant(wp.float64(0.4))
CHECK_SPEED = 10.0
CHECK_INTERVALS = (1, 2, 4, 5, 8, 10, 20, 25, 40, 50, 100, 200)
CHECK_PERIOD = 200  # every interval divides it: the checks of a batch repeat with this period


def check_interval(dt: float, skin: float) -> int:
    """Steps between two rebuild checks at time step dt (sqrt(d/g)) and skin (d)."""
    reach = (0.5 - float(REBUILD_FRACTION)) * skin / (CHECK_SPEED * dt)
    return max(n for n in CHECK_INTERVALS if n == 1 or n <= reach)


@wp.struct
class Params:
    """Physical and numerical constants of one world (dimensionless units)."""

    box_length: wp.float64  # L_x, period along x
    cell_width: wp.float64  # binning cell width = L_x / nx >= 2 r_max + skin
    skin: wp.float64  # Verlet skin
    dt: wp.float64  # time step
    gravity: wp.vec2d  # acceleration of gravity (0, -g) (tests may tilt it)
    young: wp.float64  # E_c, contact modulus: k_n = 2 E_c r_i r_j / (r_i + r_j)
    kt_ratio: wp.float64  # k_t / k_n
    damping_ratio: wp.float64  # zeta: c_n = 2 zeta sqrt(k_n m_eff)
    gamma: wp.float64  # absolute c_n when >= 0 (overrides damping_ratio)
    mu_grain: wp.float64  # grain-grain and grain-wall friction
    mu_fiber: wp.float64  # grain-fiber and fiber-fiber friction
    local_damping: wp.float64  # Cundall local damping (preparation only, 0 during the drag)
    fiber_radius: wp.float64  # r_f = d_f / 2 (disk: D / 2)
    k_axial: wp.float64  # E_f A_f / l_f
    k_bend: wp.float64  # E_f I_f / l_f
    rest_length: wp.float64  # l_f
    top_pressure: wp.float64  # P_top (0 = free surface, no top wall)
    wall_mass: wp.float64  # mass of the top wall
    fiber_substeps: int  # steps of the fiber's chain springs within one time step (1: none)


@wp.struct
class Grain:
    """Grain i's own state at the start of the step, with what its update and its fiber contacts
    read of it, loaded once before its contacts (`load_grain`): loads after the contacts' stores
    and atomics, which the compiler cannot move ahead of them, would wait at the end of every
    grain's step."""

    x: wp.vec2d  # position (d)
    v: wp.vec2d  # velocity (sqrt(g d))
    w: wp.float64  # angular velocity (sqrt(g / d))
    r: wp.float64  # radius (d)
    m_inv: wp.float64  # 1 / mass (1 / m)
    i_inv: wp.float64  # 1 / moment of inertia
    x_build: wp.vec2d  # position at the last list build
    n_seg: int  # fiber-segment candidates
    fc0: int  # segment of its first fiber contact of the step before (-1: none)


@wp.func
def load_grain(
    grain_x: wp.array2d(dtype=wp.vec2d),
    grain_v: wp.array2d(dtype=wp.vec2d),
    grain_w: wp.array2d(dtype=wp.float64),
    grain_rm: wp.array2d(dtype=wp.vec2d),
    grain_inv_inertia: wp.array2d(dtype=wp.float64),
    grain_x_build: wp.array2d(dtype=wp.vec2d),
    seg_count: wp.array2d(dtype=wp.int32),
    fc_seg: wp.array3d(dtype=wp.int32),
    w: int,
    i: int,
):
    """Grain i of world w (`Grain`), from the state buffers read this step."""
    g = Grain()
    g.x = grain_x[w, i]
    g.v = grain_v[w, i]
    g.w = grain_w[w, i]
    rm = grain_rm[w, i]
    g.r = rm[0]
    g.m_inv = rm[1]
    g.i_inv = grain_inv_inertia[w, i]
    g.x_build = grain_x_build[w, i]
    g.n_seg = seg_count[w, i]
    g.fc0 = fc_seg[w, i, 0]
    return g


@wp.func
def min_image(dx: wp.vec2d, box_length: wp.float64):
    """Minimum-image separation along the periodic x axis."""
    return wp.vec2d(dx[0] - box_length * wp.round(dx[0] / box_length), dx[1])


@wp.func
def perp(v: wp.vec2d):
    """v rotated by +90 degrees (z cross v)."""
    return wp.vec2d(-v[1], v[0])


@wp.func
def cross2(a: wp.vec2d, b: wp.vec2d):
    """z component of a x b."""
    return a[0] * b[1] - a[1] * b[0]


@wp.func
def segment_param(p: wp.vec2d, p0: wp.vec2d, p1: wp.vec2d, box_length: wp.float64):
    """Unclamped parameter of the projection of p on the line p0 + t (p1 - p0); 0 for a point segment."""
    seg = p1 - p0
    l2 = wp.dot(seg, seg)
    t = ZERO
    if l2 > ZERO:
        t = wp.dot(min_image(p - p0, box_length), seg) / l2
    return t


@wp.func
def closest_on_segment(p: wp.vec2d, p0: wp.vec2d, p1: wp.vec2d, box_length: wp.float64):
    """(t in [0, 1], squared distance) of the point of segment p0-p1 closest to p (minimum image)."""
    t = wp.clamp(segment_param(p, p0, p1, box_length), ZERO, ONE)
    d = min_image(p - (p0 + (p1 - p0) * t), box_length)
    return wp.vec2d(t, wp.dot(d, d))


@wp.func
def fiber_owns(
    nodes: wp.array2d(dtype=wp.vec2d), world: int, s: int, n_seg: int, t: wp.float64, p: wp.vec2d, box_length: wp.float64
):
    """Whether segment s owns the contact of point p with the fiber (clamped parameter t).

    A closest point clamped at a junction node also lies on the neighbouring segment, so the
    contact is kept once: at t = 0 the previous segment owns it; at t = 1 the next segment owns it
    if p projects inside it (otherwise both clamp at the node and this segment keeps it).
    """
    owns = True
    if t <= ZERO and s > 0:
        owns = False
    if t >= ONE and s < n_seg - 1:
        if segment_param(p, nodes[world, s + 1], nodes[world, s + 2], box_length) > ZERO:
            owns = False
    return owns


@wp.func
def normal_damping(prm: Params, kn: wp.float64, m_eff: wp.float64):
    """Normal dashpot coefficient c_n: absolute gamma, or 2 zeta sqrt(k_n m_eff)."""
    cn = prm.gamma
    if cn < ZERO:
        cn = TWO * prm.damping_ratio * wp.sqrt(kn * m_eff)
    return cn


@wp.func
def contact_law(
    delta: wp.float64,
    vn: wp.float64,
    vt: wp.float64,
    kn: wp.float64,
    cn: wp.float64,
    kt: wp.float64,
    mu: wp.float64,
    hist: wp.float64,
    dt: wp.float64,
):
    """Linear spring-dashpot normal force and Cundall-Strack tangential spring with Coulomb cap.

    delta: overlap (> 0), vn: normal relative velocity (d delta/dt = -vn), vt: tangential
    relative velocity at the contact point, hist: elastic tangential displacement.
    Returns (F_n >= 0, F_t, new hist); F_t acts along +t on body a.
    """
    fn = wp.max(kn * delta - cn * vn, ZERO)
    h = hist + vt * dt
    ft = -kt * h
    fmax = mu * fn
    if wp.abs(ft) > fmax:
        ft = wp.sign(ft) * fmax
        h = -ft / kt
    return wp.vec3d(fn, ft, h)


@wp.func
def node_inv_mass_at(inv_mass: wp.array2d(dtype=wp.float64), world: int, s: int, t: wp.float64):
    """Effective inverse mass of segment s at parameter t, (1 - t)^2 / m_0 + t^2 / m_1 (0 where the
    nodes are kinematic): a force F shared (1 - t, t) between the two point-mass nodes
    (`scatter_to_segment`) accelerates the point at t by F ((1 - t)^2 / m_0 + t^2 / m_1)."""
    u = ONE - t
    return u * u * inv_mass[world, s] + t * t * inv_mass[world, s + 1]


@wp.func
def segment_spin(x0: wp.vec2d, x1: wp.vec2d, v0: wp.vec2d, v1: wp.vec2d):
    """Angular velocity of the segment x0-x1 (0 for a point segment)."""
    seg = x1 - x0
    l2 = wp.dot(seg, seg)
    w = ZERO
    if l2 > ZERO:
        w = cross2(seg, v1 - v0) / l2
    return w


@wp.func
def scatter_to_segment(
    forces: wp.array2d(dtype=wp.vec2d),
    world: int,
    s: int,
    t: wp.float64,
    f: wp.vec2d,
    moment: wp.float64,
    x0: wp.vec2d,
    x1: wp.vec2d,
):
    """Add force f at parameter t of segment s to its nodes as (1 - t, t), and a moment about the
    axis as a couple of forces perpendicular to the segment."""
    seg = x1 - x0
    l2 = wp.dot(seg, seg)
    fc = wp.vec2d(ZERO, ZERO)
    if l2 > ZERO:
        fc = perp(seg) * (moment / l2)
    wp.atomic_add(forces, world, s, f * (ONE - t) - fc)
    wp.atomic_add(forces, world, s + 1, f * t + fc)


# ---- thread cooperation within one launch (CUDA code in the snippets; the CPU runs a launch's
# threads one after the other in index order, which is what the CPU branches rely on) ----------
GROUP_SUM = """
#if defined(__CUDA_ARCH__)
unsigned mask = ((1u << threads) - 1u) << ((threadIdx.x & 31u) & ~(unsigned)(threads - 1));
for (int o = threads >> 1; o > 0; o >>= 1)
    for (int c = 0; c < 3; ++c)
        f[c] = f[c] + __shfl_xor_sync(mask, f[c], o);
return f;
#else
*wp::address(lanes, w, g, i) = f;
if (g < threads - 1) return f;
wp::vec_t<3, wp::float64> s[16];
for (int l = 0; l < threads; ++l) s[l] = *wp::address(lanes, w, l, i);
for (int o = threads >> 1; o > 0; o >>= 1) {
    wp::vec_t<3, wp::float64> t[16];
    for (int l = 0; l < threads; ++l) t[l] = wp::add(s[l], s[l ^ o]);
    for (int l = 0; l < threads; ++l) s[l] = t[l];
}
return s[threads - 1];
#endif
"""


@wp.func_native(GROUP_SUM)
def group_sum(f: wp.vec3d, lanes: wp.array3d(dtype=wp.vec3d), w: int, i: int, g: int, threads: int) -> wp.vec3d:
    """The sum of f over grain i's `threads` threads (a power of two up to 16, consecutive and
    aligned to it, so within one warp), as a butterfly: at offsets threads/2, ..., 1 each thread
    adds the value of the thread whose index differs in that bit. In the last thread of the group
    (on CUDA in every one); every thread of the group calls it. On CUDA by warp shuffles; on the
    CPU, which runs the group's threads one after the other in index order, through
    lanes[w, g, i], the last thread doing the same additions in the same order."""
    ...


GROUP_OR = """
#if defined(__CUDA_ARCH__)
unsigned mask = ((1u << threads) - 1u) << ((threadIdx.x & 31u) & ~(unsigned)(threads - 1));
for (int o = threads >> 1; o > 0; o >>= 1)
    bits |= __shfl_xor_sync(mask, bits, o);
return bits;
#else
*wp::address(lanes, w, g, i) = bits;
if (g < threads - 1) return bits;
int all = 0;
for (int l = 0; l < threads; ++l) all |= *wp::address(lanes, w, l, i);
return all;
#endif
"""


@wp.func_native(GROUP_OR)
def group_or(bits: int, lanes: wp.array3d(dtype=wp.int32), w: int, i: int, g: int, threads: int) -> int:
    """The bitwise or of bits over grain i's `threads` threads, as `group_sum` sums: in the last
    thread (on CUDA in every one, by warp shuffles; on the CPU through lanes[w, g, i]); every
    thread of the group calls it."""
    ...


LAST_TO_ARRIVE = """
#if defined(__CUDA_ARCH__)
__shared__ int last;
int* count = wp::address(barrier, w, 0);  // barrier[w, ARRIVALS]
__syncthreads();
if (threadIdx.x == 0) {
    // acquire and release at GPU scope: the block's stores and atomics (ordered before by the
    // barrier) before the count; for the last block, the other blocks' ones after it
    unsigned int before;
    asm volatile("atom.acq_rel.gpu.global.add.u32 %0, [%1], 1;" : "=r"(before) : "l"(count) : "memory");
    last = before + 1 == (step + 1) * (threads / blockDim.x);  // the count goes on over the launch's steps
    if (last && step + 1 == steps) *count = 0;
}
__syncthreads();
return last;
#else
int* count = wp::address(barrier, w, 0);  // barrier[w, ARRIVALS]
if ((*count)++ < threads - 1) return 0;
*count = 0;
return 1;
#endif
"""


@wp.func_native(LAST_TO_ARRIVE)
def last_to_arrive(barrier: wp.array2d(dtype=wp.int32), w: int, threads: int, step: int, steps: int) -> int:
    """1 in every thread of the block (on the CPU: the thread) that finishes world w's part of
    step `step` of the launch's `steps` last, once all `threads` threads of the world (whole blocks
    of it on CUDA) are done and their stores and atomics visible; 0 elsewhere. Every thread calls
    it once a step, unconditionally. barrier[w, ARRIVALS] counts the arrivals of the launch's steps
    so far (on CUDA (step + 1) x its blocks once step is done: what `await_step` can wait for) and
    is left at 0 after the last."""
    ...


# a thread waits this many clock cycles (~10 s) for another block before it gives up (OVERFLOW_BARRIER)
BARRIER_PATIENCE = 1 << 34
ARRIVALS = wp.constant(0)  # barrier[w, ARRIVALS]: the grains' blocks' arrivals in the launch so far (`last_to_arrive`)
GRAINS_DONE = wp.constant(1)  # barrier[w, GRAINS_DONE]: steps of the launch whose grains and wall are written
FIBER_DONE = wp.constant(2)  # barrier[w, FIBER_DONE]: steps of the launch whose grain-fiber forces are written

POST_STEP = """
#if defined(__CUDA_ARCH__)
int* flag = wp::address(barrier, w, slot);
__syncthreads();  // every thread of the block done with what the flag posts
if (threadIdx.x == 0)
    asm volatile("st.release.gpu.global.u32 [%0], %1;" :: "l"(flag), "r"(value) : "memory");
#endif
return 0;
"""


@wp.func_native(POST_STEP)
def post_step(barrier: wp.array2d(dtype=wp.int32), w: int, slot: int, value: int) -> int:
    """Posts barrier[w, slot] = value (`await_step`) once every thread of the calling block is done
    with what it posts: the steps of one CUDA launch done so far of its part `slot` (GRAINS_DONE,
    by the block that arrived last, `last_to_arrive`; FIBER_DONE, by the fiber's block), or 0, the
    flag's value between launches. Every thread of the block calls it. Nothing on the CPU, whose
    launches hold one step and run the fiber's work before the grains'."""
    ...


AWAIT_STEP = """
#if defined(__CUDA_ARCH__)
int* flag = wp::address(barrier, w, slot);
if (!block || threadIdx.x == 0) {
    int done;
    // relaxed reads while waiting: an acquire read drops the SM's L1, under the other blocks' loads too;
    // the flag first, so that a post already made costs one read
    asm volatile("ld.relaxed.gpu.global.u32 %%0, [%%1];" : "=r"(done) : "l"(flag) : "memory");
    long long start = clock64();
    while (done < target) {
        int bits;
        asm volatile("ld.relaxed.gpu.global.u32 %%0, [%%1];" : "=r"(bits) : "l"(wp::address(overflow, w)) : "memory");
        if (clock64() - start > %dll || (bits & %d)) {  // gave up, or another thread did
            atomicOr(wp::address(overflow, w), %d);
            break;
        }
        asm volatile("ld.relaxed.gpu.global.u32 %%0, [%%1];" : "=r"(done) : "l"(flag) : "memory");
    }
    // an acquire read of the post: what was written before it is seen after it, without the
    // wait of a fence for this thread's own stores and atomics to complete
    asm volatile("ld.acquire.gpu.global.u32 %%0, [%%1];" : "=r"(done) : "l"(flag) : "memory");
}
if (block) __syncthreads();
#endif
return 0;
""" % (BARRIER_PATIENCE, int(OVERFLOW_BARRIER), int(OVERFLOW_BARRIER))


@wp.func_native(AWAIT_STEP)
def await_step(barrier: wp.array2d(dtype=wp.int32), overflow: wp.array(dtype=wp.int32), w: int, slot: int,
               target: int, block: int) -> int:
    """Wait until barrier[w, slot] >= target (`post_step`, or the arrivals' count of
    `last_to_arrive`), and see what was written before it: with
    block 1 every thread of the block (the first one waits), with block 0 the calling thread. A
    grid barrier per world between the steps of one CUDA launch, which needs every block resident
    at once (`Model.multi_step`); a thread that waits longer than BARRIER_PATIENCE cycles stops
    waiting and flags OVERFLOW_BARRIER in overflow[w] (then no thread waits any more). Nothing on the CPU."""
    ...


FRESH = """
#if defined(__CUDA_ARCH__)
int y;
asm volatile("mov.b32 %0, %1;" : "=r"(y) : "r"(x));
return y;
#else
return x;
#endif
"""


@wp.func_native(FRESH)
def fresh(x: int) -> int:
    """x, as a value the CUDA compiler cannot carry over from an earlier step of a launch's loop
    (an opaque copy): what is computed from it is computed again in each step, where a value held
    through the whole loop would take a register of every thread (and spill)."""
    ...


BLOCK_THREAD = """
#if defined(__CUDA_ARCH__)
return wp::vec_t<2, int>(threadIdx.x, blockDim.x);
#else
return wp::vec_t<2, int>(0, 1);
#endif
"""


@wp.func_native(BLOCK_THREAD)
def block_thread() -> wp.vec2i:
    """(this thread's index in its block, threads per block); (0, 1) on the CPU."""
    ...


BLOCK_SYNC = """
#if defined(__CUDA_ARCH__)
__syncthreads();
#endif
return 0;
"""


@wp.func_native(BLOCK_SYNC)
def block_sync() -> int:
    """Wait until every thread of the block is here, their stores before it seen by all (CUDA's
    __syncthreads; every thread of the block calls it). Nothing on the CPU, where `block_thread`
    makes one thread do the block's work."""
    ...
