"""The YADE cross-validation's exporter (validation/yade/export.py): the JSON it writes holds
warpfiber's state and constants exactly, and warpfiber's side of the comparison starts from it
exactly. With YADE installed, the YADE scene built from it carries the bed's weight."""

import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpfiber.config import load_config
from warpfiber.prepare import drag_kinematics
from warpfiber.plan import time_steps
from warpfiber.scene import fiber_constants, fiber_nodes, geometric_deposit, make_scene, physics_from_config
from warpfiber.simulation import Simulation

HARNESS = Path(__file__).resolve().parents[1] / "validation" / "yade"
TINY = ["run.device=cpu", "bed.length=16", "bed.height=8", "fiber.length=3.5", "fiber.depth=4", "fiber.eta=0.3",
        "contact.young=1e5", "drag.distance=1.0", "drag.steady_from=0.5", "time.dt=auto"]


def _module(name):
    spec = importlib.util.spec_from_file_location(f"yade_harness_{name}", HARNESS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


export = _module("export")


@pytest.fixture(autouse=True)
def bed_cache(tmp_path_factory, monkeypatch):
    """The session's bed cache (test_experiment's tiny bed is the same bed)."""
    monkeypatch.setenv("WARPFIBER_CACHE", str(tmp_path_factory.getbasetemp() / "beds"))


def test_export_holds_warpfiber_state_and_constants_exactly(tmp_path):
    """Parse the JSON back: grains, radii and nodes equal the simulation's arrays bitwise (floats
    are written by repr), the constants equal warpfiber's own (fiber_constants, time_steps), and
    the simulation warpfiber's side builds from the file starts in exactly that state."""
    cfg = load_config(None, TINY)
    x, r = geometric_deposit(cfg, cfg.bed.height)
    x, r = x[x[:, 1] + r <= cfg.bed.height], r[x[:, 1] + r <= cfg.bed.height]
    nodes = fiber_nodes(cfg, (4.0, cfg.bed.height - cfg.fiber.depth))
    kin = np.ones(len(nodes), np.int32)
    sim = Simulation(make_scene(cfg, x, r, nodes, kinematic=kin), physics_from_config(cfg, 1e-4), device="cpu")
    path = tmp_path / "bed.json"
    export.write(path, export.bed_data(cfg, sim, phi=0.8125))
    cfg2, data = export.load(path)

    assert cfg2 == cfg
    np.testing.assert_array_equal(data["grain_x"], sim.grain_positions())
    np.testing.assert_array_equal(data["grain_r"], r)
    np.testing.assert_array_equal(data["node_x"], nodes)
    fc = fiber_constants(cfg)
    np.testing.assert_array_equal(data["node_mass"], fc.node_mass)
    np.testing.assert_array_equal(data["node_kinematic"], drag_kinematics(cfg, len(nodes)))
    ts = time_steps(cfg)
    dt, critical = ts.dt, ts.critical
    for key, value in [("dt", dt), ("critical_dt", critical), ("E_f", cfg.fiber.eta * cfg.contact.young),
                       ("k_axial", fc.k_axial), ("k_bend", fc.k_bend), ("rest_length", fc.rest_length),
                       ("fiber_radius", fc.radius), ("young", cfg.contact.young),
                       ("kt_ratio", cfg.contact.tangential_ratio), ("damping_ratio", cfg.contact.damping_ratio),
                       ("mu_grain", cfg.contact.friction), ("mu_fiber", cfg.fiber.friction),
                       ("velocity", cfg.drag.velocity), ("gravity", cfg.gravity.g), ("phi", 0.8125),
                       ("box_length", cfg.bed.length), ("grain_density", cfg.bed.density)]:
        assert data[key] == value, key
    # the output interval: a whole number of steps that is the 0.05 d asked for, up to one step
    assert abs(data["sample_disp"] - cfg.output.sample_every) <= 0.5 * cfg.drag.velocity * dt
    assert data["sample_disp"] == data["steps_per_sample"] * cfg.drag.velocity * dt

    again = export.warpfiber_simulation(cfg2, data)
    np.testing.assert_array_equal(again.grain_positions(), sim.grain_positions())
    np.testing.assert_array_equal(again.node_positions(), nodes)
    assert not again.grain_velocities().any() and again.m.physics[0].dt == dt
    # the drive is on: the middle node moves at v along +x, the others are free
    v = again.node_velocities()
    mid = data["driven_node"]
    assert v[mid].tolist() == [cfg.drag.velocity, 0.0] and not np.delete(v, mid, axis=0).any()


DISK = ["fiber.kind=disk", "fiber.disk_diameter=2", "fiber.friction=0.3"]  # mu_fiber below mu_grain: YADE's min


def test_disk_export_is_a_kinematic_sphere_of_radius_D_over_2(tmp_path):
    """A disk (D = 2) exports as its kind and D, radius D/2, lambda = D as fiber_length, two
    coincident nodes at its centre, both kinematic, of half its sphere's mass rho 4/3 pi (D/2)^3
    each; the simulation warpfiber's side builds from the file moves both nodes at v along +x
    and counts them infinitely heavy (inverse mass 0: a grain-disk contact's m_eff is the grain's)."""
    cfg = load_config(None, TINY + DISK)
    export.check_supported(cfg)  # a disk is supported
    x, r = geometric_deposit(cfg, cfg.bed.height)
    keep = x[:, 1] + r <= cfg.bed.height - 3.0  # clear of the disk at depth 2 (centre y = 6, R = 1)
    nodes = fiber_nodes(cfg, (4.0, cfg.bed.height - 2.0))
    sim = Simulation(make_scene(cfg, x[keep], r[keep], nodes, kinematic=np.ones(2, np.int32)),
                     physics_from_config(cfg, 1e-4), device="cpu")
    path = tmp_path / "bed.json"
    export.write(path, export.bed_data(cfg, sim, phi=0.8))
    _, data = export.load(path)
    assert (data["kind"], data["disk_diameter"], data["fiber_radius"], data["fiber_length"]) == ("disk", 2.0, 1.0, 2.0)
    assert data["node_x"].tolist() == [[4.0, 6.0], [4.0, 6.0]] and data["node_kinematic"].tolist() == [1, 1]
    assert data["node_mass"].tolist() == pytest.approx([0.5 * cfg.bed.density * 4.0 / 3.0 * math.pi] * 2, rel=1e-15)
    again = export.warpfiber_simulation(cfg, data)
    assert again.node_velocities().tolist() == [[cfg.drag.velocity, 0.0]] * 2
    assert not again.m.node_inv_mass.numpy().any()


def test_export_refuses_what_the_yade_model_lacks():
    """gamma (an absolute c_n), a top wall and a rigid fiber have no counterpart in yade_run.py."""
    for override, key in [("contact.gamma=0.3", "contact.gamma"), ("bed.top_pressure=10", "bed.top_pressure"),
                          ("fiber.rigid=true", "fiber.rigid")]:
        with pytest.raises(ValueError, match=key):
            export.check_supported(load_config(None, TINY + [override]))


needs_yade = pytest.mark.skipif(shutil.which("yade") is None,
                                reason="YADE is not installed (validation/yade/install.sh; CI has no YADE)")


def yade(bed: Path, out: Path, *mode: str) -> dict:
    subprocess.run(["yade", "-n", "-x", str(HARNESS / "yade_run.py"), str(bed), str(out), *mode],
                   check=True, capture_output=True, timeout=300)
    z = np.load(out)
    return {k: z[k] for k in z.files}


@pytest.fixture
def relaxed_bed(tmp_path):
    """The tiny bed prepared by warpfiber (fiber inserted, relaxed), exported."""
    path = tmp_path / "bed.json"
    export.write(path, export.export_prepared(load_config(None, TINY)))
    return path, json.loads(path.read_text())


@needs_yade
def test_yade_scene_has_the_paper_constants(relaxed_bed, tmp_path):
    """The constants YADE computed for each kind of contact (its Ip2 functors, gridConnection)
    are warpfiber's: k_n = 2 E_c r_i r_j / (r_i + r_j) (a floor: 2 E_c r_i), k_t = (2/7) k_n,
    c_n = 2 zeta sqrt(k_n m_eff) between grains and with the floor, the fiber's k_a = E_f A_f / l_f
    and k_b = E_f I_f / l_f, and its node masses; the grain-fiber law is YADE's undamped one."""
    path, data = relaxed_bed
    z = yade(path, tmp_path / "inspect.npz", "inspect")
    rep = json.loads(str(z["report"]))
    E, kt, zeta = data["young"], data["kt_ratio"], data["damping_ratio"]
    for kind, law in [("Sphere-Sphere", "Law2_ScGeom_FrictViscoPhys_CundallStrackVisco"),
                      ("Box-Sphere", "Law2_ScGeom_FrictViscoPhys_CundallStrackVisco"),
                      ("Sphere-GridConnection", "Law2_ScGridCoGeom_FrictPhys_CundallStrack")]:
        c = rep[kind]
        r1, r2 = c["radii"]
        m1, m2 = c["masses"]
        kn = 2 * E * r2 if math.isinf(r1) else 2 * E * r1 * r2 / (r1 + r2)
        m_eff = m2 if math.isinf(m1) else m1 if math.isinf(m2) else m1 * m2 / (m1 + m2)
        assert c["law"] == law, kind
        assert c["kn"] == pytest.approx(kn, rel=1e-9), kind  # the floor's is 2 E r (1 - 1e-12)
        assert c["ks"] == pytest.approx(kt * c["kn"], rel=1e-12), kind
        if kind != "Sphere-GridConnection":  # YADE's grain-connection law has no dashpot
            assert c["cn"] == pytest.approx(2 * zeta * math.sqrt(kn * m_eff), rel=1e-9), kind
    bond = rep["GridNode-GridNode"]
    l_f, d_f = data["rest_length"], 2 * data["fiber_radius"]
    assert bond["kn"] == pytest.approx(data["k_axial"], rel=1e-9)
    assert bond["kr"] == pytest.approx(data["k_bend"], rel=1e-9)
    assert bond["ks"] == pytest.approx(12 * data["E_f"] * math.pi * d_f**4 / 64 / l_f**3, rel=1e-9)
    np.testing.assert_allclose(z["node_mass"], data["node_mass"], rtol=1e-12)


@needs_yade
def test_yade_disk_contact_has_warpfibers_constants(tmp_path):
    """The tiny bed with a disk (D = 2, fiber.friction 0.3 under the grains' 0.6) prepared by
    warpfiber, exported, one YADE step: the grain-disk contact (a sphere-sphere one of YADE's
    FrictViscoPhys law) has warpfiber's grain-fiber constants, k_n = 2 E_c r_i R / (r_i + R) with
    R = D/2, k_t = (2/7) k_n, mu = mu_fiber (YADE takes the smaller friction angle: a disk of the
    grains' material would give 0.6), c_n = 2 zeta sqrt(k_n m_i) with m_i the grain's mass
    rho 4/3 pi r_i^3 (the disk, every DOF blocked, is not dynamic in YADE; a dynamic disk of its own
    mass 8 m would give m_eff = 8 m_i / (m_i + 8), c_n 4-7% lower for these grains); YADE's disk is
    a sphere of the disk's mass; `drag damped` (warpfiber's dashpot added to grain-fiber contacts)
    is refused for it. Tolerance 1e-12: the same formulas in double precision."""
    path = tmp_path / "bed.json"
    export.write(path, export.export_prepared(load_config(None, TINY + DISK)))
    data = json.loads(path.read_text())
    z = yade(path, tmp_path / "inspect.npz", "inspect")
    c = json.loads(str(z["report"]))["Sphere-Disk"]
    (r, R), (m, m_disk) = c["radii"], c["masses"]
    E, zeta = data["young"], data["damping_ratio"]
    kn = 2 * E * r * R / (r + R)
    assert c["law"] == "Law2_ScGeom_FrictViscoPhys_CundallStrackVisco" and R == data["fiber_radius"] == 1.0
    assert c["kn"] == pytest.approx(kn, rel=1e-12)
    assert c["ks"] == pytest.approx(data["kt_ratio"] * kn, rel=1e-12)
    assert c["mu"] == pytest.approx(data["mu_fiber"], rel=1e-12) and data["mu_fiber"] < data["mu_grain"]
    assert math.isinf(m_disk) and m == pytest.approx(data["grain_density"] * 4 / 3 * math.pi * r**3, rel=1e-12)
    assert c["cn"] == pytest.approx(2 * zeta * math.sqrt(kn * m), rel=1e-12)
    np.testing.assert_allclose(z["node_mass"], sum(data["node_mass"]), rtol=1e-12)
    r = subprocess.run(["yade", "-n", "-x", str(HARNESS / "yade_run.py"), str(path), str(tmp_path / "z.npz"), "drag",
                        "damped"], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "damped already" in r.stdout + r.stderr  # its contacts have the dashpot


@needs_yade
def test_yade_scene_floor_carries_the_weight(relaxed_bed, tmp_path):
    """YADE on the exported relaxed bed, fiber held rigid, 1000 steps (0.2 time units): the floor
    plus the fiber carry the grains' weight within 2%. warpfiber relaxed the bed to 1% and YADE
    starts it without tangential history, so it settles a little (the time average of that
    transient stays inside the other 1%); missing floor contacts or grains lost from the
    scene would be off by far more."""
    path, data = relaxed_bed
    z = yade(path, tmp_path / "static.npz", "static", "1000")
    weight = sum(4.0 / 3.0 * math.pi * r**3 * data["grain_density"] for r in data["grain_r"]) * data["gravity"]
    assert float(z["weight"]) == pytest.approx(weight, rel=1e-12)
    assert int(z["steps"]) == 1000
    support = float(z["floor"]) - float(z["fiber_up"])  # the fiber pushes down what the grains push up
    assert support / weight - 1.0 == pytest.approx(0.0, abs=0.02)


@needs_yade
def test_yade_drag_stops_when_the_fiber_blows_up(relaxed_bed, tmp_path):
    """At 30 times the bed's time step (far above the fiber's critical step) YADE's fiber blows
    up: the drag stops at once with a message instead of stepping on with bodies far out of the
    cell (which YADE's collider then takes hours over)."""
    path, data = relaxed_bed
    data.update(dt=30 * data["dt"], steps_per_sample=1, n_samples=200)
    path.write_text(json.dumps(data))
    r = subprocess.run(["yade", "-n", "-x", str(HARNESS / "yade_run.py"), str(path), str(tmp_path / "z.npz"), "drag"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "yade drag: the fiber blew up at" in r.stdout + r.stderr
    assert not (tmp_path / "z.npz").exists()


bending = _module("bending")


@needs_yade
def test_yade_cantilever_is_the_beam(tmp_path):
    """YADE's GridNode / GridConnection fiber of the YADE bed (8 segments, E_f = 3e4), clamped
    (position and rotation) at node 0, and at nodes 0 and 1, a small tip load (deflection ~1e-3
    of the beam): the tip moves F L^3 / (3 E I) with L = 8 l_f and 7 l_f. Our reading of YADE's
    bond (k_r = E I / l on the relative rotation, k_s = 12 E I / l^3 between the nodes with lever
    arms l / 2) makes each connection the exact cubic beam element, so node loads give beam theory
    up to geometric nonlinearity (~1e-6) and the convergence test (1e-7 of the deflection). 1e-4
    is far inside what a discretisation error would show: warpfiber's hinge chain with the nodes
    0, 1 clamp deflects 22% more than the beam of 7 l_f, and a node-load error of order 1/M^2 at
    M = 7 or 8 is 1.5-2%."""
    fib = bending.make_fiber(*bending.FIBERS[0])
    assert fib.n_seg == 8
    cases = [c for c in bending.cases(fib) if c.name.startswith("cantilever")]
    assert [c.hold[:2] for c in cases] == [["clamp", "free"], ["clamp", "clamp"]]
    assert bending.run_yade(cases, tmp_path).wait(timeout=120) == 0
    z = np.load(tmp_path / "yade.npz")
    for k, (case, free) in enumerate(zip(cases, (8, 7))):
        force = -case.force[-1, 1]
        tip = fib.nodes[-1, 1] - z[f"nodes_{k}"][-1, 1]
        assert float(z[f"speed_{k}"]) < case.tol  # static
        assert tip == pytest.approx(force * (free * fib.l_f) ** 3 / (3 * fib.EI), rel=1e-4), case.name


# ---- compare.py's code selection and realisation statistics (no drags) ----------------------
def test_compare_codes_option_and_realisation_means():
    """--codes takes warpfiber and/or yade (anything else: exit 2, as argparse does). The means
    over realisations carry the standard error of their spread, s / sqrt(n): F_l of 50, 54, 58
    gives 54 ± 4/sqrt(3) = 54 ± 2.3; one code has no deviation columns, two codes give
    Δ = (b − a) / a (a YADE 10% above warpfiber: +10.0%)."""
    compare = _module("compare")
    with pytest.raises(SystemExit) as e:
        compare.main(["bed.toml", "--out", "unused", "--codes", "lammps"])
    assert e.value.code == 2
    keys = ("drag_mean", "lift_mean", "lambda", "Rg", "Cl")
    wf = [dict.fromkeys(keys, x) for x in (50.0, 54.0, 58.0)]
    one = compare.realisations_table([(f"r{k}", s) for k, s in enumerate(wf)], ["warpfiber"])
    assert "| F_l | 54 ± 2.3 |\n" in one and "Δ" not in one
    yd = [{k: 1.1 * v for k, v in s.items()} for s in wf]
    two = compare.realisations_table([(f"r{k}", a, b) for k, (a, b) in enumerate(zip(wf, yd))], ["warpfiber", "yade"])
    assert "| F_l | 54 ± 2.3 | 59.4 ± 2.5 | +10.0 | +1.6 |\n" in two  # 5.4 / hypot(2.31, 2.54)


def test_compare_tables_a_disk_by_its_forces_and_drag_coefficient():
    """A disk's summaries (kind "disk") are tabulated by F_d, F_l and C_d (its lambda is D, and
    R_g, C_l measure nothing): F_d of 60 and 70 for warpfiber, YADE 5% above: 65 ± 5 against
    68.25 ± 5.25, +5.0%, +0.4 combined s.e.; a fiber's table keeps λ, R_g and C_l."""
    compare = _module("compare")
    keys = ("drag_mean", "lift_mean", "lambda", "Rg", "Cd", "Cl")
    wf = [dict(dict.fromkeys(keys, x), kind="disk") for x in (60.0, 70.0)]
    yd = [{k: 1.05 * v if k != "kind" else v for k, v in s.items()} for s in wf]
    t = compare.realisations_table([(f"r{k}", a, b) for k, (a, b) in enumerate(zip(wf, yd))], ["warpfiber", "yade"])
    assert t.startswith("| realisation | F_d wf | F_d YADE | F_l wf | F_l YADE | C_d wf | C_d YADE |\n")
    assert "| F_d | 65 ± 5 | 68.25 ± 5.2 | +5.0 | +0.4 |\n" in t and "R_g" not in t and "C_l" not in t
    fiber = compare.realisations_table([("r0", {k: v for k, v in wf[0].items() if k != "kind"})], ["warpfiber"])
    assert "λ wf" in fiber and "C_l wf" in fiber


def test_over_beds_tabulates_both_codes_and_names_the_beds_without_yade(tmp_path, capsys):
    """over_beds.py over three compare.py directories: two with both codes' summaries (F_l 50 and
    58, YADE 10% above: means 54 ± 4 and 59.4 ± 4.4, +10.0%, +0.9 combined s.e.), one where YADE's
    fiber blew up (its log's line is the reason) and warpfiber has no file either; a directory that
    does not exist is refused (exit 2)."""
    over_beds = _module("over_beds")
    keys = ("drag_mean", "lift_mean", "lambda", "Rg", "Cd", "Cl")
    for name, x in (("seedA", 50.0), ("seedB", 58.0)):
        wf = dict.fromkeys(keys, x)
        yd = {k: 1.1 * v for k, v in wf.items()}
        (tmp_path / name).mkdir()
        summary = {"codes": ["warpfiber", "yade"], "runs": [["bed", wf, yd]]}
        (tmp_path / name / "summary.json").write_text(json.dumps(summary))
    (tmp_path / "seedC").mkdir()
    log = "Welcome to Yade\nyade drag: the fiber blew up at 20.02 d (a node)\n"
    (tmp_path / "seedC" / "yade-0.log").write_text(log)
    dirs = [str(tmp_path / n) for n in ("seedA", "seedB", "seedC")]
    assert over_beds.main(dirs + ["--out", str(tmp_path / "t.md")]) == 0
    t = (tmp_path / "t.md").read_text()
    assert "Beds with both codes' results: 2 of 3." in t
    assert "| F_l | 54 ± 4 | 59.4 ± 4.4 | +10.0 | +0.9 |" in t
    assert "warpfiber over all its 2 beds" in t
    assert "- seedC: yade drag: the fiber blew up at 20.02 d (a node)" in t
    assert over_beds.main([str(tmp_path / "nowhere")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_compare_reuse_refuses_a_bed_exported_with_another_config(tmp_path, capsys):
    """--reuse keeps OUT/bed.json; asked for another config than the one it was exported with (a
    --set that the kept bed would silently ignore), compare stops at once with exit 2 naming the
    keys, before any drag. With the same config it is the committed YADE bed's (no error)."""
    compare = _module("compare")
    shutil.copy(HARNESS / "yade-bed.json", tmp_path / "bed.json")
    config = str(HARNESS / "bed.toml")
    assert compare.main([config, "--out", str(tmp_path), "--reuse", "--set", "time.dt=1e-4", "--codes", "warpfiber"]) == 2
    err = capsys.readouterr().err
    assert "time.dt" in err and "--reuse" in err and len(err.strip().splitlines()) == 1
