"""Refits of the paper's laws to a directory of runs, beside the paper's fitted constants.

One function per law. Each takes the flat run records of `analysis.collect_runs`, selects the
runs the law applies to, fits the paper's form and returns a `LawFit` (coefficients with
standard errors, runs used, chi^2/dof), or a `LawFit` whose `skipped` says why it could not be
fitted (too few runs, no standard errors, no convergence). Lengths in d, forces in m g,
pressure rho g h in m g / d^2, angles in degrees.

Two ways to get the standard errors, chosen by what the runs measure:
- Force laws (Eqs. 3, 4, the disk factor, Figs. A1, A2): every run has the standard error of
  its steady mean force (drag_sem, lift_sem: block averages, SPEC §3), propagated into the
  fitted quantity. Weighted least squares (scipy.optimize.curve_fit, absolute_sigma=True), so
  the errors come from the runs' own uncertainties. Where the scatter about the law exceeds
  those errors (chi^2/dof > 1), the standard errors are scaled by sqrt(chi^2/dof) (the Particle
  Data Group's rule); `method` says so. The block errors understate a run's uncertainty where
  its forces fluctuate more slowly than a block (`sem_check` measures that), and a law may not
  hold at the runs' precision: either shows as chi^2/dof > 1.
- Shape laws (Eqs. 6, 7): lambda and R_g are window means without an error of their own in the
  summary, and their scatter between runs (steady shapes differ with length and seed) is not
  known beforehand. Unweighted least squares, standard errors from a bootstrap over runs
  (resampled with replacement, refitted, standard deviation of the refits; fixed seed, so a
  report is reproducible).
"""
from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import OptimizeWarning, curve_fit
from scipy.stats import chi2 as chi2_dist

from .config import Config
from . import analysis as an

# The paper's fitted constants, one row per law (lengths in d, angles in degrees).
PAPER = {
    "drag_cd": {"Cinf": 3.8, "alpha0": 2.6, "lam_tilde": 2.0},       # Eq. 3, Fig. 2b
    "lift_cl": {"Cl": 2.0},                                          # Eq. 4, Fig. 3
    "lambda_chi": {"alpha_lambda": 0.85, "chi_lambda": 0.17},        # Eq. 6, Fig. 4a
    "rg_chi": {"chi_Rg": 0.13},                                      # Eq. 7, Fig. 4b
    "disk_factor": {"k_disk": 2.1},                                  # Fig. 2b: C_inf / C_inf,disk
    # Fig. 2b's disks as the paper draws them: on Eq. 3 once rescaled by k_disk, so C_inf / 2.1
    # with the fibers' alpha0 and lam_tilde
    "disk_cd": {"Cinf": 3.8 / 2.1, "alpha0": 2.6, "lam_tilde": 2.0},
    "rigid_length": {"Cinf": 0.5, "alpha0": 4.9, "lam_tilde": 4.9},  # Fig. A2b, Eq. 3 in L_f
    "rigid_drag_angle": {"theta_max": 70.0},                         # Fig. A1 text: "around 70"
    "rigid_lift_angle": {"theta_max": 30.0},                         # Fig. A1 text: "approx. 30"
}

TITLES = {
    "drag_cd": "Eq. 3: C_d = C_inf [1 + alpha0 exp(-lambda / lam_tilde)] (flexible fibers)",
    "lift_cl": "Eq. 4: F_l = C_l rho g h lambda^2 / R_g (flexible fibers)",
    "lambda_chi": "Eq. 6: 2 lambda / L_f = 1 - alpha_lambda exp(-chi / chi_lambda)",
    "rg_chi": "Eq. 7: sqrt(12) R_g / L_f = 1 - 0.5 exp(-chi / chi_Rg)",
    "disk_factor": "Fig. 2b: disks follow Eq. 3 with C_inf / k_disk",
    "disk_cd": "Fig. 2b: Eq. 3 fitted to the disks alone (lambda = D, all three coefficients free)",
    "rigid_length": "Fig. A2b: F_d / (rho g h L_f) = Eq. 3 in L_f (rigid, theta = 0, frictional)",
    "rigid_drag_angle": "Fig. A1: angle of maximum drag (rigid, L_f = 20.5)",
    "rigid_lift_angle": "Fig. A1: angle of maximum lift (rigid, L_f = 20.5)",
}

RIGID_ANGLE_LENGTH = 20.5  # the paper's rigid fiber of Fig. A1 [d]
PEAK_NEIGHBOURS = 2  # Fig. A1 peak: a parabola over the largest force's angle and this many on each side
N_BOOTSTRAP = 200  # resamples for the shape laws: their standard error to ~5 % (1/sqrt(2 N))


@dataclass(frozen=True)
class Coefficient:
    """A refitted coefficient with its standard error, beside the paper's value."""
    name: str
    value: float
    stderr: float
    paper: float

    @property
    def deviation_pct(self) -> float:
        return 100.0 * (self.value - self.paper) / self.paper

    @property
    def deviation_sigma(self) -> float:
        return (self.value - self.paper) / self.stderr if self.stderr > 0 else math.nan


@dataclass(frozen=True)
class LawFit:
    """One law refitted to the runs it applies to; `skipped` (a reason) when it could not be."""
    law: str
    coefficients: tuple[Coefficient, ...] = ()
    runs: tuple[str, ...] = ()
    chi2_dof: float = math.nan  # weighted fits only
    method: str = ""
    skipped: str | None = None
    cov: tuple[tuple[float, ...], ...] | None = None  # the coefficients' covariance (fits of several)

    def correlations(self) -> list[tuple[str, str, float]]:
        """(a, b, r): the correlation coefficient of each pair of coefficients ([] for one)."""
        if self.cov is None:
            return []
        c, names = np.array(self.cov), [k.name for k in self.coefficients]
        sd = np.sqrt(np.diag(c))
        return [(names[i], names[j], float(c[i, j] / (sd[i] * sd[j])) if sd[i] * sd[j] > 0 else math.nan)
                for i in range(len(names)) for j in range(i + 1, len(names))]

    def joint_deviation(self) -> tuple[float, float]:
        """(chi2, p): the paper's coefficients against the refit with its covariance,
        chi2 = d^T C^-1 d (d = refit - paper), and the chance of a chi2 that large (k
        coefficients: chi-square with k degrees of freedom) if the paper's law were the runs'.
        (nan, nan) for one coefficient (its deviation / sigma says it) and for a singular
        covariance (runs without scatter)."""
        if self.cov is None:
            return math.nan, math.nan
        d = np.array([k.value - k.paper for k in self.coefficients])
        try:
            chi2 = float(d @ np.linalg.solve(np.array(self.cov), d))
        except np.linalg.LinAlgError:
            return math.nan, math.nan
        return chi2, float(chi2_dist.sf(chi2, len(d)))

    @property
    def title(self) -> str:
        return TITLES[self.law]

    @property
    def n_runs(self) -> int:
        return len(self.runs)

    def values(self) -> dict[str, float]:
        """{coefficient: refitted value} ({} when skipped)."""
        return {c.name: c.value for c in self.coefficients}

    def __getitem__(self, name: str) -> Coefficient:
        return next(c for c in self.coefficients if c.name == name)


# ----------------------------------------------------------------------------- which runs
def is_disk(r) -> bool:
    return r.get("fiber.kind", "fiber") == "disk"


def is_rigid(r) -> bool:
    return not is_disk(r) and bool(r.get("fiber.rigid", False))


def is_flexible(r) -> bool:
    return not is_disk(r) and not is_rigid(r)


def _reference_friction(r, sections=("contact", "fiber")) -> bool:
    """Grain and fiber friction (those of `sections`) at the paper's 0.6: C_d depends on them
    (Fig. 2b inset), so the friction study stays out of the fits; the other side studies
    collapse on the laws."""
    ref = Config()  # the key table's defaults
    return all(float(r.get(f"{sec}.friction", getattr(ref, sec).friction)) == getattr(ref, sec).friction
               for sec in sections)


def _flexible(records):
    return [r for r in records if is_flexible(r) and _reference_friction(r)]


def _name(r) -> str:
    """A run's name in the lists of runs used: the record's own (`plots.report`: its path below
    the sources' common directory; a sweep table's run name), else its file's stem."""
    return r.get("name") or Path(r["path"]).stem


# ----------------------------------------------------------------------------- fitting core
def _skip(law, reason, runs=()):
    return LawFit(law, runs=tuple(_name(r) for r in runs), skipped=reason)


def _points(recs, x, y, sigma=None):
    """(records, x, y, sigma) arrays of the records whose values are all there and finite
    (sigma > 0)."""
    cols = [x, y] + ([sigma] if sigma else [])
    keep, rows = [], []
    for r in recs:
        try:
            v = [float(f(r)) for f in cols]
        except (KeyError, TypeError, ZeroDivisionError):
            continue
        if all(math.isfinite(t) for t in v) and (not sigma or v[2] > 0):
            keep.append(r)
            rows.append(v)
    a = np.array(rows, dtype=float).reshape(len(rows), len(cols))
    return keep, a[:, 0], a[:, 1], (a[:, 2] if sigma else None)


def _enough(recs, x, n_par, selected, weighted):
    """A skip reason when fewer usable runs (or distinct x) than n_par + 1 remain, else None."""
    need = n_par + 1
    if len(recs) >= need and len(np.unique(x)) >= need:
        return None
    if not selected:
        return f"no runs selected; needs {need}"
    what = "with a standard error" if weighted else "with finite values"
    return (f"{selected} runs selected, {len(recs)} {what}, at {len(np.unique(x))} distinct "
            f"abscissae; needs {need}")


def _solve(model, x, y, p0, sigma=None):
    with warnings.catch_warnings(), np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        warnings.simplefilter("error", OptimizeWarning)  # trial steps may leave the laws' domain
        p, cov = curve_fit(model, x, y, p0=p0, sigma=sigma, absolute_sigma=sigma is not None,
                           method="trf", max_nfev=20000)
    if not np.all(np.isfinite(cov)):
        raise RuntimeError("singular covariance")
    return p, cov


def _weighted(law, model, recs, x, y, sigma, p0, names=None, derived=None):
    """Weighted least squares of y(x) = model(x, *p) with the runs' standard errors sigma.

    derived(p, cov) -> (values, stderrs) maps the fitted parameters to the coefficients (the
    identity by default). Returns a LawFit named by PAPER[law] (or `names`)."""
    p, cov = _solve(model, x, y, p0, sigma)
    dof = len(x) - len(p)
    chi2 = float(np.sum(((y - model(x, *p)) / sigma) ** 2))
    scale, method = 1.0, "weighted least squares (curve_fit, absolute_sigma)"
    if chi2 > dof:
        scale = math.sqrt(chi2 / dof)
        method += f"; chi^2/dof above 1, errors scaled by {scale:.3g}"
    vals, ses = derived(p, cov) if derived else (p, np.sqrt(np.diag(cov)))
    ref = PAPER[law]
    coefs = tuple(Coefficient(n, float(v), float(s) * scale, ref[n])
                  for n, v, s in zip(names or ref, vals, ses))
    joint = _cov(cov * scale ** 2) if derived is None else None
    return LawFit(law, coefs, tuple(_name(r) for r in recs), chi2 / dof, method, cov=joint)


def _cov(cov):
    """A covariance matrix as LawFit keeps it: nested tuples, None for one coefficient."""
    cov = np.atleast_2d(cov)
    return tuple(tuple(float(v) for v in row) for row in cov) if len(cov) > 1 else None


def _bootstrap(law, model, recs, x, y, p0, n_boot=N_BOOTSTRAP, seed=0):
    """Unweighted least squares of y(x) = model(x, *p), standard errors from a bootstrap over
    runs (n_boot resamples with replacement; resamples with too few distinct x, or that do not
    converge, are left out and counted in `method`). The points are resampled in the order of
    their values, so the same runs give the same errors whatever their order or paths."""
    order = np.lexsort((y, x))
    x, y = x[order], y[order]
    p, _ = _solve(model, x, y, p0)
    rng = np.random.default_rng(seed)
    reps = []
    for _ in range(n_boot):
        i = rng.integers(0, len(x), len(x))
        if len(np.unique(x[i])) <= len(p):
            continue
        try:
            reps.append(_solve(model, x[i], y[i], p)[0])
        except (RuntimeError, ValueError, OptimizeWarning):
            continue
    if len(reps) < n_boot // 2:
        raise RuntimeError(f"only {len(reps)} of {n_boot} bootstrap refits converged")
    reps = np.array(reps)
    se = np.std(reps, axis=0, ddof=1)
    ref = PAPER[law]
    coefs = tuple(Coefficient(n, float(v), float(s), ref[n]) for n, v, s in zip(ref, p, se))
    method = f"unweighted least squares, bootstrap over runs ({len(reps)}/{n_boot} resamples)"
    return LawFit(law, coefs, tuple(_name(r) for r in recs), math.nan, method, cov=_cov(np.cov(reps.T)))


def _fit(law, model, selected, x, y, sigma=None, p0=None, **kw):
    """Select the usable runs, check there are enough, fit (weighted when sigma is given)."""
    p0 = list(PAPER[law].values()) if p0 is None else p0
    recs, xs, ys, ss = _points(selected, x, y, sigma)
    reason = _enough(recs, xs, len(p0), len(selected), sigma is not None)
    if reason:
        return _skip(law, reason, recs)
    try:
        if sigma:
            return _weighted(law, model, recs, xs, ys, ss, p0, **kw)
        return _bootstrap(law, model, recs, xs, ys, p0)
    except (RuntimeError, ValueError, OptimizeWarning) as e:
        return _skip(law, f"fit failed: {e}", recs)


def pressure(r):
    return r["rho_g_h"]  # rho g h at the fiber [m g / d^2]


# ----------------------------------------------------------------------------- the laws
def _cd(lam, Cinf, alpha0, lam_tilde):
    return an.cd_law(lam, Cinf=Cinf, alpha0=alpha0, lam_tilde=lam_tilde)


def fit_drag_cd(records) -> LawFit:
    """Eq. 3 on the flexible fibers: C_d(lambda) = F_d / (rho g h lambda d), its error
    sigma_Cd = drag_sem / (rho g h lambda) (lambda taken as exact). Coefficients C_inf,
    alpha0, lam_tilde [d]."""
    return _fit("drag_cd", _cd, _flexible(records), lambda r: r["lambda"], lambda r: r["Cd"],
                lambda r: r["drag_sem"] / (pressure(r) * r["lambda"]))


def fit_lift_cl(records) -> LawFit:
    """Eq. 4 on the flexible fibers: F_l / (rho g h) = C_l lambda^2 / R_g [d], error
    lift_sem / (rho g h). Coefficient C_l."""
    return _fit("lift_cl", lambda q, Cl: Cl * q, _flexible(records),
                lambda r: r["lambda"] ** 2 / r["Rg"], lambda r: r["lift_mean"] / pressure(r),
                lambda r: r["lift_sem"] / pressure(r))


def fit_lift_cl_by_eta(records) -> list[tuple[float, LawFit]]:
    """Eq. 4 fitted to the flexible fibers of each bending stiffness eta = E_f / E_c apart, in
    order of eta: whether one C_l holds across stiffness, as the paper's single constant says
    (a group of one run comes back skipped)."""
    groups: dict[float, list] = {}
    for r in _flexible(records):
        eta = r.get("fiber.eta")
        if eta is not None and math.isfinite(eta):
            groups.setdefault(float(eta), []).append(r)
    return [(eta, fit_lift_cl(recs)) for eta, recs in sorted(groups.items())]


def lambda_chi_law(chi, alpha_lambda, chi_lambda):
    """Eq. 6 in reduced form: 2 lambda / L_f as a function of chi."""
    return an.lambda_of_chi(chi, 2.0, alpha=alpha_lambda, chi_l=chi_lambda)


def rg_chi_law(chi, chi_Rg):
    """Eq. 7 in reduced form: sqrt(12) R_g / L_f as a function of chi."""
    return an.rg_of_chi(chi, math.sqrt(12.0), chi_rg=chi_Rg)


def fit_lambda_chi(records) -> LawFit:
    """Eq. 6 on the flexible fibers: 2 lambda / L_f against chi (bootstrap errors, see the
    module doc). Coefficients alpha_lambda, chi_lambda."""
    return _fit("lambda_chi", lambda_chi_law, _flexible(records), lambda r: r["chi"],
                lambda r: 2.0 * r["lambda"] / r["L_f"])


def fit_rg_chi(records) -> LawFit:
    """Eq. 7 on the flexible fibers: sqrt(12) R_g / L_f against chi (bootstrap errors).
    Coefficient chi_Rg."""
    return _fit("rg_chi", rg_chi_law, _flexible(records), lambda r: r["chi"],
                lambda r: math.sqrt(12.0) * r["Rg"] / r["L_f"])


def fit_disk_factor(records, drag: LawFit | None = None) -> LawFit:
    """Fig. 2b's disk factor k = C_inf / C_inf,disk: the disks' C_d(D) (lambda = D, error
    drag_sem / (rho g h D)) fitted by Eq. 3 with the fibers' alpha0 and lam_tilde held fixed
    (refitted ones from `drag` when it was fitted, else the paper's) and C_inf,disk free;
    sigma_k / k = sqrt((sigma_C_inf / C_inf)^2 + (sigma_C_inf,disk / C_inf,disk)^2), the
    fibers' alpha0, lam_tilde taken as exact."""
    fib = drag.values() if drag is not None and not drag.skipped else {}
    source = "refitted" if fib else "paper's"
    fib = fib or PAPER["drag_cd"]
    c_inf = fib["Cinf"]
    s_inf = drag["Cinf"].stderr if source == "refitted" else 0.0

    def derived(p, cov):
        k = c_inf / p[0]
        return [k], [k * math.hypot(s_inf / c_inf, math.sqrt(cov[0, 0]) / p[0])]

    out = _fit("disk_factor", lambda D, c: _cd(D, c, fib["alpha0"], fib["lam_tilde"]), reference_disks(records),
               lambda r: r["lambda"], lambda r: r["Cd"], disk_cd_sem,
               p0=[c_inf / PAPER["disk_factor"]["k_disk"]], derived=derived)
    if out.skipped:
        return out
    return LawFit(out.law, out.coefficients, out.runs, out.chi2_dof,
                  out.method + f"; alpha0, lam_tilde, C_inf the fibers' {source}")


def reference_disks(records):
    """The disks at the paper's friction: Fig. 2b's, which its disk laws are fitted to."""
    return [r for r in records if is_disk(r) and _reference_friction(r)]


def disk_cd_sem(r):
    """A disk's C_d error from its drag's: drag_sem / (rho g h D)."""
    return r["drag_sem"] / (pressure(r) * r["lambda"])


def _fit_disks(disks) -> LawFit:
    return _fit("disk_cd", _cd, disks, lambda r: r["lambda"], lambda r: r["Cd"], disk_cd_sem)


def fit_disk_cd(records) -> LawFit:
    """Eq. 3 fitted to the disks alone, C_d(D) = F_d / (rho g h D d) with its three coefficients
    free (error drag_sem / (rho g h D)): whether a disk's finite-size effect has the fibers'
    range and strength, which the disk factor (`fit_disk_factor`) takes for granted."""
    return _fit_disks(reference_disks(records))


def fit_disk_cd_by_friction(records) -> list[tuple[float, list, LawFit]]:
    """`fit_disk_cd` on the disks of each grain-disk friction (fiber.friction) apart, the grains'
    own friction at the paper's, in order of the friction, with each group's records: how much
    of a disk's drag plateau C_inf,disk its surface friction makes (the paper does not say how
    rough its disk was)."""
    groups: dict[float, list] = {}
    for r in records:
        if is_disk(r) and _reference_friction(r, ("contact",)):
            groups.setdefault(float(r.get("fiber.friction", Config().fiber.friction)), []).append(r)
    return [(mu, recs, _fit_disks(recs)) for mu, recs in sorted(groups.items())]


def rigid_along(records) -> list:
    """The rigid frictional fibers aligned with the drag (theta = 0): Fig. A2's runs."""
    return [r for r in records if is_rigid(r) and _reference_friction(r)
            and abs(float(r.get("fiber.angle", 90.0))) < 1e-9]


def fit_rigid_length(records) -> LawFit:
    """Fig. A2b on the rigid frictional fibers aligned with the drag (theta = 0):
    F_d / (rho g h L_f d) against L_f, Eq. 3 with L_f for lambda; error drag_sem /
    (rho g h L_f). Coefficients C_inf, alpha0, lam_tilde [d]."""
    along = rigid_along(records)
    return _fit("rigid_length", _cd, along, lambda r: r["L_f"],
                lambda r: r["drag_mean"] / (pressure(r) * r["L_f"]),
                lambda r: r["drag_sem"] / (pressure(r) * r["L_f"]))


@dataclass(frozen=True)
class TipAndSides:
    """Fig. A2's drag as a tip force and a friction along the sides, F_d = F_tip + f_side L_f
    (not one of the paper's laws): weighted least squares, errors scaled by sqrt(chi2/dof) where
    that is above 1, as the paper's laws' are."""
    F_tip: float  # [m g]
    F_tip_err: float
    f_side: float  # [m g / d]
    f_side_err: float
    chi2: float
    dof: int
    runs: tuple[str, ...]


def fit_tip_and_sides(records) -> TipAndSides | None:
    """The line F_d = F_tip + f_side L_f through Fig. A2's frictional runs (`rigid_along`), weighted
    by 1 / drag_sem^2, from exactly rounded sums; None with fewer than 3 runs at 3 lengths. On
    a straight fiber along the drag a grain on a side pushes across it only, but for friction:
    the tip takes the rest."""
    recs, L, F, sem = _points(rigid_along(records), lambda r: r["L_f"], lambda r: r["drag_mean"],
                              lambda r: r["drag_sem"])
    if len(np.unique(L)) < 3:
        return None
    w = 1.0 / (sem * sem)
    S, Sx, Sy, Sxx, Sxy = (math.fsum(v) for v in (w, w * L, w * F, w * L * L, w * L * F))
    det = S * Sxx - Sx * Sx
    tip, side = (Sxx * Sy - Sx * Sxy) / det, (S * Sxy - Sx * Sy) / det
    r = F - tip - side * L
    chi2, dof = math.fsum(w * r * r), len(L) - 2
    scale = max(1.0, math.sqrt(chi2 / dof)) if dof > 0 else 1.0
    return TipAndSides(tip, scale * math.sqrt(Sxx / det), side, scale * math.sqrt(S / det), chi2, dof,
                       tuple(_name(x) for x in recs))


def fit_rigid_angle(records, force="drag") -> LawFit:
    """Fig. A1 on the rigid frictional fibers of the paper's length (L_f = 20.5 d) at fixed
    angles theta: the angle of the largest mean drag (force="drag") or lift ("lift"), the
    vertex of a parabola a + b t + c t^2 (t = theta - theta_0) fitted, weighted by drag_sem /
    lift_sem, to the runs at the angle theta_0 of the largest force and at the PEAK_NEIGHBOURS
    distinct angles run on each side of it (on the 15-degree grid of Fig. A1, theta_0 +- 30; a finer
    grid about the peak narrows the window); its error by the delta method. The parabola is the
    local form of a smooth peak (its vertex is biased where the peak is skewed within the window,
    less so in a narrower one); the paper gives these angles only roughly."""
    law = f"rigid_{force}_angle"
    key, sem = f"{force}_mean", f"{force}_sem"
    runs = [r for r in records if is_rigid(r) and _reference_friction(r)
            and abs(float(r["L_f"]) - RIGID_ANGLE_LENGTH) < 1e-6]
    recs, th, y, _ = _points(runs, lambda r: r["fiber.angle"], lambda r: r[key])
    if not recs:
        return _skip(law, f"no rigid fiber of L_f = {RIGID_ANGLE_LENGTH} d at reference friction")
    th0 = float(th[int(np.argmax(y))])
    grid = np.unique(th)
    k = int(np.searchsorted(grid, th0))
    lo, hi = grid[max(k - PEAK_NEIGHBOURS, 0)], grid[min(k + PEAK_NEIGHBOURS, len(grid) - 1)]
    near = (th >= lo) & (th <= hi)

    def vertex(p, cov):
        a, b, c = p
        if c >= 0:
            raise ValueError("the parabola through the largest force has no maximum")
        t = -b / (2 * c)
        if not lo <= th0 + t <= hi:
            raise ValueError(f"the parabola's vertex {th0 + t:.3g} deg lies outside the angles "
                             f"fitted ({lo:g}-{hi:g} deg)")
        grad = np.array([0.0, -1.0 / (2 * c), b / (2 * c * c)])
        return [th0 + t], [math.sqrt(float(grad @ cov @ grad))]

    return _fit(law, lambda t, a, b, c: a + (t - th0) * (b + c * (t - th0)),
                [r for r, k in zip(recs, near) if k], lambda r: r["fiber.angle"],
                lambda r: r[key], lambda r: r[sem], p0=[float(max(y)), 0.0, -1e-3],
                names=["theta_max"], derived=vertex)


def fit_all(records) -> list[LawFit]:
    """Every law of the paper refitted to the records (analysis.collect_runs), in PAPER order."""
    drag = fit_drag_cd(records)
    return [drag, fit_lift_cl(records), fit_lambda_chi(records), fit_rg_chi(records),
            fit_disk_factor(records, drag), fit_disk_cd(records), fit_rigid_length(records),
            fit_rigid_angle(records, "drag"), fit_rigid_angle(records, "lift")]


def lift_to_drag(chi, L_f=None, *, Cl, Cinf, alpha0, lam_tilde, alpha_lambda, chi_lambda,
                 chi_Rg):
    """Eq. 8 from chi: F_l / F_d = (C_l / C_d(lambda)) lambda / R_g with lambda(chi), R_g(chi)
    of Eqs. 6, 7; L_f = None is the long-fiber limit C_d = C_inf."""
    lam_n = lambda_chi_law(chi, alpha_lambda, chi_lambda) / 2.0
    rg_n = rg_chi_law(chi, chi_Rg) / math.sqrt(12.0)
    cd = Cinf if L_f is None else _cd(lam_n * L_f, Cinf, alpha0, lam_tilde)
    return Cl / cd * lam_n / rg_n


# ----------------------------------------------------------------------------- the runs' errors
@dataclass(frozen=True)
class SemCheck:
    """The runs' block standard errors of one steady force against the scatter between the two
    halves of their steady windows (`analysis.window_halves`): ratio = sum d^2 / sum s^2 over
    the runs (d the difference of the halves' means, s its standard error from the halves' block
    errors), 1 where those errors hold; low, high its 16th and 84th percentiles over a bootstrap
    of the runs."""
    force: str  # "drag" or "lift"
    n_runs: int
    ratio: float
    low: float
    high: float

    @property
    def factor(self) -> float:
        """How many times the block errors understate the scatter (sqrt of ratio)."""
        return math.sqrt(self.ratio)


def sem_check(records, n_boot=N_BOOTSTRAP, seed=0) -> list[SemCheck]:
    """`SemCheck` of drag and lift over the records with finite window halves (every kind of
    run: the check is of the block errors, not of a law); a force with fewer than 2 such runs is
    left out. Fixed bootstrap seed, the runs resampled in the order of their values: a report is
    reproducible, whatever the order of the runs."""
    out = []
    for q in ("drag", "lift"):
        pts = np.array([(r[f"{q}_half_diff"], r[f"{q}_half_sem"]) for r in records
                        if math.isfinite(r.get(f"{q}_half_diff", math.nan))
                        and r.get(f"{q}_half_sem", math.nan) > 0], dtype=float).reshape(-1, 2)
        if len(pts) < 2:
            continue
        pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]
        d2, s2 = pts[:, 0] ** 2, pts[:, 1] ** 2
        rng = np.random.default_rng(seed)
        boot = [d2[i].sum() / s2[i].sum() for i in (rng.integers(0, len(pts), len(pts)) for _ in range(n_boot))]
        low, high = np.percentile(boot, [16, 84])
        out.append(SemCheck(q, len(pts), float(d2.sum() / s2.sum()), float(low), float(high)))
    return out


FORCE_NAMES = {"drag": "F_d", "lift": "F_l"}


def _check_section(title: str, text: str, columns: list[str], rows: list[list[str]]) -> str:
    """A markdown section of a check of the runs' errors: its title, what it checks, a table."""
    lines = [f"## {title}\n", f"{text}\n", "| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in rows]) + "\n\n"


def markdown_sem_check(checks) -> str:
    """`sem_check`'s result as a markdown section (empty without checks)."""
    if not checks:
        return ""
    return _check_section(
        "The runs' standard errors",
        "Each run's steady window cut into two halves: where the runs' standard errors (block averages "
        f"of {an.BLOCK:g} d, SPEC §3) hold, the difference d of the halves' means scatters by its "
        "standard error s, and Σd²/Σs² over the runs is 1 (± √(2/runs)). Above 1, the forces fluctuate "
        "(or drift) on scales longer than a block, and the runs' errors understate their uncertainty "
        "by √(Σd²/Σs²); the weighted fits above take that in through their χ²/dof.",
        ["force", "runs", "Σd²/Σs²", "16–84 % (bootstrap over runs)", "errors understated by"],
        [[FORCE_NAMES[c.force], str(c.n_runs), f"{c.ratio:.2f}", f"{c.low:.2f}–{c.high:.2f}", f"×{c.factor:.2f}"]
         for c in checks])


@dataclass
class RealisationCheck:
    """The runs' standard errors of one steady force against the spread between realisations of
    one config (runs of one `analysis.physics_key`: other seeds, another skin of the lists, or the
    same seed stepped again on a GPU, whose sums come in another order): chi2 = sum over the configs
    run more than once of sum_i (F_i - F_w)^2 / s_i^2 about each config's weighted mean F_w, with
    dof = sum (n - 1); chi2 / dof is 1 (± sqrt(2 / dof)) where the errors hold, and its square
    root how many times they understate the spread between realisations. beds "same": only the
    realisations on one bed compared (`bed_id`), so that only their trajectories differ; "any":
    all of a config's."""
    force: str  # "drag" or "lift"
    n_configs: int
    n_runs: int
    dof: int
    chi2_dof: float
    beds: str = "any"


def bed_id(record):
    """Which bed a run stood on: its root attribute phi, the packing fraction of its prepared bed
    (to all its digits: two beds share it only if they are the same bed), or its path where a file
    has none (a bed of its own)."""
    phi = record.get("phi", math.nan)
    return phi if math.isfinite(phi) else record["path"]


def realisation_groups(records, beds: str = "any") -> dict:
    """The runs of each config (`analysis.physics_key`; beds "same": of each config and bed,
    `bed_id`) that was run more than once, in the order of the records."""
    groups: dict = {}
    for r in records:
        config = r.get("physics", r["path"])
        groups.setdefault(config if beds == "any" else (config, bed_id(r)), []).append(r)
    return {k: runs for k, runs in groups.items() if len(runs) > 1}


def weighted_mean(points) -> float:
    """The mean of (value, standard error) points weighted by 1 / s^2."""
    w = [1.0 / s ** 2 for _, s in points]
    return math.fsum(wi * x for wi, (x, _) in zip(w, points)) / math.fsum(w)


def force_points(runs, q: str) -> list:
    """(value, standard error) of steady force q ("drag", "lift") of the runs with a finite value
    and a positive standard error."""
    return [(r[f"{q}_mean"], r[f"{q}_sem"]) for r in runs
            if math.isfinite(r.get(f"{q}_mean", math.nan)) and r.get(f"{q}_sem", math.nan) > 0]


def realisation_check(records) -> list[RealisationCheck]:
    """`RealisationCheck` of drag and lift over the configs with more than one finished run (by
    `analysis.physics_key`), runs with a finite value and a positive standard error; then the same
    over the realisations on one bed (beds "same"), where some config's realisations stood on
    different beds and some on one; [] where no config was run twice."""
    out = []
    for beds in ("any", "same"):
        groups = realisation_groups(records, beds)
        for q in ("drag", "lift"):
            chi2, dof, n_configs, n_runs = [], 0, 0, 0
            for runs in groups.values():
                pts = force_points(runs, q)
                if len(pts) < 2:
                    continue
                mean = weighted_mean(pts)
                chi2 += [((x - mean) / s) ** 2 for x, s in pts]
                dof, n_configs, n_runs = dof + len(pts) - 1, n_configs + 1, n_runs + len(pts)
            if dof:
                out.append(RealisationCheck(q, n_configs, n_runs, dof, math.fsum(chi2) / dof, beds))
    same = [c for c in out if c.beds == "same"]
    if [c.dof for c in same] == [c.dof for c in out if c.beds == "any"]:  # no config on several beds
        return [c for c in out if c.beds == "any"]
    return out


def markdown_realisation_check(checks) -> str:
    """`realisation_check`'s result as a markdown section (empty without checks)."""
    if not checks:
        return ""
    return _check_section(
        "The runs' standard errors against their realisations",
        "Configs run more than once (other seeds, or the same seed stepped again: on a GPU its sums come in "
        "another order): where the runs' standard errors hold, the realisations of a config scatter about "
        "their weighted mean by them, and χ²/dof over those configs is 1 (± √(2/dof)); above 1 a run's ± "
        "understates how far another realisation may fall, by √(χ²/dof). \"on one bed\": only the "
        "realisations on the same prepared bed (the same root attribute phi), so only their trajectories "
        "differ; where \"all\" exceeds it, the beds themselves scatter the forces.",
        ["force", "realisations", "configs", "runs", "dof", "χ²/dof", "errors understated by"],
        [[FORCE_NAMES[c.force], "all" if c.beds == "any" else "on one bed", str(c.n_configs), str(c.n_runs),
          str(c.dof), f"{c.chi2_dof:.2f}", f"×{math.sqrt(c.chi2_dof):.2f}"] for c in checks])


# ----------------------------------------------------------------------------- output
CSV_COLUMNS = ("law", "coefficient", "value", "stderr", "paper", "deviation_pct",
               "deviation_sigma", "n_runs", "chi2_dof", "method")


def write_csv(results, path) -> Path:
    """fits.csv: one row per refitted coefficient (skipped laws have none; see markdown)."""
    path = Path(path)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for res in results:
            for c in res.coefficients:
                w.writerow([res.law, c.name, f"{c.value:.6g}", f"{c.stderr:.3g}", f"{c.paper:g}",
                            f"{c.deviation_pct:.3g}", f"{c.deviation_sigma:.3g}", res.n_runs,
                            f"{res.chi2_dof:.3g}", res.method])
    return path


def markdown_by_eta(groups) -> str:
    """`fit_lift_cl_by_eta`'s fits as a markdown table beside the paper's C_l (empty without groups)."""
    if not groups:
        return ""
    rows = ["## Eq. 4 by bending stiffness\n",
            "C_l fitted to the runs of each η apart (weighted as above): one constant for all η is the "
            "paper's law.\n",
            f"| η | runs | C_l | ± stderr | deviation / σ from {PAPER['lift_cl']['Cl']:g} | χ²/dof |",
            "|---|---|---|---|---|---|"]
    for eta, res in groups:
        if res.skipped:
            rows.append(f"| {eta:g} | {len(res.runs)} | not fitted: {res.skipped} | | | |")
            continue
        c = res["Cl"]
        rows.append(f"| {eta:g} | {res.n_runs} | {c.value:.3g} | {c.stderr:.2g} | {c.deviation_sigma:+.1f} "
                    f"| {res.chi2_dof:.3g} |")
    return "\n".join(rows) + "\n\n"


def markdown_disks_by_friction(groups) -> str:
    """`fit_disk_cd_by_friction`'s fits as a markdown table, with the disk factor each implies
    against the paper's fibers' C_inf (empty unless some disks are at another friction than
    the paper's)."""
    if all(mu == Config().fiber.friction for mu, _, _ in groups):
        return ""
    c_inf, k = PAPER["drag_cd"]["Cinf"], PAPER["disk_factor"]["k_disk"]
    rows = ["## The disks' Eq. 3 by surface friction\n",
            "Eq. 3 fitted to the disks of each grain–disk friction μ_f apart (the grains' own at the paper's; "
            f"weighted as above); k = {c_inf:g} / C_inf,disk against the paper's {k:g}.\n",
            "| μ_f | runs | C_inf,disk | α0 | λ̃ | χ²/dof | k |", "|---|---|---|---|---|---|---|"]
    for mu, disks, res in groups:
        if res.skipped:
            rows.append(f"| {mu:g} | {len(disks)} | not fitted: {res.skipped} | | | | |")
            continue
        c = res["Cinf"]
        k_mu = c_inf / c.value
        rows.append(f"| {mu:g} | {res.n_runs} | {c.value:.3g} ± {c.stderr:.2g} | {res['alpha0'].value:.3g} ± "
                    f"{res['alpha0'].stderr:.2g} | {res['lam_tilde'].value:.3g} ± {res['lam_tilde'].stderr:.2g} "
                    f"| {res.chi2_dof:.3g} | {k_mu:.3g} ± {k_mu * c.stderr / c.value:.2g} |")
    return "\n".join(rows) + "\n\n"


def markdown(results) -> str:
    """The refits as markdown: a table beside the paper's values, the laws not fitted and why,
    the runs each law used."""
    rows = ["| law | coefficient | refit | ± stderr | paper | deviation | deviation / σ | runs "
            "| χ²/dof |", "|---|---|---|---|---|---|---|---|---|"]
    for res in results:
        for c in res.coefficients:
            chi2 = f"{res.chi2_dof:.3g}" if math.isfinite(res.chi2_dof) else "bootstrap"
            rows.append(f"| {res.law} | {c.name} | {c.value:.4g} | {c.stderr:.2g} | {c.paper:g} "
                        f"| {c.deviation_pct:+.1f} % | {c.deviation_sigma:+.1f} | {res.n_runs} "
                        f"| {chi2} |")
    out = ["## Refitted coefficients\n", "\n".join(rows), ""]
    several = [r for r in results if r.cov is not None]
    if several:
        out.append("Laws of several coefficients: the coefficients' correlations, and the paper's coefficients "
                   "against the refit as one point (χ² = dᵀ C⁻¹ d with the refit's covariance C, d = refit − "
                   "paper; p: the chance of a χ² that large were the paper's law the runs')\n")
        for r in several:
            chi2, pval = r.joint_deviation()
            corr = ", ".join(f"{a}–{b} {v:+.2f}" for a, b, v in r.correlations())
            joint = f"χ² = {chi2:.3g} for {len(r.coefficients)} coefficients, p = {pval:.2g}" \
                if math.isfinite(chi2) else "no joint test (a singular covariance)"
            out.append(f"- **{r.law}**: correlations {corr}; {joint}")
        out.append("")
    skipped = [r for r in results if r.skipped]
    if skipped:
        out.append("## Laws not fitted\n")
        out += [f"- **{r.law}** ({r.title}): {r.skipped}" for r in skipped]
        out.append("")
    out.append("## Runs used\n")
    for r in results:
        if not r.skipped:
            out.append(f"- **{r.law}** ({r.title}; {r.method}): {', '.join(r.runs)}")
    return "\n".join(out) + "\n"
