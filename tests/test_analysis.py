"""Tests of warpfiber.analysis and warpfiber.plots on synthetic HDF5 run files (SPEC §4)."""
import math
import sys
import types
from pathlib import Path

import h5py
import numpy as np
import pytest

from warpfiber import analysis as an
from warpfiber import plots

D_F = 0.5
L_SEG = D_F * (1 + 1e-3)
RHO, G = 0.81 * 6 / math.pi, 1.0


def straight(n_seg, l=L_SEG, angle=90.0):
    """Straight chain of n_seg+1 nodes, centred on the origin, at `angle` deg from +x."""
    s = (np.arange(n_seg + 1) - n_seg / 2) * l
    a = math.radians(angle)
    return np.stack([s * math.cos(a), s * math.sin(a)], axis=1)


def folded(m, l=L_SEG):
    """Hairpin: two arms of m nodes spacing l along y, a distance l apart in x (2m nodes)."""
    up = np.stack([np.zeros(m), np.arange(m) * l], axis=1)
    down = np.stack([np.full(m, l), np.arange(m)[::-1] * l], axis=1)
    return np.concatenate([up, down])


def write_run(path, *, nodes, drag, lift, kind="fiber", L_f=20.5, d_f=D_F, eta=0.1, h=22.0,
              angle=90.0, rigid=False, friction=0.6, dx=0.05, distance=60.0, attrs=True,
              segments=True):
    """Synthetic run file following SPEC §4. drag/lift: callables of displacement."""
    x = np.arange(0.0, distance + dx / 2, dx)
    n = len(x)
    nodes = np.broadcast_to(np.asarray(nodes, float), (n, *np.shape(nodes))).copy()
    nodes[:, :, 0] += x[:, None]  # the fiber moves with the drag
    fib = f'kind = "{kind}"\nlength = {L_f}\ndiameter = {d_f}\neta = {eta}\ndepth = {h}\n' \
          f'angle = {angle}\nrigid = {str(rigid).lower()}\nfriction = {friction}\n'
    if kind == "disk":
        fib += f"disk_diameter = {d_f}\n"
    config = f'[run]\nname = "{path.stem}"\n[fiber]\n{fib}[drag]\ndistance = {distance}\n' \
             'steady_from = 40.0\n[gravity]\ng = 1.0\n'
    with h5py.File(path, "w") as f:
        f.attrs.update(config=config, version="test", device="cpu", dt=2e-6, phi=0.81,
                       rho=RHO, n_grains=10, n_nodes=nodes.shape[1])
        if attrs:
            f.attrs.update(fiber_diameter=d_f, fiber_length=L_f, E_f=eta * 5e7, gravity=G,
                           depth_effective=h, steady_from=40.0, steady_to=distance,
                           chi=an.chi(eta * 5e7, RHO, G, h, d_f, L_f))
        s = f.create_group("series")
        s["time"] = x / 0.5
        s["displacement"] = x
        s["drag"] = drag(x)
        s["lift"] = lift(x)
        f["fiber/nodes"] = nodes
        if segments:
            nseg = nodes.shape[1] - 1
            f["fiber/segment_force"] = np.stack(
                [np.broadcast_to(drag(x)[:, None] / nseg, (n, nseg)),
                 np.broadcast_to(lift(x)[:, None] / nseg, (n, nseg))], axis=-1)
        f["bed/radii"] = np.full(10, 0.5)
        f.create_group("summary")
    return path


@pytest.fixture
def summary_writer(monkeypatch):
    """warpfiber.runfile.write_summary, or an h5py stand-in while recorder.py is missing."""
    try:
        from warpfiber.runfile import write_summary  # noqa: F401
    except ImportError:
        def write_summary(path, summary):
            with h5py.File(path, "r+") as f:
                f.require_group("summary").attrs.update(summary)
        mod = types.ModuleType("warpfiber.runfile")
        mod.write_summary = write_summary
        monkeypatch.setitem(sys.modules, "warpfiber.runfile", mod)


# ----------------------------------------------------------------------------- geometry
def test_straight_fiber_extents_and_rg():
    n = 40
    nodes = straight(n)
    sx, sy = an.fiber_extents(nodes, D_F)
    # exact up to the rounding of the node coordinates (~1e-15 d)
    assert sx == pytest.approx(D_F, abs=1e-12)
    assert sy == pytest.approx(n * L_SEG + D_F, abs=1e-12)
    # discrete uniform distribution of n+1 points: variance l^2 ((n+1)^2 - 1) / 12
    assert an.gyration_radius(nodes) == pytest.approx(
        L_SEG * math.sqrt((n + 1) ** 2 - 1) / math.sqrt(12), rel=1e-12)


def test_folded_fiber():
    m = 21
    nodes = folded(m)
    sx, sy = an.fiber_extents(nodes, D_F)
    assert sx == pytest.approx(L_SEG + D_F, abs=1e-12)
    assert sy == pytest.approx((m - 1) * L_SEG + D_F, abs=1e-12)
    # arms at x = +-l/2 about the centre, each a discrete uniform of m points along y
    rg = math.sqrt((L_SEG / 2) ** 2 + L_SEG ** 2 * (m ** 2 - 1) / 12)
    assert an.gyration_radius(nodes) == pytest.approx(rg, rel=1e-12)
    # folding in half halves R_g in the limit of many nodes (paper, Eq. RcChi)
    big = an.gyration_radius(folded(2000)) / an.gyration_radius(straight(3999))
    assert big == pytest.approx(0.5, rel=1e-3)


def test_disk_lambda_is_diameter():
    D = 3.7
    nodes = np.array([[5.0, 2.0], [5.0, 2.0]])
    sx, sy = an.fiber_extents(nodes, D)
    assert sx == sy == pytest.approx(D)
    assert sx * sy / D == pytest.approx(D)


def test_extents_vectorized_over_samples():
    stack = np.stack([straight(10), straight(10, angle=0.0)])
    sx, sy = an.fiber_extents(stack, D_F)
    assert sx == pytest.approx([D_F, 10 * L_SEG + D_F])
    assert an.gyration_radius(stack) == pytest.approx([an.gyration_radius(straight(10))] * 2)


# ----------------------------------------------------------------------------- statistics
def test_block_mean_sinusoid():
    x = 40.0 + 0.05 * np.arange(401)          # 40 .. 60 inclusive, 20 samples per d
    amp, c = 2.0, 5.0
    v = c + amp * np.sin(2 * np.pi * (x - 40.0))  # period = block = 1 d
    mean, std, sem = an.block_mean(v, x, block=1.0)
    # 20 full periods (+ one sample at sin = 0): each block mean is c to rounding
    assert sem < 1e-12
    assert mean == pytest.approx(c, abs=1e-12)
    # 400/401 of the samples are full periods: std = amp/sqrt(2) sqrt(400/401), within 0.2 %
    assert std == pytest.approx(amp / math.sqrt(2), rel=0.01)


def test_block_mean_needs_two_blocks():
    x = np.linspace(0.0, 0.9, 10)
    mean, std, sem = an.block_mean(np.arange(10.0), x, block=1.0)
    assert mean == pytest.approx(4.5) and math.isnan(sem)


def test_block_mean_sem_of_step_series():
    # block means 0, 1, 2, 3: sem = std([0,1,2,3], ddof=1)/2
    x = 0.25 * np.arange(16)
    v = np.floor(x)
    assert an.block_mean(v, x)[2] == pytest.approx(np.std([0, 1, 2, 3], ddof=1) / 2)


def ar1_runs(rng, phi, n_runs, n=400):
    """n_runs series of n samples of the stationary AR(1) process x_t = phi x_(t-1) +
    sqrt(1 - phi^2) e_t (unit variance, autocorrelation phi^k)."""
    from scipy.signal import lfilter
    e = rng.normal(size=(n_runs, n)) * math.sqrt(1 - phi * phi)
    e[:, 0] = rng.normal(size=n_runs)  # the stationary start
    return lfilter([1.0], [1.0, -phi], e, axis=1)


@pytest.mark.parametrize("phi", [0.0, 0.95])
def test_window_halves_scatter_as_their_errors_say_for_the_ar1_process(phi):
    """Over many runs of an AR(1) series (20 d at 0.05 d: two halves of 10 blocks of 20
    samples), sum d^2 / sum s^2 of `window_halves` converges to its exact value from the
    autocorrelation phi^|i-j|: Var(d) = 2 [V(M) - C] and E[s^2] = 2 [V(b) - V(M)] / (n_b - 1),
    with V(m) the variance of a mean of m samples, C the covariance of the halves' means. White
    noise gives 1 (the block errors hold); phi = 0.95 (correlation time (1+phi)/(1-phi) = 39
    samples, two blocks) gives 2.2: the errors understate the scatter. 4000 runs: the ratio to
    2.5 % (sqrt(2/4000)), so 10 % is four of its standard deviations."""
    n, b, half = 400, 20, 200
    k = phi ** np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    v_b, v_m, c = k[:b, :b].mean(), k[:half, :half].mean(), k[:half, half:].mean()
    exact = (v_m - c) * (half // b - 1) / (v_b - v_m)
    x = 0.05 * np.arange(n)
    d, s = np.array([an.window_halves(v, x) for v in ar1_runs(np.random.default_rng(7), phi, 4000)]).T
    assert np.sum(d * d) / np.sum(s * s) == pytest.approx(exact, rel=0.10)
    assert (exact == pytest.approx(1.0)) if phi == 0 else exact > 2


def test_window_halves_of_a_short_window_are_nan():
    """A half of fewer than two blocks has no block error: no difference either."""
    x = 0.05 * np.arange(60)  # 3 d: halves of 1.5 d
    assert all(math.isnan(v) for v in an.window_halves(np.ones(60), x))


def params(**kw):
    p = dict(d_f=D_F, L_f=20.5, E_f=5e6, rho=RHO, g=G, h=22.0, steady_from=40.0, steady_to=60.0)
    p.update(kw)
    return p


def test_summarize_constant_forces():
    x = np.arange(0.0, 60.0 + 1e-9, 0.05)
    n_seg = 40
    nodes = np.broadcast_to(straight(n_seg), (len(x), n_seg + 1, 2))
    fd, fl = 123.0, 45.0
    s = an.summarize(x, np.full_like(x, fd), np.full_like(x, fl), nodes, **params())
    assert set(an.SUMMARY_KEYS) | {"n_samples", "steady_from", "steady_to"} == set(s)
    lam = D_F * (n_seg * L_SEG + D_F) / 20.5
    rg = L_SEG * math.sqrt((n_seg + 1) ** 2 - 1) / math.sqrt(12)
    p = RHO * G * 22.0
    assert s["n_samples"] == 401
    assert s["lambda"] == pytest.approx(lam, rel=1e-12)
    assert s["Rg"] == pytest.approx(rg, rel=1e-12)
    assert s["Cd"] == pytest.approx(fd / (p * lam), rel=1e-12)
    assert s["Cl"] == pytest.approx(fl * rg / (p * lam ** 2), rel=1e-12)
    assert s["drag_std"] == pytest.approx(0, abs=1e-10) and s["drag_sem"] == pytest.approx(0, abs=1e-10)
    assert s["chi"] == pytest.approx(math.pi * 5e6 / (32 * p) * (D_F / 20.5) ** 3)


def test_summarize_empty_window_raises():
    x = np.linspace(0, 30, 61)
    nodes = np.zeros((61, 3, 2))
    with pytest.raises(ValueError, match=r"\[40.0, 60.0\].*0.*30"):
        an.summarize(x, x, x, nodes, **params())


# ----------------------------------------------------------------------------- laws
def test_law_limits():
    L = 20.5
    assert an.lambda_of_chi(1e9, L) == pytest.approx(L / 2)
    assert an.lambda_of_chi(0.0, L) == pytest.approx((1 - 0.85) * L / 2)
    assert an.rg_of_chi(1e9, L) == pytest.approx(L / math.sqrt(12))
    assert an.rg_of_chi(0.0, L) == pytest.approx(L / (2 * math.sqrt(12)))
    assert an.cd_law(1e9) == pytest.approx(3.8)
    assert an.cd_law(0.0) == pytest.approx(3.8 * 3.6)
    assert an.drag_law(4.0, RHO, G, 22.0) == pytest.approx(an.cd_law(4.0) * RHO * 22 * 4)
    assert an.lift_law(4.0, 2.0, RHO, G, 22.0) == pytest.approx(2 * RHO * 22 * 8)
    # long-fiber lift-to-drag limits quoted by the paper: about 0.3 .. 0.95
    assert 0.25 < an.lift_to_drag_law(0.0) < 0.35 and 0.85 < an.lift_to_drag_law(1e9) < 0.95


# ----------------------------------------------------------------------------- files
def test_analyze_file_writes_summary(tmp_path, summary_writer):
    p = write_run(tmp_path / "run.h5", nodes=straight(40),
                  drag=lambda x: 100 + np.sin(2 * np.pi * x), lift=lambda x: np.full_like(x, 20.0))
    s = an.analyze_file(p)
    assert s["drag_mean"] == pytest.approx(100, abs=1e-9)
    assert s["drag_std"] == pytest.approx(1 / math.sqrt(2), rel=0.01)
    with h5py.File(p, "r") as f:
        for k in an.SUMMARY_KEYS:
            assert f["summary"].attrs[k] == pytest.approx(s[k], nan_ok=True)
    # explicit window overrides the file's
    assert an.analyze_file(p, write=False, steady_from=10, steady_to=20)["n_samples"] == 201
    text = an.format_summary(s, reference={"Cd": 4.0, "lambda": 5.0})
    assert "Cd" in text and "reference" in text and "4" in text


def test_analyze_file_of_a_running_run_returns_the_summary_unstored(tmp_path, monkeypatch, capsys):
    """A file its run is still writing (write_summary raises FileBusy) is analysed, not written."""
    import warpfiber.runfile as recorder

    p = write_run(tmp_path / "run.h5", nodes=straight(40), drag=lambda x: np.full_like(x, 7.0),
                  lift=np.zeros_like)

    def busy(path, summary):
        raise recorder.FileBusy(f"{path} is being written by process 1")

    monkeypatch.setattr(recorder, "write_summary", busy)
    assert an.analyze_file(p)["drag_mean"] == pytest.approx(7.0)
    assert "summary not stored" in capsys.readouterr().err


def test_parameters_from_config_when_attrs_missing(tmp_path):
    p = write_run(tmp_path / "cfg.h5", nodes=straight(40), drag=np.ones_like,
                  lift=np.ones_like, attrs=False, eta=1.0, h=20.0)
    with h5py.File(p, "r") as f:
        d_f, L_f, E_f, rho, g, h, s0, s1 = an.run_parameters(f)
    assert (d_f, L_f, E_f, rho, g, h, s0, s1) == pytest.approx(
        (D_F, 20.5, 5e7, RHO, 1.0, 20.0, 40.0, 60.0))


@pytest.mark.parametrize("angle, expected", [(90.0, 0.0), (60.0, 30.0), (120.0, -30.0), (10.0, 80.0)])
def test_tilt_is_the_fibers_angle_from_the_vertical_whichever_end_comes_first(angle, expected):
    """A straight fiber at `angle` from +x over 50 samples, its nodes jittered by up to 1e-3 d:
    its tilt from the vertical, positive where the upper end leads in +x, to within the jitter's
    1e-4 rad; the same with the nodes numbered from the other end; nan for a single node."""
    rng = np.random.default_rng(3)
    nodes = straight(40, angle=angle)[None] + rng.uniform(-1e-3, 1e-3, (50, 41, 2))
    assert an.tilt(nodes) == pytest.approx(expected, abs=0.01)
    assert an.tilt(nodes[:, ::-1]) == pytest.approx(expected, abs=0.01)
    assert math.isnan(an.tilt(nodes[:, :1]))


def test_collect_runs_skips_short(tmp_path):
    write_run(tmp_path / "a.h5", nodes=straight(40), drag=np.ones_like, lift=np.ones_like)
    (tmp_path / "sub").mkdir()
    write_run(tmp_path / "sub" / "short.h5", nodes=straight(40), drag=np.ones_like,
              lift=np.ones_like, distance=20.0)
    with pytest.warns(UserWarning, match="short.h5"):
        recs = an.collect_runs(tmp_path)
    assert len(recs) == 1
    r = recs[0]
    assert r["fiber.kind"] == "fiber" and r["fiber.length"] == 20.5 and r["drag_mean"] == 1.0
    assert r["rho_g_h"] == pytest.approx(RHO * G * 22.0)


def make_study(d):
    """A few synthetic runs of each kind the report knows."""
    d.mkdir(exist_ok=True)
    for i, (shape, eta) in enumerate([(straight(40), 10.0), (folded(21), 1e-3),
                                      (straight(40, angle=60), 0.1)]):
        write_run(d / f"flex{i}.h5", nodes=shape, eta=eta,
                  drag=lambda x, i=i: 300.0 + 50 * i + np.sin(x), lift=lambda x: 80.0 + 0 * x)
    write_run(d / "short.h5", nodes=straight(14), L_f=7.5, eta=0.1,
              drag=lambda x: 120 + 0 * x, lift=lambda x: 30 + 0 * x)
    for D in (1.0, 3.0):
        write_run(d / f"disk{D}.h5", kind="disk", d_f=D, L_f=D, nodes=np.zeros((2, 2)),
                  drag=lambda x, D=D: 60 * D + 0 * x, lift=lambda x: 5 + 0 * x)
    for ang in (0.0, 45.0, 90.0):
        write_run(d / f"rigid{ang:g}.h5", rigid=True, angle=ang, nodes=straight(40, angle=ang),
                  drag=lambda x, a=ang: 100 + a + 0 * x, lift=lambda x, a=ang: a + 0 * x)
    for L, mu in ((7.5, 0.6), (30.5, 0.6), (20.5, 0.0)):
        n = round((L - D_F) / L_SEG)
        write_run(d / f"along{L:g}_{mu:g}.h5", rigid=True, angle=0.0, L_f=L, friction=mu,
                  nodes=straight(n, angle=0.0), drag=lambda x, L=L: 5 * L + 0 * x,
                  lift=np.zeros_like)


def test_report_writes_figures(tmp_path):
    make_study(tmp_path / "runs")
    paths = plots.report(tmp_path / "runs", tmp_path / "out")
    names = {p.rsplit("/", 1)[-1] for p in paths}
    assert names == {"fig1a7_reference_run.png", "fig1b_steady_shapes.png", "fig2a_drag_vs_lambda.png",
                     "fig2b_cd_vs_lambda.png", "fig2b_disks_cd_vs_d.png",
                     "fig3_lift_vs_lambda2_rg.png", "fig4a_lambda_vs_chi.png",
                     "fig4b_rg_vs_chi.png", "fig6_lift_to_drag_vs_chi.png",
                     "figA1_rigid_vs_angle.png", "figA2_rigid_drag_vs_length.png", "fits.csv",
                     "report.md"}
    for p in paths:
        assert (tmp_path / "out" / p.rsplit("/", 1)[-1]).stat().st_size > 0
    md = (tmp_path / "out" / "report.md").read_text()
    assert "![fig2a_drag_vs_lambda.png]" in md and "(4 runs)" in md and "(6 runs)" in md
    table = md.split("## Runs (12)\n")[1].strip().splitlines()[2:]   # every run, by kind and L_f
    assert [row.split(" | ")[1] for row in table] == ["disk"] * 2 + ["fiber"] * 4 + ["rigid"] * 6
    short = next(row for row in table if row.startswith("| `short` |")).split(" | ")
    assert short[2:4] == ["7.5", "0.1"] and short[5].startswith("120 ± ") and short[6].startswith("30 ± ")
    tilts = {row.split(" | ")[0][3:-1]: row.split(" | ")[-1] for row in table if row.startswith("| `rigid")}
    assert tilts == {"rigid0": "90.0 |", "rigid45": "45.0 |", "rigid90": "0.0 |"}  # nodes at 0, 45, 90 from +x
    for row in table[:2]:  # a disk has no bending number, shape, lift coefficient or tilt to show
        cells = row.split(" | ")
        assert [cells[i] for i in (3, 4, 8, 10)] == ["–"] * 4 and cells[11] == "– |", row
        assert cells[2] == cells[7]  # D, and lambda = D


def test_the_steady_shapes_are_those_of_the_commonest_length_one_panel_per_eta(tmp_path):
    """Fig. 1b: the length with the most runs (20.5: three against 7.5's one), a panel for each
    eta in increasing chi, a second bed of an eta already drawn left out, and in each panel every
    sample of that run's steady window (40-60 d every 0.05 d: 401), relative to the pulling node."""
    d = tmp_path / "runs"
    make_study(d)
    other = write_run(d / "flex1_seed1.h5", nodes=folded(21), eta=1e-3, drag=lambda x: 300 + 0 * x,
                      lift=lambda x: 80 + 0 * x)
    with h5py.File(other, "r+") as f:  # another bed: a slightly other density, so another chi
        for node in [f] + ([f["summary"]] if "summary" in f else []):
            if "chi" in node.attrs:
                node.attrs["chi"] = node.attrs["chi"] * 1.004
    runs = plots._Runs(an.collect_runs(d))
    fig, name, text, n = plots._fig1b(runs)
    chis = sorted(r["chi"] for r in runs.flex if r["L_f"] == 20.5 and "seed1" not in r["path"])
    assert name == "fig1b_steady_shapes.png" and "L_f = 20.5 d" in text and n == 3
    assert [ax.get_title() for ax in fig.axes] == [f"$\\chi$ = {c:.3g}" for c in chis]
    for ax in fig.axes:
        assert len(ax.lines) == 401
        xy = np.concatenate([ln.get_xydata() for ln in ax.lines])
        assert np.abs(xy).max() <= 20.5 / 2 + L_SEG        # about the pulling node, not the drag's x
    folded_panel = fig.axes[0]                            # eta = 1e-3: the smallest chi, the hairpin
    assert np.ptp(folded_panel.lines[0].get_xydata()[:, 0]) == pytest.approx(L_SEG)
    plots.plt.close(fig)


def test_the_reference_run_figure_is_of_the_run_nearest_the_papers_case(tmp_path):
    """Figs. 1a and 7: the L_f = 20.5 run whose chi is nearest 0.209 (in ratio), drawn as
    `plot_run` draws one run; none without a run of that length."""
    d = tmp_path / "runs"
    make_study(d)
    runs = plots._Runs(an.collect_runs(d))
    fig, name, text, n = plots._fig1a7(runs)
    ref = min((r for r in runs.flex if r["L_f"] == 20.5), key=lambda r: abs(math.log(r["chi"] / 0.209)))
    assert name == "fig1a7_reference_run.png" and n == 1 and f"({Path(ref['path']).stem}:" in text
    assert len(fig.axes) == 5 and fig.axes[1].get_xlabel().startswith("displacement")
    plots.plt.close(fig)
    short = plots._Runs([r for r in an.collect_runs(d) if r["L_f"] != 20.5])
    assert short.flex and plots._fig1a7(short) is None


def test_report_lists_the_runs_it_leaves_out(tmp_path):
    """A failed run's file and a run of the directory's sweep.csv that has no file are named in
    report.md (with the failure's message and the sweep's status); the finished runs are used."""
    d = tmp_path / "runs"
    make_study(d)
    bad = write_run(d / "bad.h5", nodes=straight(40), drag=np.ones_like, lift=np.ones_like)
    with h5py.File(bad, "r+") as f:
        f["status"] = 2  # STATUS_FAILED
        f["status_message"] = np.bytes_(b"NaN in the grain state at step 7")
    (d / "sweep.csv").write_text("name,status,out,error\nghost,failed,runs/ghost.h5,killed\n"
                                 "flex0,finished,elsewhere/flex0.h5,\n")
    with pytest.warns(UserWarning, match="bad.h5"):
        plots.report(d, tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Runs not in this report (2)" in md
    assert "- `bad.h5`: its run is failed (NaN in the grain state at step 7)" in md
    left_out = md.split("## Runs not in this report")[1].split("\n## ")[0]
    assert "- `ghost`: no file (sweep status failed)" in left_out and "`flex0`" not in left_out
    assert "| `flex0` |" in md.split("## Runs (12)")[1] and "`bad`" not in md.split("## Runs (12)")[1]


def test_report_of_a_study_put_together_from_several_sources(tmp_path, monkeypatch):
    """Two directories and one file of a third: every run of the directories and the file given
    (not its neighbours), named by their path below the sources' common directory, a sweep.csv
    of a directory source still read, relative and absolute sources mixed alike; without --out it
    is refused, and a source that does not exist is named."""
    make_study(tmp_path / "a")
    (tmp_path / "a" / "sweep.csv").write_text("name,status,out,error\nghost,failed,runs/ghost.h5,killed\n")
    b, c = tmp_path / "b", tmp_path / "c"
    b.mkdir()
    c.mkdir()
    write_run(b / "extra.h5", nodes=straight(40), eta=1.0, drag=lambda x: 500 + 0 * x, lift=lambda x: 90 + 0 * x)
    given = write_run(c / "given.h5", nodes=straight(40), eta=3.0, drag=lambda x: 600 + 0 * x,
                      lift=lambda x: 95 + 0 * x)
    write_run(c / "not_given.h5", nodes=straight(40), drag=lambda x: 700 + 0 * x, lift=lambda x: 99 + 0 * x)
    plots.report([tmp_path / "a", b, given], tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    assert md.splitlines()[2] == f"Runs from `{tmp_path / 'a'}`, `{b}`, 1 file of `{c}`: 14 (6 flexible fibers, " \
        "6 rigid fibers, 2 disks)."
    table = md.split("## Runs (14)\n")[1]
    assert "| `b/extra` |" in table and "| `c/given` |" in table and "| `a/flex0` |" in table
    assert "not_given" not in md and "- `ghost`: no file (sweep status failed)" in md
    used = md.split("## Runs used\n")[1].split("\n## ")[0]  # the fits' runs named as in the table
    assert "c/given" in used and "b/extra" in used and "a/flex0" in used
    monkeypatch.chdir(tmp_path)  # a relative source beside absolute ones: named alike
    plots.report(["a", b, given], tmp_path / "out")
    assert (tmp_path / "out" / "report.md").read_text().split("## Runs (14)\n")[1] == table
    with pytest.raises(ValueError, match="needs an output directory"):
        plots.report([tmp_path / "a", b])
    with pytest.raises(FileNotFoundError, match="nope: no such directory or run file"):
        plots.report([tmp_path / "a", tmp_path / "nope"], tmp_path / "out2")


def test_the_realisations_of_a_config_are_its_runs_that_differ_only_in_run_and_output(tmp_path):
    """physics_key: one key for configs that differ in [run] (name, seed, device), [output] and
    the lists' skin, another for another fiber stiffness, time step or friction. A report of two
    realisations of one config and a run of another checks the runs' standard errors against the
    realisations' spread (one config, two runs, one degree of freedom) and draws the two
    (realisations.png)."""
    from warpfiber.config import load_config_text

    def key(text):
        return an.physics_key(load_config_text(text).to_dict())

    one = key('[run]\nname = "a"\nseed = 0\n[fiber]\neta = 0.1\n')
    assert key('[run]\nname = "b"\nseed = 2\ndevice = "cuda:0"\n[output]\nsample_every = 0.1\n[fiber]\neta = 0.1\n') == one
    assert key('[fiber]\neta = 0.1\n[contact]\nskin = 0.05\n') == one
    assert key('[fiber]\neta = 1.0\n') != one and key('[fiber]\neta = 0.1\n[time]\ndt = 1e-5\n') != one
    assert key('[fiber]\neta = 0.1\n[contact]\nfriction = 0.2\n') != one
    d = tmp_path / "runs"
    d.mkdir()
    for name, eta, seed in (("a", 0.1, 1), ("b", 0.1, 2), ("other", 1.0, 3)):
        noise = np.random.default_rng(seed)
        write_run(d / f"{name}.h5", nodes=straight(40), eta=eta, drag=lambda x: 500 + noise.normal(0, 20, len(x)),
                  lift=lambda x: 80 + noise.normal(0, 10, len(x)))
    plots.report(d, tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    section = md.split("## The runs' standard errors against their realisations")[1].split("\n## ")[0]
    assert "| F_d | all | 1 | 2 | 1 |" in section and "| F_l | all | 1 | 2 | 1 |" in section
    # the figure of the realisations: the one config run twice, its two runs
    assert (tmp_path / "out" / "realisations.png").stat().st_size > 10_000
    assert "![realisations.png](realisations.png)" in md and md.split("![realisations.png]")[1].split("\n\n")[1].endswith("(2 runs)")


def test_report_only_disks(tmp_path):
    d = tmp_path / "runs"
    d.mkdir()
    write_run(d / "disk.h5", kind="disk", d_f=2.0, L_f=2.0, nodes=np.zeros((2, 2)),
              drag=lambda x: 100 + 0 * x, lift=np.zeros_like)
    paths = plots.report(d, tmp_path / "out")
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["fig2b_cd_vs_lambda.png", "fig2b_disks_cd_vs_d.png",
                                                         "fits.csv", "report.md"]
    assert "by surface friction" not in (tmp_path / "out" / "report.md").read_text()
    # a frictionless disk beside it: its own row of the disks' fits (too few runs to fit), drawn
    write_run(d / "smooth.h5", kind="disk", d_f=2.0, L_f=2.0, nodes=np.zeros((2, 2)), friction=0.0,
              drag=lambda x: 80 + 0 * x, lift=np.zeros_like)
    plots.report(d, tmp_path / "out2")
    md = (tmp_path / "out2" / "report.md").read_text()
    assert "| 0 | 1 | not fitted: " in md.split("## The disks' Eq. 3 by surface friction")[1]
    assert (tmp_path / "out2" / "fig2b_disks_cd_vs_d.png").stat().st_size > 10_000


def test_plot_run(tmp_path):
    p = write_run(tmp_path / "run.h5", nodes=folded(21), drag=lambda x: 100 + np.sin(x),
                  lift=lambda x: 20 + np.cos(x))
    out = plots.plot_run(p, tmp_path / "run.png")
    assert out == str(tmp_path / "run.png")
    assert (tmp_path / "run.png").stat().st_size > 10_000
    # also without segment forces
    q = write_run(tmp_path / "noseg.h5", nodes=straight(40), drag=np.ones_like,
                  lift=np.ones_like, segments=False)
    assert (tmp_path / "n.png").exists() is False
    plots.plot_run(q, tmp_path / "n.png")
    assert (tmp_path / "n.png").stat().st_size > 0


def test_local_force_profiles_average_covered_intervals_only():
    """Fig. 7's 10 d intervals: each profile is the mean over its interval's samples; a run that
    stopped at 25 d gives 0-10, 10-20 and a 20-25 d profile, and one stopped at 10 d none past 10."""
    x = np.arange(0.0, 25.0 + 1e-9, 0.05)
    segf = np.zeros((len(x), 3, 2))
    segf[:, :, 0] = x[:, None]  # f_d grows with displacement: the mean tells the interval
    got = plots.profile_intervals(x, segf)
    assert [label for label, _ in got] == ["0-10 d", "10-20 d", "20-25 d"]
    for (_, fmean), lo in zip(got, (0.0, 10.0, 20.0)):
        sel = (x >= lo) & (x < lo + 10.0)
        assert fmean[:, 0] == pytest.approx(np.full(3, x[sel].mean()))
    assert [label for label, _ in plots.profile_intervals(x[x <= 10.0], segf[x <= 10.0])] == ["0-10 d"]


def test_floor_slip_of_a_sliding_bottom_layer(tmp_path):
    """Bottom-layer grains (y < 1) moving at 0.2 v across the periodic seam give floor_slip 0.2;
    grains above do not count."""
    box, v = 10.0, 0.5
    t = np.arange(0.0, 130.0, 2.0)  # snapshots every 1 d of displacement
    x0 = np.array([[9.9, 0.5], [3.0, 0.6], [5.0, 3.0]])
    pos = np.repeat(x0[None], len(t), axis=0)
    pos[:, :2, 0] = (x0[:2, 0] + 0.2 * v * t[:, None]) % box
    pos[:, 2, 0] = (x0[2, 0] + 0.9 * v * t) % box
    with h5py.File(tmp_path / "r.h5", "w") as f:
        f.attrs["config"] = f"[bed]\nlength = {box}\n[drag]\nvelocity = {v}\n"
        f["bed/positions"] = pos
        f["bed/snapshot_time"] = t
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert an.floor_slip(f, 40.0, 60.0) == pytest.approx(0.2, rel=1e-12)
        assert math.isnan(an.floor_slip(f, 200.0, 300.0))
