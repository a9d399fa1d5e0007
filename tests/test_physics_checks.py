"""Physics checks of the time step and of whole small runs (SPEC §2, §5): the damped critical
step against the symplectic-Euler update, and its refusal."""

import math

import numpy as np
import pytest

from warpfiber.config import load_config
from warpfiber.experiment import run
from warpfiber.scene import critical_steps, damped_critical_step
from simkit import make_sim

SOFT = ["contact.young=1e5", "bed.polydispersity=0"]  # grains of d = 1, m = 1: k_wall = 2 E_c r = 1e5


def update_matrix(a, zeta):
    """One symplectic-Euler step of x'' = -x - 2 zeta x' (omega = 1) at a = omega dt, on (x, v):
    v' = v + a (-x - 2 zeta v), x' = x + a v' (the engine's kick, then drift)."""
    return np.array([[1 - a * a, a * (1 - 2 * zeta * a)], [-a, 1 - 2 * zeta * a]])


def spectral_radius(a, zeta):
    return float(np.abs(np.linalg.eigvals(update_matrix(a, zeta))).max())


@pytest.mark.parametrize("zeta", [0.0, 0.1, 0.3, 0.7, 1.2])
def test_damped_critical_step_is_the_spectral_limit(zeta):
    """damped_critical_step x omega is where the update's spectral radius crosses 1: below it
    within 1e-6 of the limit the radius is <= 1, above it > 1 (bisection on the matrix itself;
    at zeta = 0 the radius is exactly 1 below the limit, hence the round-off slack)."""
    cfg = load_config(None, [f"contact.damping_ratio={zeta}"])
    a_c = damped_critical_step(4.0, 1.0, cfg) * 2.0  # k = 4, m = 1: omega = 2
    lo, hi = 0.5 * a_c, 2.0 * a_c
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spectral_radius(mid, zeta) <= 1 + 1e-12 else (lo, mid)
    assert lo == pytest.approx(a_c, rel=1e-6)
    if zeta == 0.3:
        assert a_c / 2 == pytest.approx(0.744, abs=1e-3)  # the 0.744 x 2/omega


def test_damped_critical_step_with_absolute_gamma():
    """With contact.gamma the ratio is zeta = c_n / (2 sqrt(k m_eff)) of each spring."""
    k, m, c = 1e5, 0.3, 20.0
    zeta = c / (2 * math.sqrt(k * m))
    ratio = damped_critical_step(k, m, load_config(None, [f"contact.damping_ratio={zeta}"]))
    assert damped_critical_step(k, m, load_config(None, [f"contact.gamma={c}"])) == pytest.approx(ratio, rel=1e-14)


@pytest.mark.parametrize("damping", ["contact.damping_ratio=0.3", "contact.gamma=50"])
@pytest.mark.parametrize("factor", [0.97, 1.03])
def test_engine_resting_grain_stable_below_the_damped_limit_only(damping, factor):
    """A grain resting on the floor (its only spring: grain-wall, k = 1e5, m = 1), pushed 1e-4 of
    its overlap out of equilibrium and stepped at factor x critical_steps()["grain-wall"]: the
    deviation decays below the limit and grows above it. The update's spectral radius is 0.78
    (1.20) per step at 0.97 (1.03) for zeta = 0.3, 0.91 (1.21) for gamma = 50 (zeta = 0.079):
    in 40 steps a factor < 3e-2 or > 1e3, still inside the contact (no clamp)."""
    cfg = load_config(None, SOFT + [damping])
    dt = factor * critical_steps(cfg)["grain-wall"]
    delta0 = 1.0 / 1e5  # m g / k
    sim = make_sim([[5.0, 0.5 - delta0 * (1 + 1e-4)]], [0.5], dt=dt, young=1e5,
                   damping_ratio=cfg.contact.damping_ratio, gamma=cfg.contact.gamma)
    dev = []
    for _ in range(40):
        sim.step(1)
        dev.append(abs(0.5 - sim.grain_positions()[0, 1] - delta0))
    growth = max(dev[-2:]) / (1e-4 * delta0)
    assert (growth < 3e-2) if factor < 1 else (growth > 1e3)


def test_fixed_dt_between_damped_and_undamped_limit_is_refused(tmp_path):
    """A time.dt the undamped 2 sqrt(m/k) would accept but the damped limit does not is refused,
    naming time.dt, before anything is prepared or written."""
    base = ["bed.length=16", "bed.height=8", "fiber.length=3.5", "fiber.depth=4", "contact.young=1e5"]
    damped = min(critical_steps(load_config(None, base)).values())
    undamped = min(critical_steps(load_config(None, base + ["contact.damping_ratio=0"])).values())
    assert damped < 0.8 * undamped  # ζ = 0.3: 0.744
    dt = 0.5 * (damped + undamped)
    with pytest.raises(ValueError, match=r"time\.dt: .* above the critical time step"):
        run(load_config(None, base + [f"time.dt={dt}"]), out=str(tmp_path / "never.h5"), progress=False)
    assert not (tmp_path / "never.h5").exists()
