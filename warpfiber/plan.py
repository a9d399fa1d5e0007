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

from .config import Config
from .kernels.common import check_interval
from .model import Physics
from .prepare import prep_dt
from .scene import choose_dt, driven_node, fiber_constants, physics_from_config


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """One run, resolved: time steps (sqrt(d/g)), fiber constants, the phases' physics and the
    drag's output schedule (steps of dt)."""

    cfg: Config
    dt: float  # the drag's time step
    critical_dt: float  # critical step of the stiffest spring of the drag
    prep_dt: float  # the preparation's time step (fiber held rigid)
    fiber: dict  # `scene.fiber_constants`: E_f, n_seg, rest_length, k_axial, k_bend, radius, node_mass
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
        return physics_from_config(self.cfg, self.dt)

    def prep_physics(self) -> Physics:
        """The preparation's constants: prep_dt and Cundall local damping prep.local_damping."""
        return physics_from_config(self.cfg, self.prep_dt, local_damping=self.cfg.prep.local_damping)

    def batch_key(self) -> tuple:
        """What runs that batch well share: the bed's size (the arrays are sized for the largest
        world), the time steps and list-check intervals (the batch steps until its slowest run is
        done, and checks the lists whenever one of its worlds does)."""
        skin = self.cfg.contact.skin
        return (self.cfg.bed.length, self.cfg.bed.height, self.prep_dt, self.dt, check_interval(self.prep_dt, skin),
                check_interval(self.dt, skin))


def plan_run(cfg: Config) -> RunPlan:
    """Resolve a config (validated) into its run plan. Raises ValueError naming time.dt when a
    fixed dt exceeds the critical step."""
    dt, critical = choose_dt(cfg)
    v = cfg.drag.velocity
    sps = max(1, int(round(cfg.output.sample_every / (v * dt))))
    sample_disp = sps * v * dt
    return RunPlan(
        cfg=cfg, dt=dt, critical_dt=critical, prep_dt=prep_dt(cfg), fiber=fiber_constants(cfg),
        driven_node=driven_node(cfg), steps_per_sample=sps,
        n_samples=int(math.ceil(cfg.drag.distance / sample_disp - 1e-9)),
        snapshot_every=max(1, int(round(cfg.output.snapshot_every / sample_disp))),
        checkpoint_every=max(1, int(round(cfg.output.checkpoint_every / sample_disp))),
        relax_steps=max(1, int(round(cfg.prep.check_every / prep_dt(cfg)))),
    )
