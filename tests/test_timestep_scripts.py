"""The time-step studies' diagnostic (validation/timestep/fiber_jitter.py): the fiber's spring
energies, the grains touching it and the spectra, against hand-computed values."""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def load():
    sys.path.insert(0, str(ROOT / "validation" / "yade"))  # the script imports the YADE exporter
    spec = importlib.util.spec_from_file_location("fiber_jitter", ROOT / "validation" / "timestep" / "fiber_jitter.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_spring_energy_of_a_stretched_and_of_a_bent_chain():
    """Three segments of rest length 1 stretched to 1.1: axial 3 k_a 0.1^2 / 2, no bending; a
    chain kinked by 30 degrees at one node and 45 at the next, at rest length: bending
    k_b (theta_1^2 + theta_2^2) / 2, no axial energy."""
    jitter = load()
    x = np.array([[0.0, 0.0], [1.1, 0.0], [2.2, 0.0], [3.3, 0.0]])
    axial, bend = jitter.spring_energy(x, k_axial=50.0, k_bend=7.0, rest=1.0)
    assert axial == pytest.approx(3 * 0.5 * 50.0 * 0.01, rel=1e-12) and bend == pytest.approx(0.0, abs=1e-12)
    a1, a2 = math.radians(30.0), math.radians(75.0)  # the second segment's and third's directions
    x = np.array([[0.0, 0.0], [1.0, 0.0], [1.0 + math.cos(a1), math.sin(a1)],
                  [1.0 + math.cos(a1) + math.cos(a2), math.sin(a1) + math.sin(a2)]])
    axial, bend = jitter.spring_energy(x, k_axial=50.0, k_bend=7.0, rest=1.0)
    assert axial == pytest.approx(0.0, abs=1e-20)
    assert bend == pytest.approx(0.5 * 7.0 * (math.radians(30.0) ** 2 + math.radians(45.0) ** 2), rel=1e-12)


def test_touching_finds_the_overlaps_across_the_period():
    """A chain from (0.2, 5) to (2.2, 5) of radius 0.1 in a box of length 10: a grain of radius
    0.5 at (1.2, 5.55) overlaps it by 0.05, one at (9.9, 5.3) touches its end (0.2, 5) across the
    period by 0.6 - sqrt(0.3^2 + 0.3^2), one at (1.2, 6) not at all."""
    jitter = load()
    nodes = np.array([[0.2, 5.0], [1.2, 5.0], [2.2, 5.0]])
    grains = np.array([[1.2, 5.55], [9.9, 5.3], [1.2, 6.0]])
    o = jitter.touching(grains, np.full(3, 0.5), nodes, 0.1, 10.0)
    assert sorted(o) == pytest.approx(sorted([0.05, 0.6 - math.hypot(0.3, 0.3)]), rel=1e-9)


def test_spectrum_puts_a_sine_at_its_frequency_with_its_power():
    """A sine of amplitude 2 at omega 400 sampled every 1e-4: the spectrum peaks at 400 (within
    one bin), its integral is the variance A^2 / 2 = 2 (Parseval: within 2 %, the Hann window
    spreads the line over the bins beside it), and all of it but the window's leakage (1e-3)
    lies above omega 100."""
    jitter = load()
    dt = 1e-4
    t = np.arange(160_000) * dt
    omega, psd = jitter.spectrum(2.0 * np.sin(400.0 * t), dt)
    d_omega = omega[1] - omega[0]
    assert abs(omega[np.argmax(psd)] - 400.0) <= d_omega
    assert psd.sum() * d_omega == pytest.approx(2.0, rel=0.02)
    assert jitter.band_energy(omega, psd, 100.0) == pytest.approx(1.0, abs=1e-3)


def test_a_heavier_fiber_keeps_its_weight_and_falls_slower():
    """`heavier(sim, 4, g)`: a free fiber's node masses four times theirs, an upward load of
    3 m_k g on each keeps its weight, so in free fall its nodes reach -g t / 4 (not -g t);
    a kinematic node keeps its infinite mass (inverse mass 0)."""
    from simkit import make_sim, straight_fiber

    jitter = load()
    kin = np.zeros(5, np.int32)
    kin[0] = 1
    for kinematic, expect in ((None, -0.1 / 4), (kin, None)):
        fiber = straight_fiber((5.0, 50.0), (1.0, 0.0), 4, kinematic=kinematic)
        sim = make_sim([[30.0, 0.5]], [0.5], fiber=fiber, box_length=60.0, dt=1e-4, gravity=(0.0, -1.0))
        jitter.heavier(sim, 4.0, 1.0)
        assert sim.m.node_mass[0, :5] == pytest.approx(4.0 * fiber["node_mass"], rel=1e-15)
        sim.step(1000)  # t = 0.1
        if expect is not None:
            assert sim.node_velocities()[:, 1] == pytest.approx(np.full(5, expect), rel=1e-9)
        else:
            assert sim.m.node_inv_mass.numpy()[0, 0] == 0.0 and sim.node_velocities()[0, 1] == 0.0


def test_summary_groups_realisations_by_mass_factor_substeps_and_step(tmp_path):
    """Three realisations at two steps, one heavier fiber's in a subfolder and two sub-stepped
    ones: per (mass factor, axial factor, sub-steps, dt) the realisations' mean ± sample sd /
    sqrt(n), the largest step first; rows of older files (no sub-steps, no lambda) count as one
    sub-step, their lambda nan."""
    import json

    jitter = load()

    def row(dt, value, **extra):
        return {"dt": dt, "fraction": dt / 1e-3, **{q: value for q in jitter.QUANTITIES}, **extra}

    for k, v in enumerate((1.0, 2.0, 3.0)):
        rows = [row(2e-4, v), row(5e-5, 10 * v)]
        del rows[0]["lambda"]
        (tmp_path / f"jitter-{k}.json").write_text(json.dumps(rows))
        if k < 2:
            (tmp_path / f"jitter-{k}-s4.json").write_text(json.dumps([row(2e-4, 5.0 + 2 * k, substeps=4)]))
    (tmp_path / "heavy").mkdir()
    (tmp_path / "heavy" / "jitter-0-m4.json").write_text(json.dumps([row(2e-4, 7.0, mass_factor=4.0)]))
    rows = jitter.records(tmp_path)
    assert sorted(r["realisation"] for r in rows) == [0, 0, 0, 0, 1, 1, 1, 2, 2]
    lines = jitter.summary(rows).splitlines()[2:]
    cols = [line.split(" | ") for line in lines]
    se = 1.0 / math.sqrt(3)  # sample sd 1 of (1, 2, 3)
    assert [c[1:3] + c[4:6] for c in cols] == [["1", "1", "0.2", "3"], ["1", "1", "0.05", "3"],
                                               ["1", "4", "0.2", "2"], ["1", "1", "0.2", "1"]]
    assert cols[0][6] == f"2 ± {se:.2g}" and cols[1][6] == f"20 ± {10 * se:.2g}"
    lam = 6 + jitter.QUANTITIES.index("lambda")
    assert cols[0][lam] == "nan ± nan" and cols[1][lam] == f"20 ± {10 * se:.2g}"
    assert cols[2][6] == f"6 ± {math.sqrt(2) / math.sqrt(2):.2g}"  # (5, 7): sd sqrt(2), n 2
    assert lines[3].startswith("| 4 | 1 | 1 |") and cols[3][6] == "7 ± nan"


def test_softer_axial_springs_stretch_a_loaded_fiber_four_times_as_far():
    """`softer_axially(sim, 0.25)`: a two-segment fiber held at its first node, pulled along its
    axis by F at its tip, settles (local damping) at an elongation 2 F / (k_a / 4) instead of
    2 F / k_a; a transverse load's deflection, set by the bending springs, does not change."""
    from simkit import make_sim, straight_fiber

    jitter = load()

    def settled(load, factor):
        kin = np.array([1, 0, 0], np.int32)
        fiber = straight_fiber((5.0, 50.0), (1.0, 0.0), 2, kinematic=kin)
        sim = make_sim([[30.0, 0.5]], [0.5], fiber=fiber, box_length=60.0, dt=2e-4, gravity=(0.0, 0.0),
                       local_damping=0.8)
        if factor != 1.0:
            jitter.softer_axially(sim, factor)
        ext = np.zeros((1, 3, 2))
        ext[0, -1] = load
        sim.d.node_f_ext.assign(ext)
        sim.step(40000)
        return sim.node_positions()[-1] - fiber["node_x"][-1], fiber

    stretch, fiber = settled((1.0, 0.0), 1.0)
    soft, _ = settled((1.0, 0.0), 0.25)
    assert stretch[0] == pytest.approx(2.0 / fiber["k_axial"], rel=1e-3)
    assert soft[0] == pytest.approx(4.0 * stretch[0], rel=1e-3)
    bend, _ = settled((0.0, 1e-3), 1.0)
    bend_soft, _ = settled((0.0, 1e-3), 0.25)
    assert bend_soft[1] == pytest.approx(bend[1], rel=1e-2)
