"""The run plan: a config resolved once, at the top, into what a run needs (SPEC §2-3).

    from warpfiber.config import load_config
    from warpfiber.plan import plan_run
    plan = plan_run(load_config("configs/quick.toml"))
    plan.dt, plan.critical_dt, plan.steps_per_sample, plan.drag_physics()

Everything derived from the config that the preparation, the drag, the recorder and the batch
need is computed here and nowhere else: the time steps (of the preparation and of the drag, and
the critical step), the fiber's constants, the physics of each phase, the drag's output schedule
in steps. A batch of runs is a list of plans (`batch_key` says which plans batch well).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from .config import MAX_FIBER_SUBSTEPS, Config
from .kernels.common import check_interval
from .model import Physics
from .scene import FiberConstants, driven_node, fiber_constants, physics_from_config


# ---- time steps --------------------------------------------------------------------------------
def damped_critical_step(k: float, m_eff: float, cfg: Config) -> float:
    """Largest stable step of symplectic Euler on the contact spring k with its normal dashpot,
    mass m_eff: (2/omega) (sqrt(1 + zeta^2) - zeta), omega = sqrt(k / m_eff), zeta =
    contact.damping_ratio, or c_n / (2 sqrt(k m_eff)) for an absolute c_n = contact.gamma
    (the update matrix of x'' = -omega^2 x - 2 zeta omega x' has trace 2 - a^2 - 2 zeta a and
    determinant 1 - 2 zeta a, a = omega dt: an eigenvalue reaches -1 at a^2 + 4 zeta a = 4)."""
    c = cfg.contact
    zeta = c.damping_ratio if c.gamma is None else c.gamma / (2.0 * math.sqrt(k * m_eff))
    return 2.0 * math.sqrt(m_eff / k) * (math.sqrt(1.0 + zeta * zeta) - zeta)


def _count_below(band: list[list[float]], mass: np.ndarray, sigma: float) -> int:
    """Eigenvalues of K x = lambda M x below sigma (K symmetric banded, band[k][i] = K[i, i + k];
    M = diag(mass) > 0): the negative pivots of the LDL^T factorisation of K - sigma M (Sylvester's
    law of inertia), in plain floating point, in a fixed order (the same on every machine)."""
    n, b = len(mass), len(band) - 1
    d = [0.0] * n
    low = [[0.0] * (b + 1) for _ in range(n)]  # low[i][k] = L[i, i - k]
    neg = 0
    for i in range(n):
        for k in range(b, 0, -1):  # L[i, j] for j = i - k, ..., i - 1
            j = i - k
            if j < 0:
                continue
            v = band[k][j]
            for q in range(1, b - k + 1):  # - sum over m < j of L[i, m] L[j, m] d[m]
                m = j - q
                if m >= 0:
                    v -= low[i][k + q] * low[j][q] * d[m]
            low[i][k] = v / d[j]
        v = band[0][i] - sigma * float(mass[i])
        for k in range(1, b + 1):
            if i - k >= 0:
                v -= low[i][k] * low[i][k] * d[i - k]
        d[i] = v if v != 0.0 else -1e-300
        neg += d[i] < 0.0
    return neg


def largest_eigenvalue(band: list[list[float]], mass: np.ndarray) -> float:
    """The largest lambda of K x = lambda M x (`_count_below`) by bisection to the last bit,
    between 0 and the Gershgorin bound of M^-1 K."""
    n = len(mass)
    hi = max(sum(abs(band[abs(k)][min(i, i + k)]) for k in range(-len(band) + 1, len(band)) if 0 <= i + k < n)
             / float(mass[i]) for i in range(n))
    lo = 0.0
    while True:
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            return hi
        if _count_below(band, mass, mid) == n:
            hi = mid
        else:
            lo = mid


def chain_critical_step(fc: FiberConstants) -> float:
    """Critical step 2/omega_max of the fiber's linearised free chain: the axial springs
    (k_a (u_{j+1} - u_j)^2 / 2 each) and the bending springs on the transverse displacements
    (theta_j ~ (u_{j+1} - 2 u_j + u_{j-1}) / l_f, k_b theta_j^2 / 2 each), each with the node
    masses; the stiffer of the two. Exact integer stencils times the constants, and a bisection
    in plain floating point: the same on every machine."""
    n = len(fc.node_mass)
    if n < 2 or (fc.k_axial <= 0 and fc.k_bend <= 0):
        return math.inf
    # D1^T D1 and D2^T D2 of the difference operators, as bands (diagonal, first, second off-diagonal)
    axial = [[(1.0 if i in (0, n - 1) else 2.0) for i in range(n)], [-1.0] * (n - 1)]
    edge = [1.0, 5.0] + [6.0] * (n - 4) + [5.0, 1.0] if n >= 4 else None
    if n == 2:
        omega2 = largest_eigenvalue([[fc.k_axial * v for v in row] for row in axial], fc.node_mass)
        return 2.0 / math.sqrt(omega2)
    if n == 3:
        bend = [[1.0, 4.0, 1.0], [-2.0, -2.0], [1.0]]
    else:
        bend = [edge, [-2.0] + [-4.0] * (n - 3) + [-2.0], [1.0] * (n - 2)]
    scale_b = fc.k_bend / (fc.rest_length * fc.rest_length)
    omega2 = max(largest_eigenvalue([[fc.k_axial * v for v in row] for row in axial], fc.node_mass),
                 largest_eigenvalue([[scale_b * v for v in row] for row in bend], fc.node_mass))
    return 2.0 / math.sqrt(omega2)


def critical_steps(cfg: Config, fiber_substeps: int | None = None) -> dict[str, float]:
    """Critical time steps of the stiffest springs present: the damped limit
    `damped_critical_step` of each contact spring with its smallest m_eff (smallest grains, the
    lightest fiber node), 2/omega_max of the fiber's undamped axial and bending springs times
    the chain's sub-steps n (they step at dt / n): fiber_substeps, else time.fiber_substeps as
    `time_steps` resolves it."""
    if fiber_substeps is None:
        n = cfg.time.fiber_substeps
        fiber_substeps = time_steps(cfg).fiber_substeps if n == "auto" else n
    e = cfg.contact.young
    r = 0.5 * (1.0 - cfg.bed.polydispersity)
    m = cfg.bed.density * 4.0 / 3.0 * math.pi * r * r * r
    fc = fiber_constants(cfg)
    out = {
        "grain-grain": damped_critical_step(e * r, 0.5 * m, cfg),
        "grain-wall": damped_critical_step(2.0 * e * r, m, cfg),
    }
    rf = fc.radius
    k_gf = 2.0 * e * r * rf / (r + rf)
    m_end = float(fc.node_mass.min())
    out["grain-fiber"] = damped_critical_step(k_gf, m * m_end / (m + m_end), cfg)
    if cfg.fiber.kind == "fiber" and not cfg.fiber.rigid:
        out["fiber"] = fiber_substeps * chain_critical_step(fc)  # its springs' own step is dt / n
        out["fiber-fiber"] = damped_critical_step(e * rf, 0.5 * m_end, cfg)
    return out


@dataclasses.dataclass(frozen=True)
class TimeSteps:
    """The time steps of a run (sqrt(d/g))."""

    dt: float  # the drag's
    critical: float  # the critical step of the stiffest spring of the drag
    stiffest: str  # which spring that is (`critical_steps`' key)
    prep: float  # the preparation's
    fiber_substeps: int = 1  # the fiber's chain stepped that many times a step


def time_steps(cfg: Config) -> TimeSteps:
    """The one place a run's time steps are decided. The drag: time.dt, or time.safety x the
    smallest critical step (`critical_steps`, damped) for dt = "auto"; a fixed dt above it is
    refused (ValueError naming time.dt). The preparation: time.safety x the smallest critical step
    of the grain contacts (the fiber is held rigid then, kinematic with infinite mass, so neither
    its springs nor its light end nodes count: a grain against it is softer than against another
    grain). A fixed dt above time.safety x the fiber's own critical step (its axial and bending
    springs, n times longer with time.fiber_substeps = n) is warned about: there a stiff fiber's
    drag and lift come out ~8 % low at 0.2, and they converge from 0.1 of it down
    (docs/timestep.md, "A stiff fiber's own step", "The chain sub-stepped"). time.fiber_substeps =
    "auto": the fewest sub-steps n (at most MAX_FIBER_SUBSTEPS) with dt / n <= time.safety x the
    chain's critical step, dt = "auto" then taken from the other springs alone."""
    n = cfg.time.fiber_substeps
    if n == "auto":
        single = critical_steps(cfg, 1)
        dt = cfg.time.dt
        if dt == "auto":
            dt = cfg.time.safety * min(v for k, v in single.items() if k != "fiber")
        n = 1 if "fiber" not in single else min(
            MAX_FIBER_SUBSTEPS, max(1, math.ceil(dt / (cfg.time.safety * single["fiber"]) - 1e-9)))
    steps = critical_steps(cfg, n)
    stiffest = min(steps, key=steps.get)
    crit = steps[stiffest]
    prep = cfg.time.safety * min(steps["grain-grain"], steps["grain-wall"])
    if cfg.time.dt == "auto":
        return TimeSteps(cfg.time.safety * crit, crit, stiffest, prep, n)
    if cfg.time.dt > crit:
        raise ValueError(
            f"time.dt: {cfg.time.dt:g} is above the critical time step {crit:.3g} of the stiffest spring "
            f"({stiffest}, its damping included); use a smaller dt or dt = \"auto\"")
    if "fiber" in steps and cfg.time.dt > cfg.time.safety * steps["fiber"]:  # warned here: once a process
        warnings.warn(f"time.dt = {cfg.time.dt:g} is {cfg.time.dt / steps['fiber']:.2f} of the fiber's critical step "
                      f"(its axial and bending springs), above time.safety = {cfg.time.safety:g}: a stiff fiber's "
                      "forces come out low there: a smaller dt or time.fiber_substeps (docs/timestep.md)")
    return TimeSteps(float(cfg.time.dt), crit, stiffest, prep, n)


# ---- the plan ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """One run, resolved: time steps (sqrt(d/g)), fiber constants, the phases' physics and the
    drag's output schedule (steps of dt)."""

    cfg: Config
    dt: float  # the drag's time step
    critical_dt: float  # critical step of the stiffest spring of the drag
    prep_dt: float  # the preparation's time step (fiber held rigid)
    fiber_substeps: int  # the fiber's chain stepped that many times a step (time.fiber_substeps, resolved)
    fiber: FiberConstants
    driven_node: int
    steps_per_sample: int  # steps of one output interval (sample_every of displacement)
    n_samples: int
    snapshot_every: int  # samples between bed snapshots
    checkpoint_every: int  # samples between checkpoints
    relax_steps: int  # steps between two relaxation checks (prep.check_every at prep_dt)

    @property
    def sample_disp(self) -> float:
        """Displacement of the drive in one output interval (d)."""
        return self.steps_per_sample * self.cfg.drag.velocity * self.dt

    def displacement(self, sample: int) -> float:
        return sample * self.sample_disp

    def drag_physics(self) -> Physics:
        """The drag's constants: dt, no local damping."""
        return physics_from_config(self.cfg, self.dt, fiber_substeps=self.fiber_substeps)

    def prep_physics(self) -> Physics:
        """The preparation's constants: prep_dt and Cundall local damping prep.local_damping."""
        return physics_from_config(self.cfg, self.prep_dt, local_damping=self.cfg.prep.local_damping,
                                   fiber_substeps=self.fiber_substeps)

    def batch_key(self) -> tuple:
        """What runs that batch well share: the bed's size (the arrays are sized for the largest
        world), the time steps and list-check intervals (the batch steps until its slowest run is
        done, and checks the lists whenever one of its worlds does)."""
        skin = self.cfg.contact.skin
        return (self.cfg.bed.length, self.cfg.bed.height, self.prep_dt, self.dt, check_interval(self.prep_dt, skin),
                check_interval(self.dt, skin))


def relax_steps(cfg: Config, dt: float) -> int:
    """Steps between two relaxation checks: prep.check_every of time at the step dt."""
    return max(1, int(round(cfg.prep.check_every / dt)))


def plan_run(cfg: Config) -> RunPlan:
    """Resolve a config (validated) into its run plan. Raises ValueError naming time.dt when a
    fixed dt exceeds the critical step."""
    ts = time_steps(cfg)
    dt = ts.dt
    v = cfg.drag.velocity
    sps = max(1, int(round(cfg.output.sample_every / (v * dt))))
    sample_disp = sps * v * dt
    return RunPlan(
        cfg=cfg, dt=dt, critical_dt=ts.critical, prep_dt=ts.prep, fiber_substeps=ts.fiber_substeps,
        fiber=fiber_constants(cfg),
        driven_node=driven_node(cfg), steps_per_sample=sps,
        n_samples=int(math.ceil(cfg.drag.distance / sample_disp - 1e-9)),
        snapshot_every=max(1, int(round(cfg.output.snapshot_every / sample_disp))),
        checkpoint_every=max(1, int(round(cfg.output.checkpoint_every / sample_disp))),
        relax_steps=relax_steps(cfg, ts.prep),
    )
