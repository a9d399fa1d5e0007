"""Refits of the paper's laws (warpfiber.fits) on synthetic runs drawn from those laws with
noise of known size, and `warpfiber report` on synthetic run files.

Each synthetic study uses true coefficients away from the paper's (so a fit that returned its
starting point, the paper's value, would fail) and a fixed seed (so the test is reproducible).
A correct fit with correct errors lands within 3 sigma of the truth for a coefficient with
probability 99.7 %; a biased fit, or errors understated by a factor of ~3 or more, fails. The
errors are also bounded from above (a fit reporting huge errors cannot pass), and their size
is checked on their own by a coverage test over many noise draws.
"""
import csv
import math

import h5py
import numpy as np
import pytest

from test_analysis import straight, write_run
from warpfiber import analysis as an
from warpfiber import cli, fits, plots

RHO, G = 0.81 * 6 / math.pi, 1.0
P = RHO * G * 22.0  # rho g h at the reference depth [m g / d^2]
TRUE = {  # the synthetic world's coefficients, each away from the paper's
    "drag_cd": {"Cinf": 3.3, "alpha0": 3.2, "lam_tilde": 2.5},
    "lift_cl": {"Cl": 1.7},
    "lambda_chi": {"alpha_lambda": 0.75, "chi_lambda": 0.25},
    "rg_chi": {"chi_Rg": 0.09},
    "disk_factor": {"k_disk": 1.8},
    "disk_cd": {"Cinf": 3.3 / 1.8, "alpha0": 3.2, "lam_tilde": 2.5},  # the disks of disk_study
    "rigid_length": {"Cinf": 0.6, "alpha0": 4.0, "lam_tilde": 5.5},
    "rigid_drag_angle": {"theta_max": 64.0},
    "rigid_lift_angle": {"theta_max": 34.0},
}
REL_SEM = 0.02  # standard error of a run's mean force, relative
SHAPE_NOISE = 0.02  # scatter of 2 lambda / L_f and sqrt(12) R_g / L_f between runs (absolute)


def base(name, **kw):
    """A record as analysis.collect_runs makes one (the keys the fits read)."""
    r = {"path": f"/runs/{name}.h5", "fiber.kind": "fiber", "fiber.rigid": False,
         "fiber.friction": 0.6, "contact.friction": 0.6, "fiber.angle": 90.0, "rho_g_h": P}
    r.update(kw)
    return r


def force(rng, mean):
    """(noisy mean, its standard error) of a run's steady force."""
    sem = REL_SEM * abs(mean) + 0.5
    return mean + rng.normal(0.0, sem), sem


def flexible_study(rng, lengths=(7.5, 10.5, 15.5, 20.5, 25.5, 30.5),
                   etas=(1e-3, 1e-2, 1e-1, 1.0, 10.0)):
    """The main study's grid (fig2_fig4_eta_length.toml) with shapes from Eqs. 6, 7 and forces
    from Eqs. 1, 3, 4, all with noise."""
    t, out = TRUE, []
    for L in lengths:
        for eta in etas:
            chi = an.chi(eta * 5e7, RHO, G, 22.0, 0.5, L)
            lam = L / 2 * (fits.lambda_chi_law(chi, **t["lambda_chi"]) + rng.normal(0, SHAPE_NOISE))
            rg = L / math.sqrt(12) * (fits.rg_chi_law(chi, **t["rg_chi"])
                                      + rng.normal(0, SHAPE_NOISE))
            fd, sd = force(rng, an.cd_law(lam, **t["drag_cd"]) * P * lam)
            fl, sl = force(rng, t["lift_cl"]["Cl"] * P * lam ** 2 / rg)
            out.append(base(f"L{L:g}_eta{eta:g}", L_f=L, chi=chi, Rg=rg, drag_mean=fd, **{"fiber.eta": eta},
                            drag_sem=sd, lift_mean=fl, lift_sem=sl, Cd=fd / (P * lam),
                            **{"lambda": lam}))
    return out


def disk_study(rng, diameters=(1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)):
    t = TRUE["drag_cd"]
    out = []
    for D in diameters:
        cd = an.cd_law(D, Cinf=t["Cinf"] / TRUE["disk_factor"]["k_disk"], alpha0=t["alpha0"],
                       lam_tilde=t["lam_tilde"])
        fd, sd = force(rng, cd * P * D)
        out.append(base(f"disk{D:g}", **{"fiber.kind": "disk", "lambda": D}, L_f=D,
                        drag_mean=fd, drag_sem=sd, Cd=fd / (P * D)))
    return out


def rigid_drag_along(L):
    """Fig. A2's drag law: rigid fiber aligned with the drag [m g]."""
    return an.cd_law(L, **TRUE["rigid_length"]) * P * L


def rigid_length_study(rng, lengths=(1.5, 2.5, 3.5, 5.5, 7.5, 10.5, 15.5, 30.5, 40.5)):
    """Fig. A2's runs; L_f = 20.5 d at theta = 0 is the angle study's."""
    out = []
    for L in lengths:
        fd, sd = force(rng, rigid_drag_along(L))
        out.append(base(f"along{L:g}", **{"fiber.rigid": True, "fiber.angle": 0.0}, L_f=L,
                        drag_mean=fd, drag_sem=sd))
    # frictionless fibers (Fig. A2 triangles) and another length at an angle: not in the fits
    out.append(base("frictionless", **{"fiber.rigid": True, "fiber.angle": 0.0,
                                      "fiber.friction": 0.0}, L_f=10.5, drag_mean=1.0,
                    drag_sem=0.1))
    return out


def rigid_angle_study(rng):
    """Drag and lift on the rigid L_f = 20.5 d fiber against angle: smooth peaks (a + b cos
    2(theta - theta_max)) at the true angles, the drag at theta = 0 that of Fig. A2's law."""
    out = []
    for th in range(0, 181, 15):
        peak = 150 * (math.cos(math.radians(2 * (th - 64.0))) - math.cos(math.radians(128.0)))
        fd, sd = force(rng, rigid_drag_along(20.5) + peak)
        fl, sl = force(rng, 50 * math.cos(math.radians(2 * (th - 34.0))))
        out.append(base(f"rigid{th}", **{"fiber.rigid": True, "fiber.angle": float(th)},
                        L_f=20.5, drag_mean=fd, drag_sem=sd, lift_mean=fl, lift_sem=sl))
    return out


@pytest.fixture(scope="module")
def study():
    rng = np.random.default_rng(20261217)
    recs = flexible_study(rng) + disk_study(rng) + rigid_length_study(rng) + rigid_angle_study(rng)
    # a friction-study run (mu = 0.2): C_d differs, so it must stay out of the flexible fits
    recs.append(base("mu0.2", **{"contact.friction": 0.2, "fiber.friction": 0.2}, L_f=20.5,
                     chi=0.2, Rg=3.0, drag_mean=1e4, drag_sem=1.0, lift_mean=1e4, lift_sem=1.0,
                     Cd=1e4 / (P * 5.0), **{"lambda": 5.0}))
    return recs, {r.law: r for r in fits.fit_all(recs)}


N_RUNS = {"drag_cd": 30, "lift_cl": 30, "lambda_chi": 30, "rg_chi": 30, "disk_factor": 8,
          "disk_cd": 8, "rigid_length": 10, "rigid_drag_angle": 5, "rigid_lift_angle": 5}


@pytest.mark.parametrize("law", list(fits.PAPER))
def test_fit_recovers_the_true_coefficients(study, law):
    res = study[1][law]
    assert res.skipped is None
    assert res.n_runs == N_RUNS[law]  # the friction run and the frictionless one left out
    assert [c.name for c in res.coefficients] == list(fits.PAPER[law])
    for c in res.coefficients:
        true = TRUE[law][c.name]
        assert abs(c.value - true) < 3 * c.stderr, (c, true)
        # the errors are those of 2 % forces / 0.02 shapes over 5-30 runs: a few % of the
        # value at most; a fit reporting errors as large as the value could never fail
        assert 0 < c.stderr < 0.2 * abs(true), c
        assert c.paper == fits.PAPER[law][c.name]
    if law in ("lambda_chi", "rg_chi"):
        assert math.isnan(res.chi2_dof) and "bootstrap" in res.method
    else:
        # chi^2/dof of correctly weighted data: 1 within ~3 sqrt(2/dof) (dof >= 2 here)
        dof = res.n_runs - len(res.coefficients) - (2 if "angle" in law else 0)
        assert abs(res.chi2_dof - 1) < 3 * math.sqrt(2 / dof) + 0.1, res.chi2_dof
        assert ("errors scaled by" in res.method) == (res.chi2_dof > 1), res.method  # PDG's rule


def test_bootstrap_errors_do_not_depend_on_the_order_of_the_runs(study):
    """The same runs in another order (or under other paths) give the same bootstrap errors
    (Eqs. 6, 7) and the same check of the runs' own errors."""
    recs = study[0]
    shuffled = [recs[i] for i in np.random.default_rng(7).permutation(len(recs))]
    for fit in (fits.fit_lambda_chi, fits.fit_rg_chi):
        a, b = fit(recs), fit(shuffled)
        assert "bootstrap" in a.method
        assert [c.stderr for c in a.coefficients] == [c.stderr for c in b.coefficients]
    rng = np.random.default_rng(8)
    halves = [base(f"r{i}", drag_half_diff=rng.normal(0, 2.0), drag_half_sem=1.0 + i % 3,
                   lift_half_diff=rng.normal(0, 1.0), lift_half_sem=1.0) for i in range(12)]
    checks = fits.sem_check(halves)
    assert len(checks) == 2 and checks == fits.sem_check(halves[::-1])


def test_errors_cover_the_truth_at_the_normal_rate():
    """Over 200 noise draws the C_l and Eq. 3 fits land within 1 sigma of the truth 68 % of the
    time (binomial sd 3.3 %: bounds at ~3 sd) and within 2 sigma 95 %: the errors are the true
    scatter of the estimates, neither under- nor overstated."""
    z = {"Cl": [], "Cinf": [], "alpha0": [], "lam_tilde": []}
    for seed in range(200):
        recs = flexible_study(np.random.default_rng(seed))
        for res in (fits.fit_lift_cl(recs), fits.fit_drag_cd(recs)):
            for c in res.coefficients:
                z[c.name].append((c.value - TRUE[res.law][c.name]) / c.stderr)
    for name, zs in z.items():
        zs = np.abs(zs)
        assert 0.58 < np.mean(zs < 1) < 0.78 and np.mean(zs < 2) > 0.90, (name, np.mean(zs < 1))


def test_the_coefficients_covariance_covers_the_truth_jointly():
    """Eq. 3's three coefficients against the truth as one point, chi^2 = d^T C^-1 d with the
    fit's covariance C (its correlations too): over 200 noise draws chi-square with 3 degrees of
    freedom where C is right: mean 3 (s.e. sqrt(6/200) = 0.17; the errors scaled up where
    chi^2/dof > 1, in about half the draws, lower it a little: bounds 2.4-3.6) and 5 % above its
    95th percentile 7.81 (binomial sd 1.5 %: bounds 1-10 %). The correlations are those of C."""
    chi2s = []
    for seed in range(200):
        res = fits.fit_drag_cd(flexible_study(np.random.default_rng(seed)))
        d = np.array([c.value - TRUE["drag_cd"][c.name] for c in res.coefficients])
        cov = np.array(res.cov)
        chi2s.append(d @ np.linalg.solve(cov, d))
        sd = np.sqrt(np.diag(cov))
        assert np.allclose(sd, [c.stderr for c in res.coefficients], rtol=1e-12)
    assert [(a, b) for a, b, _ in res.correlations()] == [("Cinf", "alpha0"), ("Cinf", "lam_tilde"),
                                                          ("alpha0", "lam_tilde")]
    assert [r for _, _, r in res.correlations()] == pytest.approx(
        [cov[0, 1] / (sd[0] * sd[1]), cov[0, 2] / (sd[0] * sd[2]), cov[1, 2] / (sd[1] * sd[2])])
    assert 2.4 < np.mean(chi2s) < 3.6 and 0.01 < np.mean(np.array(chi2s) > 7.81) < 0.10, np.mean(chi2s)


def test_the_paper_s_law_as_one_point_against_a_world_that_differs():
    """The synthetic world's coefficients lie away from the paper's (Eq. 3: 3.3, 3.2, 2.5 against
    3.8, 2.6, 2.0), many standard errors jointly: p far below 1e-6, the chi^2 that of d = refit -
    paper; a law of one coefficient has no joint test (its deviation / sigma says it)."""
    recs = flexible_study(np.random.default_rng(3))
    res = fits.fit_drag_cd(recs)
    chi2, p = res.joint_deviation()
    d = np.array([c.value - c.paper for c in res.coefficients])
    assert chi2 == pytest.approx(d @ np.linalg.solve(np.array(res.cov), d)) and p < 1e-6
    one = fits.fit_lift_cl(recs)
    assert one.cov is None and one.correlations() == [] and all(map(math.isnan, one.joint_deviation()))
    md = fits.markdown([res, one])
    assert f"- **drag_cd**: correlations Cinf–alpha0 {res.correlations()[0][2]:+.2f}" in md and "**lift_cl**: corr" not in md


def test_errors_understated_by_the_runs_are_scaled_by_the_scatter():
    """Runs whose stated drag_sem is a third of their true scatter: chi^2/dof ~ 9, so the
    errors are scaled by sqrt(chi^2/dof) ~ 3 and again cover the truth."""
    recs = flexible_study(np.random.default_rng(4))
    for r in recs:
        r["lift_sem"] /= 3.0
    res = fits.fit_lift_cl(recs)
    assert 5 < res.chi2_dof < 14 and "errors scaled by" in res.method
    c = res["Cl"]
    assert abs(c.value - TRUE["lift_cl"]["Cl"]) < 3 * c.stderr
    # linear one-parameter weighted fit: sigma_Cl = 1/sqrt(sum (x/sigma)^2), x = lambda^2/R_g
    x_over_s = np.array([r["lambda"] ** 2 / r["Rg"] / (r["lift_sem"] / P) for r in recs])
    assert c.stderr == pytest.approx(math.sqrt(res.chi2_dof) / math.sqrt(np.sum(x_over_s ** 2)),
                                     rel=1e-6)


@pytest.mark.parametrize("understated", [1.0, 2.0])
def test_sem_check_finds_by_how_much_the_runs_understate_their_errors(understated):
    """Runs whose window halves differ by `understated` times the standard error they state:
    sem_check's Σd²/Σs² is understated² within three half-widths of its 16-84 % bootstrap
    interval (a 1 sigma interval), and that interval is about the ratio's sampling spread
    (sqrt(2/n) relative for 400 equal errors: 7 %; more for unequal ones)."""
    rng = np.random.default_rng(11)
    s = rng.uniform(5.0, 50.0, size=400)
    recs = [base(f"r{i}", drag_half_diff=rng.normal(0, understated * si), drag_half_sem=si,
                 lift_half_diff=rng.normal(0, understated * si), lift_half_sem=si) for i, si in enumerate(s)]
    recs.append(base("short", drag_half_diff=math.nan, drag_half_sem=math.nan))  # left out
    checks = fits.sem_check(recs)
    assert [c.force for c in checks] == ["drag", "lift"] and all(c.n_runs == 400 for c in checks)
    for c in checks:
        assert abs(c.ratio - understated ** 2) < 3 * (c.high - c.low) / 2, c
        assert 0.03 < (c.high - c.low) / 2 / c.ratio < 0.15, c
        assert c.factor == pytest.approx(math.sqrt(c.ratio))
    md = fits.markdown_sem_check(checks)
    assert "## The runs' standard errors" in md and f"| F_l | 400 | {checks[1].ratio:.2f} |" in md


def test_realisation_check_is_the_chi2_of_each_configs_runs_about_their_weighted_mean():
    """Config A run twice (10 ± 1, 12 ± 1: mean 11, χ² 2), config B three times (5 ± 2, 5 ± 2,
    8 ± 1: weighted mean 7, χ² 1 + 1 + 1), config C once (not a realisation of anything):
    χ²/dof = 5 / 3 for the drag; the lift of a run without a standard error left out (A's lift
    then one run: B's alone, 2 dof). Without a config run twice there is no check."""
    def run(name, physics, drag, drag_sem, lift=1.0, lift_sem=1.0):
        return base(name, physics=physics, drag_mean=drag, drag_sem=drag_sem, lift_mean=lift, lift_sem=lift_sem)

    recs = [run("a1", "A", 10.0, 1.0), run("a2", "A", 12.0, 1.0, lift_sem=math.nan), run("b1", "B", 5.0, 2.0, 0.0),
            run("b2", "B", 5.0, 2.0, 0.0), run("b3", "B", 8.0, 1.0, 3.0), run("c", "C", 99.0, 1.0)]
    drag, lift = fits.realisation_check(recs)
    assert (drag.force, drag.n_configs, drag.n_runs, drag.dof) == ("drag", 2, 5, 3)
    assert drag.chi2_dof == pytest.approx(5 / 3, rel=1e-12)
    # lift of B: weights 1, 1, 1 about the mean 1: chi2 1 + 1 + 4
    assert (lift.n_configs, lift.n_runs, lift.dof) == (1, 3, 2) and lift.chi2_dof == pytest.approx(3.0)
    assert fits.realisation_check([recs[0], recs[-1]]) == []
    md = fits.markdown_realisation_check([drag, lift])
    assert "| F_d | all | 2 | 5 | 3 | 1.67 | ×1.29 |" in md and fits.markdown_realisation_check([]) == ""


def test_realisations_on_one_bed_are_told_from_those_on_other_beds():
    """Config A five times: twice on bed p (10 ± 1 both), twice on bed q (14 ± 1 both), the beds
    told apart by their phi, and once (12 ± 1) from a file without phi, a bed of its own: all five
    scatter about 12 by χ² 16 for 4 dof, the pairs on one bed not at all (0 for 2), so the beds'
    own spread is what "all" adds. Where every config's realisations share their bed, the rows on
    one bed would repeat the others' and are left out."""
    def run(name, phi, drag):
        return base(name, physics="A", phi=phi, drag_mean=drag, drag_sem=1.0, lift_mean=1.0, lift_sem=1.0)

    recs = [run("p1", 0.80, 10.0), run("p2", 0.80, 10.0), run("q1", 0.81, 14.0), run("q2", 0.81, 14.0),
            run("none", math.nan, 12.0)]
    checks = fits.realisation_check(recs)
    drag_all, drag_one = (next(c for c in checks if c.force == "drag" and c.beds == b) for b in ("any", "same"))
    assert (drag_all.n_runs, drag_all.dof) == (5, 4) and drag_all.chi2_dof == pytest.approx(16 / 4, rel=1e-12)
    assert (drag_one.n_configs, drag_one.n_runs, drag_one.dof, drag_one.chi2_dof) == (2, 4, 2, 0.0)
    assert "| F_d | on one bed | 2 | 4 | 2 | 0.00 | ×0.00 |" in fits.markdown_realisation_check(checks)
    assert [c.beds for c in fits.realisation_check(recs[:2])] == ["any", "any"]


def test_the_lift_law_by_stiffness_finds_a_stiffness_that_lifts_more():
    """Eq. 4 fitted per bending stiffness: where the stiffest fibers lift 20 % more than the law
    (C_l 2.04 instead of 1.7), their group's C_l is that, the others' the true one, each within
    3 of its standard errors, in order of eta; a stiffness with one run is listed, not fitted;
    the report's table says the same."""
    rng = np.random.default_rng(5)
    recs = flexible_study(rng, etas=(1e-2, 1e-1, 10.0))
    for r in recs:
        if r["fiber.eta"] == 10.0:
            r["lift_mean"] *= 1.2
            r["lift_sem"] *= 1.2
    recs += flexible_study(rng, lengths=(20.5,), etas=(3.0,))
    groups = fits.fit_lift_cl_by_eta(recs)
    assert [eta for eta, _ in groups] == [1e-2, 1e-1, 3.0, 10.0]
    for eta, res in groups:
        if eta == 3.0:
            assert res.skipped and "needs 2" in res.skipped
            continue
        c = res["Cl"]
        true = TRUE["lift_cl"]["Cl"] * (1.2 if eta == 10.0 else 1.0)
        assert res.n_runs == 6 and abs(c.value - true) < 3 * c.stderr and c.stderr < 0.05 * true, (eta, c)
    md = fits.markdown_by_eta(groups)
    assert "| 10 | 6 | 2.0" in md and "| 3 | 1 | not fitted" in md and fits.markdown_by_eta([]) == ""


def test_a_finer_grid_about_a_skewed_peak_narrows_the_parabola():
    """A lift that rises steeply from theta = 0 and falls slowly (theta e^(1 - theta / 18), its
    peak at 18 deg, as Fig. A1's measured lift is skewed): on the 15-degree grid the parabola over
    0-45 deg puts the vertex ~8 deg too far out (its bias without noise: 26.1 deg); with
    figA1_lift_peak.toml's angles 5, 10, 20, 25 added the window is 5-25 deg and the vertex lies
    within 3.5 deg (the noise-free bias of that window, 1.5 deg, plus twice the spread the noise
    gives, 0.8)."""
    def study(angles):
        rng = np.random.default_rng(7)
        return [base(f"r{th}", **{"fiber.rigid": True, "fiber.angle": float(th)}, L_f=20.5, drag_mean=1.0,
                     drag_sem=1.0, lift_mean=1500 * th / 18 * math.exp(1 - th / 18) + rng.normal(0, 40),
                     lift_sem=40.0) for th in angles]

    coarse = fits.fit_rigid_angle(study(range(0, 181, 15)), "lift")
    fine = fits.fit_rigid_angle(study(sorted([*range(0, 181, 15), 5, 10, 20, 25])), "lift")
    assert coarse.n_runs == 4 and coarse["theta_max"].value - 18 > 5
    assert fine.n_runs == 5 and abs(fine["theta_max"].value - 18) < 3.5


def test_too_few_runs_are_reported_as_skipped():
    rng = np.random.default_rng(1)
    few = flexible_study(rng, lengths=(20.5,), etas=(1e-3, 1.0, 10.0))  # 3 runs, 3 coefficients
    res = {r.law: r for r in fits.fit_all(few)}
    assert res["drag_cd"].skipped and "needs 4" in res["drag_cd"].skipped
    assert res["drag_cd"].coefficients == () and res["drag_cd"].n_runs == 3
    assert res["lift_cl"].skipped is None  # one coefficient: 3 runs are enough
    for law in ("disk_factor", "disk_cd", "rigid_length", "rigid_drag_angle", "rigid_lift_angle"):
        assert res[law].skipped and res[law].n_runs == 0, res[law]
    # disks without the fibers' Eq. 3 use the paper's alpha0, lam_tilde and C_inf
    disk = fits.fit_disk_factor(disk_study(rng), res["drag_cd"])
    assert disk.skipped is None and "paper's" in disk.method


def test_disks_fitted_by_surface_friction():
    """Disks at two grain-disk frictions (the paper's 0.6 and 0, the grains' own at 0.6): each
    group's Eq. 3 recovers its own law, the table gives each its disk factor, and disks whose
    grains' friction is not the paper's are left out."""
    rng = np.random.default_rng(5)
    smooth = {"Cinf": 1.4, "alpha0": 2.0, "lam_tilde": 3.0}
    recs = disk_study(rng)
    for r in disk_study(rng):  # the same diameters, frictionless, a lower plateau and longer range
        D = r["lambda"]
        fd, sd = force(rng, an.cd_law(D, **smooth) * P * D)
        recs.append({**r, "path": r["path"].replace("disk", "smooth"), "fiber.friction": 0.0,
                     "drag_mean": fd, "drag_sem": sd, "Cd": fd / (P * D)})
    recs.append({**recs[0], "path": "/runs/grains02.h5", "contact.friction": 0.2})
    groups = fits.fit_disk_cd_by_friction(recs)
    assert [(mu, len(disks)) for mu, disks, _ in groups] == [(0.0, 8), (0.6, 8)]
    for (mu, _, res), true in zip(groups, (smooth, TRUE["disk_cd"])):
        assert res.skipped is None
        for c in res.coefficients:
            assert abs(c.value - true[c.name]) < 3 * c.stderr, (mu, c, true)
    md = fits.markdown_disks_by_friction(groups)
    k0 = 3.8 / groups[0][2]["Cinf"].value
    assert "## The disks' Eq. 3 by surface friction" in md and f"| {k0:.3g} ± " in next(l for l in md.splitlines() if l.startswith("| 0 | 8 |"))
    assert fits.markdown_disks_by_friction(groups[1:]) == ""  # the paper's friction alone: the main table says it


def test_runs_without_a_standard_error_are_not_weighted():
    recs = flexible_study(np.random.default_rng(2))
    for r in recs[:27]:
        r["drag_sem"] = math.nan  # fewer than two blocks in the window
    res = fits.fit_drag_cd(recs)
    assert res.skipped == "30 runs selected, 3 with a standard error, at 3 distinct abscissae; " \
                          "needs 4"


def test_paper_table_matches_the_laws_drawn_in_analysis():
    """analysis' law functions default to the paper's constants: the same as PAPER."""
    p = fits.PAPER
    assert an.cd_law(3.0) == pytest.approx(fits._cd(3.0, **p["drag_cd"]))
    assert an.lambda_of_chi(0.3, 2.0) == pytest.approx(fits.lambda_chi_law(0.3, **p["lambda_chi"]))
    assert an.rg_of_chi(0.3, math.sqrt(12)) == pytest.approx(fits.rg_chi_law(0.3, **p["rg_chi"]))
    coefs = {**p["drag_cd"], **p["lift_cl"], **p["lambda_chi"], **p["rg_chi"]}
    for L in (None, 7.5):
        assert fits.lift_to_drag(0.3, L, **coefs) == pytest.approx(an.lift_to_drag_law(0.3, L))


def test_fig_a2s_tip_and_sides_line_recovers_a_tip_force_and_a_side_friction():
    """`fits.fit_tip_and_sides`: runs drawn from F_d = 200 + 9 L_f (m g; Fig. A2's frictional
    fibers, with noise) give back both within 3 sigma of its errors, which match the weighted
    least squares of numpy's polyfit to 1e-9, with chi2 near its dof; the frictionless runs and
    the fibers at an angle stay out; below 3 lengths there is no line; and Fig. A2 draws it."""
    rng = np.random.default_rng(7)
    lengths = (1.5, 2.5, 3.5, 5.5, 7.5, 10.5, 15.5, 20.5, 30.5, 40.5)
    recs = [base(f"along{L:g}", **{"fiber.rigid": True, "fiber.angle": 0.0}, L_f=L,
                 drag_mean=f, drag_sem=s) for L in lengths for f, s in [force(rng, 200.0 + 9.0 * L)]]
    odd = [base("frictionless", **{"fiber.rigid": True, "fiber.angle": 0.0, "fiber.friction": 0.0}, L_f=40.5,
                drag_mean=180.0, drag_sem=10.0),
           base("tilted", **{"fiber.rigid": True, "fiber.angle": 30.0}, L_f=40.5, drag_mean=9e3, drag_sem=10.0)]
    line = fits.fit_tip_and_sides(recs + odd)
    assert line.dof == len(lengths) - 2 and len(line.runs) == len(lengths)
    assert abs(line.F_tip - 200.0) < 3 * line.F_tip_err < 0.1 * 200.0
    assert abs(line.f_side - 9.0) < 3 * line.f_side_err < 0.1 * 9.0
    assert 0.2 < line.chi2 / line.dof < 3.0
    L = np.array(lengths)
    F, S = np.array([r["drag_mean"] for r in recs]), np.array([r["drag_sem"] for r in recs])
    (slope, tip), cov = np.polyfit(L, F, 1, w=1 / S, cov="unscaled")
    assert line.F_tip == pytest.approx(tip, rel=1e-9) and line.f_side == pytest.approx(slope, rel=1e-9)
    scale = max(1.0, math.sqrt(line.chi2 / line.dof))
    assert line.f_side_err == pytest.approx(scale * math.sqrt(cov[0, 0]), rel=1e-9)
    assert line.F_tip_err == pytest.approx(scale * math.sqrt(cov[1, 1]), rel=1e-9)
    assert fits.fit_tip_and_sides(recs[:2] + odd) is None
    fig, *_ = plots._figA2(plots._Runs(recs + odd))
    labels = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    plots.plt.close(fig)
    assert any(t.startswith("tip + sides: ") and "$L_f$" in t for t in labels), labels


# ----------------------------------------------------------------------------- report
@pytest.fixture(scope="module")
def study_runs(study):
    return plots._Runs(study[0])


@pytest.mark.parametrize("draw", plots.LAW_FIGURES, ids=lambda f: f.__name__)
def test_each_figure_draws_the_paper_and_the_refitted_law(study_runs, draw):
    fig, *_ = draw(study_runs)
    labels = [t.get_text() for ax in fig.axes if ax.get_legend()
              for t in ax.get_legend().get_texts()]
    plots.plt.close(fig)
    assert any(t.startswith("paper") or "(paper)" in t for t in labels), labels
    assert any(t.startswith("refit") or "(refit)" in t for t in labels), labels


def test_the_points_are_shaped_by_bending_stiffness():
    """Fig. 3's points: one colour per fiber length, one marker shape per eta (the runs of the
    study have five), each eta named in the legend; a single eta draws circles and names none."""
    rng = np.random.default_rng(9)
    recs = flexible_study(rng, lengths=(7.5, 20.5), etas=(1e-2, 1.0))
    fig, *_ = plots._fig3(plots._Runs(recs))
    ax = fig.axes[0]
    drawn = {(line.get_marker(), line.get_color()) for line in ax.lines
             if len(line.get_xdata()) and line.get_marker() != "None"}  # the points, not the laws
    assert len({m for m, _ in drawn}) == 2 and len({c for _, c in drawn}) == 2 and len(drawn) == 4
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert r"$\eta$=0.01" in labels and r"$\eta$=1" in labels
    plots.plt.close(fig)
    fig, *_ = plots._fig3(plots._Runs([r for r in recs if r["fiber.eta"] == 1.0]))
    assert {line.get_marker() for line in fig.axes[0].lines if len(line.get_xdata())} == {"o", "None"}
    assert not any("eta" in t.get_text() for t in fig.axes[0].get_legend().get_texts())
    plots.plt.close(fig)


def write_study(d, recs):
    """Run files whose /summary holds each record's values (the report reads the summary); their
    series are white noise (4 d of steady window: halves of 2 blocks for `sem_check`)."""
    d.mkdir()
    rng = np.random.default_rng(5)

    def noise(x):
        return rng.normal(size=np.shape(x))

    for r in recs:
        kind = r["fiber.kind"]
        p = write_run(d / f"{fits._name(r)}.h5", kind=kind, L_f=r["L_f"],
                      d_f=r["L_f"] if kind == "disk" else 0.5, rigid=r["fiber.rigid"],
                      angle=r["fiber.angle"], friction=r["fiber.friction"],
                      nodes=straight(2), drag=noise, lift=noise, distance=44.0, segments=False)
        keys = ("drag_mean", "drag_sem", "lift_mean", "lift_sem", "lambda", "Rg", "chi", "Cd")
        with h5py.File(p, "r+") as f:
            f["summary"].attrs.update({k: r[k] for k in keys if k in r})


def test_report_writes_fits_csv_and_markdown(tmp_path):
    rng = np.random.default_rng(3)
    recs = flexible_study(rng, lengths=(7.5, 20.5, 30.5), etas=(1e-3, 1e-1, 10.0)) \
        + rigid_angle_study(rng)
    write_study(tmp_path / "runs", recs)
    assert cli.main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "out" / "fits.csv")))
    assert [(r["law"], r["coefficient"]) for r in rows] == [
        ("drag_cd", "Cinf"), ("drag_cd", "alpha0"), ("drag_cd", "lam_tilde"), ("lift_cl", "Cl"),
        ("lambda_chi", "alpha_lambda"), ("lambda_chi", "chi_lambda"), ("rg_chi", "chi_Rg"),
        ("rigid_drag_angle", "theta_max"), ("rigid_lift_angle", "theta_max")]
    direct = {(r.law, c.name): (r, c) for r in fits.fit_all(an.collect_runs(tmp_path / "runs"))
              for c in r.coefficients}
    for row in rows:
        res, c = direct[row["law"], row["coefficient"]]
        assert float(row["value"]) == pytest.approx(c.value, rel=1e-5)
        assert float(row["paper"]) == fits.PAPER[row["law"]][row["coefficient"]]
        assert float(row["deviation_pct"]) == pytest.approx(
            100 * (c.value - c.paper) / c.paper, rel=1e-2, abs=1e-2)
        assert int(row["n_runs"]) == (9 if row["law"] in ("drag_cd", "lift_cl", "lambda_chi",
                                                          "rg_chi") else 5)
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| drag_cd | Cinf |" in md and "| rigid_lift_angle | theta_max |" in md
    nf = md.split("## Laws not fitted")[1].split("##")[0]
    assert "**disk_factor**" in nf and "no runs selected; needs 2" in nf
    assert "**rigid_length**" in nf and "1 runs selected, 1 with a standard error" in nf
    assert "L7.5_eta0.001" in md.split("## Runs used")[1]
    assert "![fig2a_drag_vs_lambda.png]" in md and "![figA1_rigid_vs_angle.png]" in md
    assert "## Eq. 4 by bending stiffness" in md and "| 0.1 | 9 |" in md  # write_run: eta 0.1 for all
    lift = fits.sem_check(an.collect_runs(tmp_path / "runs"))[1]
    assert lift.n_runs == len(recs) and f"| F_l | {len(recs)} | {lift.ratio:.2f} |" in md


def test_report_of_a_missing_directory_is_a_one_line_error(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"warpfiber report: error: {tmp_path / 'nope'}: no such directory") and "\n" not in err


def test_report_of_runs_none_of_which_finished_is_a_one_line_error(tmp_path, capsys):
    """A directory whose only run files are a run whose writer died and a damaged file (a copy cut
    short) names what it left out (each file warned of, the first in the error) and writes no empty
    report."""
    d = tmp_path / "runs"
    d.mkdir()
    run = write_run(d / "a.h5", nodes=straight(40), drag=np.ones_like, lift=np.ones_like)
    with h5py.File(run, "r+") as f:
        f["status"] = 0  # STATUS_RUNNING
    (d / "b.h5").write_bytes(b"\x89HDF\r\n cut short")
    assert cli.main(["report", str(d)]) == 2
    *warned, err = capsys.readouterr().err.strip().splitlines()
    assert err == f"warpfiber report: error: {d}: no finished run to report (2 left out, first a.h5: " \
        "its run is killed (its writer died) (no message))"
    assert len(warned) == 2 and "b.h5 is not an HDF5 file" in warned[1]
    assert sorted(p.name for p in d.iterdir()) == ["a.h5", "b.h5"]


def test_report_of_a_directory_without_runs_is_a_one_line_error(tmp_path, capsys):
    """A directory with neither run files nor a sweep's sweep.csv (a wrong path) writes nothing."""
    (tmp_path / "notes.txt").write_text("not a run")
    assert cli.main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"warpfiber report: error: {tmp_path}: no run files (*.h5) and no sweep.csv") and "\n" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
