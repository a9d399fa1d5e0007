"""The lift studies' scripts (validation/lift/): means over realisations, refits from a sweep's table, the
fibers' tilt and the bed's stress."""

import csv
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

LIFT = Path(__file__).resolve().parents[1] / "validation" / "lift"


def load(name):
    spec = importlib.util.spec_from_file_location(f"lift_{name}", LIFT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_groups_give_means_standard_errors_and_differences_in_them():
    """Two variants of three runs each: the means, the standard errors (sample sd / sqrt 3) and
    the second's difference in % and in combined standard errors, as computed by hand; failed
    runs are left out."""
    groups = load("groups")
    keys = [q for q, _ in groups.QUANTITIES]

    def row(variant, cl, status="finished"):
        return {"v": variant, "status": status, **{k: str(cl) for k in keys}}

    rows = [row("a", 1.0), row("a", 2.0, status="resumed"), row("a", 3.0, status="skipped"), row("b", 3.0),
            row("b", 4.0), row("b", 5.0),
            row("b", 99.0, status="failed")]
    lines = groups.table(rows, ["v"]).splitlines()
    assert len(lines) == 4
    se = 1.0 / math.sqrt(3)  # sample sd 1 of (1, 2, 3)
    a, b = lines[2].split(" | "), lines[3].split(" | ")
    assert a[1] == "3" and a[-1].startswith(f"2 ± {se:.2g}")
    assert b[1] == "3" and b[-1].startswith(f"4 ± {se:.2g} (+100.0%, {2 / math.hypot(se, se):+.1f} σ)")


def test_paired_runs_of_two_sweeps_give_their_relative_differences(tmp_path):
    """--against: runs of the same name in two sweeps, paired; each quantity's B / A - 1 per run
    and their mean ± standard error; runs failed in either sweep, only in one, or with a lever arm
    lambda^2 / R_g below --min-arm are left out."""
    groups = load("groups")
    keys = [q for q, _ in groups.QUANTITIES]

    def row(name, value, status="finished", lam=2.0):
        return {"name": name, "status": status, "chi": "0.2", **{k: str(value) for k in keys}, "lambda": str(lam),
                "Rg": "1.0", "drag_sem": "0.1", "lift_sem": "0.1"}

    a = [row("r1", 1.0), row("r2", 2.0), row("r3", 1.0), row("r4", 1.0, status="failed"), row("short", 1.0, lam=1.0),
         row("only_a", 1.0)]
    b = [row("r1", 1.1), row("r2", 2.6), row("r3", 1.2), row("r4", 5.0), row("short", 9.0)]
    lines = groups.paired(a, b, min_arm=3.0).splitlines()
    assert [line.split(" | ")[0] for line in lines[2:6]] == ["| r1", "| r2", "| r3", "| mean ± s.e. (3 runs)"]
    cl = [float(line.split(" | ")[-1].split("%")[0].split(" ±")[0]) for line in lines[2:6]]
    assert cl == pytest.approx([10.0, 30.0, 20.0, 20.0])  # C_l: +10%, +30%, +20%; mean +20%
    assert lines[5].endswith(f"+20.0 ± {100 * 0.1 / math.sqrt(3):.1f}% |")  # sample sd 10% / sqrt 3
    # z: differences 0.1, 0.6, 0.2 over sqrt(0.1^2 + 0.1^2) = 0.707, 4.243, 1.414
    z = [0.1 / math.hypot(0.1, 0.1), 0.6 / math.hypot(0.1, 0.1), 0.2 / math.hypot(0.1, 0.1)]
    mean, rms = sum(z) / 3, math.sqrt(sum(v * v for v in z) / 3)
    assert lines[-1] == (f"z = (B − A) / √(s_A² + s_B²) over the 3 runs: F_d mean {mean:+.2f}, rms {rms:.2f}; "
                         f"F_l mean {mean:+.2f}, rms {rms:.2f} (rms 1 ± {1 / math.sqrt(6):.2f} where the runs' "
                         "standard errors hold)")
    assert groups.paired(a, b, min_arm=100.0).startswith("no run finished in both")
    assert groups.plot_pairs(a, b, tmp_path / "pairs.png", min_arm=3.0) == 3  # the same three runs drawn
    assert (tmp_path / "pairs.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="no run finished in both"):
        groups.plot_pairs(a, b, tmp_path / "none.png", min_arm=100.0)


def test_paired_on_columns_pairs_runs_named_differently():
    """--against with --on COLS: runs paired by their values in those columns (1 and 1.0 one
    value), whatever their names; two runs of one sweep with the same values are refused."""
    groups = load("groups")
    keys = [q for q, _ in groups.QUANTITIES]

    def row(name, length, eta, value):
        return {"name": name, "status": "finished", "chi": "0.2", "fiber.length": length, "fiber.eta": eta,
                **{k: str(value) for k in keys}, "lambda": "2.0", "Rg": "1.0"}

    a = [row("length=7.5,eta=1", "7.5", "1", 1.0), row("length=7.5,eta=10,dt=1e-05", "7.5", "10", 2.0)]
    b = [row("eta=10,fiber_substeps=8,length=7.5", "7.5", "10.0", 3.0), row("eta=1,fiber_substeps=4,length=7.5", "7.5",
                                                                             "1.0", 1.5)]
    assert groups.paired(a, b).startswith("no run finished in both")  # by name: none
    lines = groups.paired(a, b, on=["fiber.length", "fiber.eta"]).splitlines()
    assert [line.split(" | ")[0] for line in lines[2:4]] == ["| length=7.5,eta=1", "| length=7.5,eta=10,dt=1e-05"]
    assert [float(line.split(" | ")[2].rstrip("%")) for line in lines[2:4]] == pytest.approx([50.0, 50.0])
    with pytest.raises(ValueError, match="share"):
        groups.paired(a + [row("again", "7.5", "1.0", 1.0)], b, on=["fiber.length", "fiber.eta"])
    with pytest.raises(ValueError, match="no column"):
        groups.paired(a, b, on=["fiber.angle"])


def law_rows(P: float, Cl: float, scale: float = 1.0) -> list[dict]:
    """sweep.csv rows (text cells) of ten runs (eta 0.1 and 1, L_f 4-18 d) that follow the paper's
    shape laws (Eqs. 6, 7) and drag law (Eq. 3) at rho g h = P m g / d^2 and a lift of C_l = Cl,
    their forces (and C_d, C_l) times scale; standard errors 1 m g."""
    from warpfiber import analysis as an
    rows = []
    for eta in (0.1, 1.0):
        for L in (4.0, 6.0, 9.0, 13.0, 18.0):
            chi = eta * (10.0 / L) ** 3
            lam = 0.5 * L * (1 - 0.85 * math.exp(-chi / 0.17))
            rg = L / math.sqrt(12) * (1 - 0.5 * math.exp(-chi / 0.13))
            cd = float(an.cd_law(lam, Cinf=3.8, alpha0=2.6, lam_tilde=2.0))
            rows.append({"name": f"length={L:g},eta={eta:g}", "fiber.length": repr(L), "fiber.eta": repr(eta),
                         "status": "finished", "drag_mean": repr(scale * cd * P * lam), "drag_sem": "1.0",
                         "lift_mean": repr(scale * Cl * P * lam ** 2 / rg), "lift_sem": "1.0", "lambda": repr(lam),
                         "Rg": repr(rg), "chi": repr(chi), "Cd": repr(scale * cd), "Cl": repr(scale * Cl)})
    return rows


def test_fit_refits_the_laws_a_sweep_table_was_made_from():
    """--fit: a table of runs that follow the paper's shape and drag laws and a lift of C_l = 2.5
    exactly, at rho g h = 11 m g / d^2, refits to those coefficients (the pressure recovered from
    each run's C_d), for all runs and for each eta apart; an interrupted run is left out."""
    groups = load("groups")
    P, Cl = 11.0, 2.5
    rows = law_rows(P, Cl)
    rows.append({**rows[0], "name": "interrupted", "status": "interrupted", "lift_mean": "1e9"})
    recs = groups.records(rows)
    assert len(recs) == 10 and all(r["rho_g_h"] == pytest.approx(P, rel=1e-12) for r in recs)
    out = groups.refit(rows)
    values = {c[1]: float(c[2]) for c in (line.split(" | ") for line in out.splitlines())
              if len(c) > 4 and c[1] in ("Cinf", "alpha0", "lam_tilde", "Cl", "alpha_lambda", "chi_Rg")}
    assert values == pytest.approx({"Cinf": 3.8, "alpha0": 2.6, "lam_tilde": 2.0, "Cl": Cl, "alpha_lambda": 0.85,
                                    "chi_Rg": 0.13}, rel=1e-3)
    by_eta = [line.split(" | ") for line in out.split("## Eq. 4 by bending stiffness")[1].splitlines()
              if line.startswith("| 0.1 ") or line.startswith("| 1 ")]
    assert [(c[0], c[1], float(c[2])) for c in by_eta] == [("| 0.1", "5", pytest.approx(Cl)),
                                                          ("| 1", "5", pytest.approx(Cl))]


def test_fit_of_several_tables_counts_each_realisation(tmp_path, capsys):
    """--fit of two tables (two realisations of the same runs, the same names): every run of both
    counted, --only keeping the runs whose names match; the refit recovers the laws the tables were
    made from. Several tables without --fit are refused."""
    groups = load("groups")
    P, Cl = 11.0, 2.5
    paths = []
    for k, scale in enumerate((1.02, 0.98)):  # realisations 2 % above and below the laws
        rows = law_rows(P, Cl, scale) + [{**law_rows(P, Cl)[0], "name": "length=4,eta=10", "lift_mean": "1e9"}]
        paths.append(tmp_path / f"sweep{k}.csv")  # the last run not --only's
        with open(paths[-1], "w", newline="") as f:
            out = csv.DictWriter(f, fieldnames=list(rows[0]))
            out.writeheader()
            out.writerows(rows)
    assert groups.main([str(p) for p in paths] + ["--fit", "--only", "*,eta=0.1", "--only", "*,eta=1"]) == 0
    out = capsys.readouterr().out
    values = {c[1]: (float(c[2]), c[7]) for c in (line.split(" | ") for line in out.splitlines())
              if len(c) > 8 and c[1] in ("Cinf", "Cl")}
    # the two realisations' mean is the law: C_d within the +-2 % spread's effect, C_l exactly
    assert values["Cinf"][0] == pytest.approx(3.8, rel=1e-3) and values["Cinf"][1] == "20"
    assert values["Cl"][0] == pytest.approx(Cl, rel=1e-3) and values["Cl"][1] == "20"
    with pytest.raises(SystemExit):
        groups.main([str(p) for p in paths] + ["--by", "fiber.eta"])
    assert "several tables only with --fit or --against" in capsys.readouterr().err


def test_window_tilts_follow_a_turning_fiber():
    """tilt.py's course of the tilt: a straight fiber of 20 nodes (0.5 d apart) turning from 30
    to 60 degrees from the vertical over 60 d of displacement, sampled every 0.05 d, gives each
    10-d window's middle angle (the angle of the window's mean end-to-end vector: within 0.01
    degrees of the mean angle over a 5-degree turn)."""
    tilt = load("tilt")
    x = np.arange(0.0, 60.0 + 1e-9, 0.05)
    theta = np.radians(30.0 + 0.5 * x)
    s = (np.arange(20) - 9.5) * 0.5
    nodes = np.stack([np.sin(theta)[:, None] * s, np.cos(theta)[:, None] * s], axis=2)
    got = tilt.window_tilts(x, nodes, 10.0, 60.0)
    assert got == pytest.approx([32.5 + 5.0 * k - 0.0125 for k in range(6)], abs=0.01)


def test_bed_stress_of_a_prepared_bed_is_hydrostatic_in_the_vertical(tmp_path, monkeypatch):
    """A relaxed bed carries its weight: sigma_yy over the band 0.2-0.8 L_y is rho g times the
    band's mean depth, rho = phi rho_g (within 10%: the band's phi and the surface's roughness),
    and K0 = sigma_xx / sigma_yy lies in (0.2, 5), which holds the Rankine active and passive
    limits of any friction angle up to 40 degrees."""
    from warpfiber.config import load_config
    from warpfiber.prepare import prepare_run

    monkeypatch.setenv("WARPFIBER_CACHE", str(tmp_path))
    stress = load("bed_stress")
    cfg = load_config(None, ["bed.length=40", "bed.height=12", "fiber.length=3.5", "fiber.depth=6",
                             "contact.young=1e5", "time.dt=auto"])
    sim, bed, _ = prepare_run(cfg, "cpu")
    s = stress.bed_stress(sim, cfg)
    depth = cfg.bed.height * (1.0 - 0.5 * sum(stress.BAND))
    rho = s["phi"] * 4.0 / math.pi  # mass per area: a grain of d = 1 has mass 1 and section pi / 4
    assert s["syy"] == pytest.approx(rho * depth, rel=0.1)
    assert 0.2 < s["K0"] < 5.0
    assert 2.0 < s["contacts_per_grain"] < 6.0


def test_correlations_find_the_property_the_lift_follows_within_variants():
    """Synthetic beds of three variants: C_l = 1 + 0.5 K0 + noise, the variants offset in both
    phi and C_l (so phi correlates with C_l over all beds), phi's scatter within a variant
    unrelated to C_l. Within the variants K0's slope is recovered within 3 of its standard errors
    and phi's correlation vanishes (|r| < 0.35: 2.6 sigma of a null r over 60 beds in 3 variants, sd 1 / sqrt(56))."""
    import numpy as np

    stress = load("bed_stress")
    rng = np.random.default_rng(1)
    rows = []
    for g, (phi0, cl0) in enumerate(((0.78, 0.0), (0.80, 0.3), (0.82, 0.6))):
        for _ in range(20):
            k0 = 0.8 + 0.05 * rng.standard_normal()
            rows.append({"variant": str(g), "phi": phi0 + 0.003 * rng.standard_normal(), "K0": k0,
                         "fabric": rng.standard_normal(), "contacts_per_grain": 3 + rng.standard_normal(),
                         "Cl": 1.0 + cl0 + 0.5 * k0 + 0.01 * rng.standard_normal()})
    c = {r["property"]: r for r in stress.correlations(rows)}
    assert c["phi"]["r"] > 0.8 and abs(c["phi"]["r_within"]) < 0.35
    assert abs(c["K0"]["slope"] - 0.5) < 3 * c["K0"]["slope_se"] and c["K0"]["r_within"] > 0.9
    assert c["K0"]["n"] == 60 and c["K0"]["variants"] == 3


def test_variant_means_and_the_lift_plot(tmp_path):
    """Each variant's mean ± standard error of its beds (sample sd / sqrt n), as by hand, in order
    of first appearance; --plot's figure is drawn from them into a PNG."""
    stress = load("bed_stress")
    keys = stress.PROPERTIES + ("Cl",)
    rows = [{"variant": v, **{k: x for k in keys}} for v, x in (("b", 1.0), ("a", 5.0), ("b", 2.0), ("b", 3.0))]
    m = stress.variant_means(rows, keys)
    assert list(m) == ["b", "a"]
    assert m["b"]["K0"] == pytest.approx((2.0, 1.0 / math.sqrt(3)))
    assert m["a"]["Cl"][0] == 5.0 and math.isnan(m["a"]["Cl"][1])
    stress.plot_lift(rows, tmp_path / "lift.png")
    assert (tmp_path / "lift.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_windows_pair_runs_by_name_and_show_where_a_difference_arises(tmp_path, capsys):
    """Two sets of three runs (two flexible, one stiff): the second's drag 10 % higher from 20 d on
    in the flexible runs, its lift 2 m g lower in the stiff one throughout; the windows' drag ratios
    and lift differences are those, the unpaired run is left out, and sets without a common name are an error."""
    from test_analysis import straight, write_run

    windows = load("windows")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for name, eta in (("f1", 1e-3), ("f2", 0.1), ("s", 10.0), ("only_a", 0.1)):
        write_run(tmp_path / "a" / f"{name}.h5", nodes=straight(5), eta=eta, drag=lambda x: 100 + 0 * x,
                  lift=lambda x: 40 + 0 * x)
        if name != "only_a":
            up = 1.1 if eta < 1 else 1.0
            write_run(tmp_path / "b" / f"{name}.h5", nodes=straight(5), eta=eta,
                      drag=lambda x, up=up: np.where(x > 20, 100 * up, 100.0),
                      lift=lambda x, eta=eta: (38.0 if eta >= 1 else 40.0) + 0 * x)
    pairs = windows.paired([tmp_path / "a"], tmp_path / "b")
    assert [len(v) for v in pairs["flexible"].values()] == [2] * 4 and len(pairs["stiff"][0.0, 10.0]) == 1
    assert pairs["flexible"][0.0, 10.0] == [(0.0, 0.0)] * 2
    assert pairs["flexible"][40.0, 60.0] == [pytest.approx((0.1, 0.0))] * 2
    assert pairs["stiff"][40.0, 60.0] == [pytest.approx((0.0, -2.0))]
    assert windows.main([str(tmp_path / "a"), "--against", str(tmp_path / "b")]) == 0
    assert "| flexible | 40–60 | 2 | +10.0 ± 0.0 % | +0.0 ± 0.0 |" in capsys.readouterr().out
    assert windows.main([str(tmp_path / "b"), "--against", str(tmp_path / "a" / "x")]) == 2
    assert "no run file" in capsys.readouterr().err
