"""Experiments end to end on the CPU: bed cache, kill and resume, instability, the quick demo."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from warpfiber import prepare
from warpfiber.config import bed_cache_path, load_config
from warpfiber.experiment import advance, frame, run
from warpfiber.runfile import STATUS_FAILED, STATUS_FINISHED, STATUS_INTERRUPTED, read_checkpoint, read_status
from warpfiber.simulation import SimulationError
from simkit import make_sim

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "run.name=tiny", "run.device=cpu", "bed.length=16", "bed.height=8", "fiber.length=3.5", "fiber.depth=4",
    "fiber.eta=0.3", "contact.young=1e5", "drag.distance=1.0", "drag.steady_from=0.5", "time.dt=auto",
    "output.sample_every=0.05", "output.snapshot_every=0.25", "output.checkpoint_every=0.25",
]
# the kill tests' runs: long enough that the child is still dragging when the test has seen its
# first checkpoint (0.25 d) and signals it (a 1 d drag ends ~0.3 s after that checkpoint)
LONGER = [kv for kv in TINY if not kv.startswith("drag.distance=")] + ["drag.distance=4.0"]


@pytest.fixture(autouse=True)
def bed_cache(tmp_path_factory, monkeypatch):
    """One bed cache for the whole module (the tiny bed is prepared once)."""
    cache = tmp_path_factory.getbasetemp() / "beds"
    monkeypatch.setenv("WARPFIBER_CACHE", str(cache))
    return cache


def series(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in ("series/drag", "series/lift", "series/displacement", "fiber/nodes",
                                      "fiber/segment_force", "bed/positions")}


def pair_gaps(x, r, box_length):
    """(offsets, distances, gaps) of every pair of grains, periodic in x (a grain's own: inf)."""
    d = x[:, None] - x[None]
    d[..., 0] -= box_length * np.round(d[..., 0] / box_length)
    dist = np.hypot(d[..., 0], d[..., 1])
    np.fill_diagonal(dist, np.inf)
    return d, dist, dist - (r[:, None] + r[None])


def test_geometric_deposit_is_a_static_packing():
    """Drop-and-roll: no two grains overlap, each rests on the floor or on two grains whose
    (frictionless) pushes can balance gravity, the surface is above the asked height everywhere,
    and the bulk solid fraction is that of random 2D sequential deposition (~0.81-0.83)."""
    from warpfiber.scene import geometric_deposit

    cfg = load_config(None, ["bed.length=40", "bed.height=20", "fiber.length=4.5", "fiber.depth=10"])
    x, r = geometric_deposit(cfg, 20.0)
    L = cfg.bed.length
    d, dist, gap = pair_gaps(x, r, L)
    assert gap.min() > -1e-9 and (x[:, 1] - r).min() > -1e-9
    touching = gap < 1e-7

    def held(i):  # gravity balanced by pushes a, b >= 0 along the normals of two contacts
        n = d[i, touching[i]] / dist[i, touching[i]][:, None]
        for na in n:
            for nb in n:
                det = na[0] * nb[1] - nb[0] * na[1]
                if abs(det) > 1e-12 and -nb[0] / det >= 0 and na[0] / det >= 0:
                    return True
        return False

    unheld = [i for i in range(len(r)) if x[i, 1] - r[i] > 1e-7 and not held(i)]
    assert not unheld, f"grains not held: {unheld[:10]}"
    cols = np.floor(x[:, 0] / 2.0).astype(int)
    assert min((x[cols == c, 1] + r[cols == c]).max() for c in range(int(L // 2))) >= 20.0 - 1.0
    assert 0.80 < prepare.solid_fraction(x, r, L, 20.0) < 0.85


def test_random_cloud_is_loose_and_holds_the_bed():
    """The gravity deposit's initial cloud: no two grains overlap (periodic in x), all above the
    floor, at the area fraction CLOUD_FRACTION, with the grains of a bed of the asked height at a
    solid fraction CLOUD_PACKING (the sampled radii's mean area differs from its expectation by
    ~0.5% for these 700 grains; 2% allows 4 of those)."""
    from warpfiber.scene import CLOUD_FRACTION, CLOUD_PACKING, random_cloud

    cfg = load_config(None, ["bed.length=40", "bed.height=10", "fiber.length=4.5", "fiber.depth=5"])
    x, r = random_cloud(cfg, 11.1)
    L, top = cfg.bed.length, CLOUD_PACKING * 11.1 / CLOUD_FRACTION
    assert pair_gaps(x, r, L)[2].min() >= 0.0
    assert (x[:, 1] - r).min() >= 0.0 and (x[:, 1] + r).max() <= top and (0 <= x[:, 0]).all() and (x[:, 0] < L).all()
    area = np.pi * np.sum(r * r)
    assert area / (L * top) == pytest.approx(CLOUD_FRACTION, rel=0.02)
    assert area / (L * 11.1) == pytest.approx(CLOUD_PACKING, rel=0.02)
    assert np.array_equal(random_cloud(cfg, 11.1)[0], x)  # the seed fixes it


def test_gravity_deposit_packs_looser_with_more_friction():
    """prep.deposit = "gravity": the cloud falls and settles into a static bed whose surface is
    above L_y everywhere; frictional disks settle looser than nearly frictionless ones (random
    loose against random close packing; on the half-size reference bed 0.78 at mu = 0.6 and
    0.81 at 0.1), both within the random packings of polydisperse disks (0.74-0.86)."""
    cfg = load_config(None, ["bed.length=40", "bed.height=10", "fiber.length=4.5", "fiber.depth=5",
                             "contact.young=1e5"])  # the default deposit: gravity, mu = 0.1 while settling
    assert (cfg.prep.deposit, cfg.prep.deposit_friction) == ("gravity", 0.1)
    dense = prepare.prepare_bed(cfg, "cpu")
    loose = prepare.prepare_bed(cfg.replace(**{"prep.deposit_friction": 0.6}), "cpu")
    assert 0.74 < loose.phi < dense.phi < 0.86
    assert dense.phi - loose.phi > 0.01
    for bed in (loose, dense):
        assert (bed.x[:, 1] + bed.r).max() <= cfg.bed.height
        assert len(bed.r) > 0.74 * cfg.bed.length * (cfg.bed.height - 1.1) / (np.pi / 4)
    assert len({loose.key, dense.key, cfg.replace(**{"prep.deposit": "geometric"}).bed_key()}) == 3


def test_second_run_uses_cached_bed(tmp_path, monkeypatch):
    cfg = load_config(None, TINY)
    run(cfg, out=str(tmp_path / "a.h5"), progress=False)
    calls = []
    real = prepare.relax
    monkeypatch.setattr(prepare, "relax", lambda sim, cfg, label, *a, **k: calls.append(label) or real(sim, cfg, label, *a, **k))
    bed = prepare.prepare_bed(cfg.replace(**{"fiber.eta": 1.0}), "cpu")
    assert bed.cached and calls == []
    assert 0.7 < bed.phi < 0.9
    # another bed section is a cache miss
    assert not bed_cache_path(cfg.replace(**{"bed.height": 9.0}).bed_key()).exists()


def test_bench_from_a_run_file_times_its_checkpoint_and_leaves_the_file_alone(tmp_path, capsys):
    """`warpfiber bench --from-run FILE` steps the state of the file's latest checkpoint (its
    grains, its dt) and only reads the file."""
    from warpfiber.bench import bench
    from warpfiber.cli import main

    path = tmp_path / "run.h5"
    run(load_config(None, TINY), out=str(path), progress=False)
    before = path.read_bytes()
    arrays, scalars = read_checkpoint(path)
    with h5py.File(path, "r") as f:
        dt = float(f.attrs["dt"])
    out = bench("cpu", steps=40, from_run=str(path))
    assert out["n_grains"] == arrays["grain_x"].shape[1] and out["dt"] == dt and out["steps"] == 40
    assert out["bed"].endswith(f"checkpoint at step {int(scalars['step'])}")
    assert path.read_bytes() == before
    two = bench("cpu", steps=40, from_run=str(path), worlds=2)  # two copies of the run's state
    assert two["n_grains"] == out["n_grains"] and two["n_worlds"] == 2
    # a batch of other runs, one world each: another fiber length and time step, from its checkpoint
    other = tmp_path / "other.h5"
    run(load_config(None, TINY + ["fiber.length=5.5", "fiber.eta=3.0", "drag.distance=0.5", "drag.steady_from=0.25"]),
        out=str(other), progress=False)
    mixed = bench("cpu", steps=40, from_run=[str(path), str(other)])
    states = [read_checkpoint(p)[0] for p in (path, other)]
    counts = [a["grain_x"].shape[1] for a in states]
    nodes = [a["node_x"].shape[1] for a in states]
    assert nodes[0] != nodes[1] and mixed["n_nodes"] == max(nodes)  # the batch padded to the longer fiber
    assert mixed["n_worlds"] == 2 and "2 run files" in mixed["bed"]
    assert mixed["grain_steps_per_s"] == pytest.approx(40 * sum(counts) / mixed["seconds"])
    assert main(["bench", "--device", "cpu", "--from-run", str(tmp_path / "none.h5")]) == 2
    assert "none.h5" in capsys.readouterr().err
    # a thinner skin: the lists rebuilt with it hold fewer entries, checked more often; never a thicker one
    thin = bench("cpu", steps=40, from_run=str(path), skin=0.05)
    assert out["skin"] == load_config(None, TINY).contact.skin and thin["skin"] == 0.05
    assert 0 < thin["list_entries_per_grain"] < out["list_entries_per_grain"]
    assert main(["bench", "--device", "cpu", "--from-run", str(path), "--skin", "0.5"]) == 2
    assert "--skin: 0.5 must be > 0 and at most the bed's 0.2 d" in capsys.readouterr().err


def test_a_compact_copy_reads_as_its_run(tmp_path, capsys):
    """`runfile.compact_copy`: the copy's summary, series and status are the run's, its shapes
    the run's to float32 round-off, and it is smaller; with state=True its latest checkpoint is
    the run's, bitwise (the older slot dropped), so `bench --from-run` reads it as it reads the
    run; `--resume` refuses a compact copy in one line."""
    from warpfiber.analysis import analyze_file, collect_runs
    from warpfiber.runfile import compact_copy

    (tmp_path / "runs").mkdir()
    path, small, state = tmp_path / "run.h5", tmp_path / "runs" / "small.h5", tmp_path / "state.h5"
    run(load_config(None, TINY + ["output.snapshot_every=0.25"]), out=str(path), progress=False)
    compact_copy(path, small)
    compact_copy(path, state, state=True)
    assert small.stat().st_size < 0.5 * path.stat().st_size
    assert read_status(small) == read_status(path)
    with h5py.File(path, "r") as f, h5py.File(small, "r") as g:
        np.testing.assert_equal(dict(g["summary"].attrs), dict(f["summary"].attrs))  # NaN equal to NaN
        assert "checkpoint" not in g
        for k in ("series/drag", "series/lift", "series/displacement", "bed/radii"):
            assert np.array_equal(g[k][()], f[k][()])
        assert np.array_equal(g["bed/positions"][()], f["bed/positions"][-1:])
        assert np.allclose(g["fiber/nodes"][()], f["fiber/nodes"][()], rtol=1e-7, atol=0)
    assert collect_runs(tmp_path / "runs")[0]["drag_mean"] == analyze_file(path, write=False)["drag_mean"]
    slim = tmp_path / "slim.h5"  # of the compact copy: all of it but the segment forces
    compact_copy(small, slim, local_forces=False)
    with h5py.File(small, "r") as f, h5py.File(slim, "r") as g:
        assert "fiber/segment_force" in f and "fiber/segment_force" not in g
        assert np.array_equal(g["fiber/nodes"][()], f["fiber/nodes"][()])
        np.testing.assert_equal(dict(g["summary"].attrs), dict(f["summary"].attrs))
        assert g.attrs["compact"].endswith("; no segment forces")
    assert read_status(slim) == read_status(path)
    from warpfiber.plots import plot_run
    assert Path(plot_run(slim, tmp_path / "slim.png")).stat().st_size > 0  # its local-force panels say none
    slip = analyze_file(path, write=False)["floor_slip"]  # from the snapshots the copy no longer has
    assert np.isfinite(slip) and analyze_file(small)["floor_slip"] == slip
    (a, sa), (b, sb) = read_checkpoint(path), read_checkpoint(state)
    assert sa == sb and a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    with h5py.File(state, "r") as g:
        assert sorted(len(g[f"checkpoint/{s}"]) for s in "ab") == [1, len(a) + 2]  # _meta alone; arrays + _meta, _scalars
    interrupted = tmp_path / "interrupted.h5"
    compact_copy(path, interrupted, state=True)
    with h5py.File(interrupted, "r+") as g:
        g["status"][()] = STATUS_INTERRUPTED  # as a copy of a run killed mid-way would be
    from warpfiber.cli import main
    assert main(["run", "--resume", str(interrupted)]) == 2
    assert "compact copy" in capsys.readouterr().err


def wait_for_checkpoint(child, path, sample=5, timeout=120.0):
    """Wait (at most timeout s) until the file of a running child holds a checkpoint at >= sample."""
    deadline = time.time() + timeout
    while time.time() < deadline and child.poll() is None:
        try:
            if read_checkpoint(path)[1]["sample"] >= sample:
                return
        except Exception:
            pass
        time.sleep(0.05)


def assert_same_series(a_path, b_path):
    a, b = series(a_path), series(b_path)
    for k in a:
        assert a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k]), k  # bitwise on the CPU


def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    cfg = load_config(None, LONGER)
    ref = tmp_path / "ref.h5"
    run(cfg, out=str(ref), progress=False)  # also prepares the bed the child will load from the cache
    killed = tmp_path / "killed.h5"
    code = ("import sys; from warpfiber.config import load_config; from warpfiber.experiment import run; "
            f"run(load_config(None, {LONGER!r}), out={str(killed)!r}, progress=False)")
    child = subprocess.Popen([sys.executable, "-c", code], env=dict(os.environ))
    wait_for_checkpoint(child, killed)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    # the killed file is readable and holds the rows written so far
    with h5py.File(killed, "r", libver="latest", swmr=True) as f:
        assert 0 < f["series/drag"].shape[0] <= f["fiber/nodes"].shape[0] + 1
    assert read_status(killed)[0] != STATUS_FINISHED
    run(None, resume=str(killed), progress=False)
    assert read_status(killed)[0] == STATUS_FINISHED
    assert_same_series(ref, killed)
    with h5py.File(killed, "r") as f:  # the file says where it was continued, and on what device
        log = f.attrs["resume_log"].splitlines()
        n_resumed = int(log[0].split("resumed at sample ")[1].split()[0])
    assert len(log) == 1 and log[0].endswith(" on cpu")
    assert 5 <= n_resumed < len(series(ref)["series/drag"])  # the checkpoint the wait above saw, or a later one


def test_sigterm_marks_the_file_interrupted_and_resume_finishes_it(tmp_path, bed_cache):
    """SIGTERM (a scheduler's time limit) ends `warpfiber run` like Ctrl-C: exit code 130, the file
    closed and marked interrupted with a message that says how to continue, and `--resume` finishes it
    to bitwise the uninterrupted result."""
    ref = tmp_path / "ref.h5"
    run(load_config(None, LONGER), out=str(ref), progress=False)
    out = tmp_path / "term.h5"
    cmd = [sys.executable, "-m", "warpfiber.cli", "run", str(ROOT / "configs" / "quick.toml"), "--out", str(out)]
    for kv in LONGER:
        cmd += ["--set", kv]
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:  # a file, not a pipe: the child's progress can never block it
        child = subprocess.Popen(cmd, stderr=stderr, env=dict(os.environ, WARPFIBER_CACHE=str(bed_cache)))
        wait_for_checkpoint(child, out)
        child.send_signal(signal.SIGTERM)
        child.wait(timeout=60)
    err = log.read_text()
    assert child.returncode == 130, err
    assert "interrupted" in err
    status, message = read_status(out)
    assert status == STATUS_INTERRUPTED and "--resume" in message
    run(None, resume=str(out), progress=False)
    assert read_status(out)[0] == STATUS_FINISHED
    assert_same_series(ref, out)


def test_stop_requested_by_a_lost_interrupt_still_stops_the_drag(tmp_path, monkeypatch):
    """The KeyboardInterrupt a signal handler raises is lost where it lands in a weakref callback
    (seen in CI: a SIGTERM'd run went on to its end); the stop the handler also requested ends the
    drag after its current block: KeyboardInterrupt, the file marked interrupted with the resume
    hint, fewer samples than the whole drag."""
    from warpfiber import progress
    from warpfiber.experiment import WorldRun

    real_start = WorldRun.start_drag

    def start(self):
        real_start(self)
        progress.request_stop()  # what the handler does before its exception is swallowed

    monkeypatch.setattr(WorldRun, "start_drag", start)
    out = tmp_path / "lost.h5"
    try:
        with pytest.raises(KeyboardInterrupt):
            run(load_config(None, TINY), out=str(out), progress=False)
    finally:
        progress.clear_stop()
    status, message = read_status(out)
    assert status == STATUS_INTERRUPTED and "--resume" in message
    assert len(series(out)["series/displacement"]) < 20  # 1 d at 0.05 d per sample


def poison_after(monkeypatch, sample: int, world: int = 0):
    """Make world `world`'s grain 0 position NaN right after the end of its output interval
    `sample` (once the event has staged the state there, before the steps after it)."""
    from warpfiber.experiment import WorldRun

    real = WorldRun.pass_interval

    def passed(self):
        real(self)
        if self.world == world and self.sample == sample:
            x = self.sim.d.grain_x.numpy().copy()
            x[world, 0, 0] = np.nan
            self.sim.d.grain_x.assign(x)

    monkeypatch.setattr(WorldRun, "pass_interval", passed)


def test_instability_stops_run_and_keeps_data(tmp_path, monkeypatch):
    """A NaN appearing in the drag stops the run with a message naming step, displacement and
    time step; the file is marked failed and keeps every sample so far."""
    poison_after(monkeypatch, 4)
    out = tmp_path / "bad.h5"
    with pytest.raises(SimulationError, match=r"NaN.*displacement .* d; dt = .*critical step"):
        run(load_config(None, TINY), out=str(out), progress=False)
    status, message = read_status(out)
    assert status == STATUS_FAILED and "NaN" in message
    with h5py.File(out, "r") as f:
        assert f["series/drag"].shape[0] == 4


def test_dt_above_critical_is_refused():
    cfg = load_config(None, TINY + ["time.dt=0.01"])
    with pytest.raises(ValueError, match=r"time\.dt: 0\.01 is above the critical time step"):
        run(cfg, out="never.h5", progress=False)
    assert not Path("never.h5").exists()


def test_quick_demo_drag_and_lift_positive(tmp_path):
    """The README demo: steady drag and lift are positive beyond two standard errors."""
    cfg = load_config(ROOT / "configs" / "quick.toml")
    s = run(cfg, out=str(tmp_path / "quick.h5"), progress=False)
    assert s["drag_mean"] > 2 * s["drag_sem"] > 0
    assert s["lift_mean"] > 2 * s["lift_sem"] > 0
    assert s["n_samples"] >= 80


@pytest.mark.parametrize("variant", [
    ["fiber.kind=disk", "fiber.disk_diameter=2.0"],
    ["fiber.rigid=true", "fiber.angle=45"],
    ["fiber.friction=0.0", "fiber.rigid=true", "fiber.angle=0"],
    ["bed.top_pressure=10.0"],
])
def test_paper_variants_run(tmp_path, variant):
    """Disk, rigid fiber at an angle, frictionless rigid fiber along the drag, top pressure wall:
    each runs to the end and the grains resist the drag (F_d > 0)."""
    cfg = load_config(None, TINY + variant)
    s = run(cfg, out=str(tmp_path / "v.h5"), progress=False)
    assert s["drag_mean"] > 0
    with h5py.File(tmp_path / "v.h5", "r") as f:
        nodes = f["fiber/nodes"][()]
    if cfg.fiber.rigid or cfg.fiber.kind == "disk":  # rigid: the shape only translates
        shift = nodes - nodes[:1]
        assert np.allclose(shift[..., 1], 0.0, atol=1e-12)
        assert np.allclose(shift[..., 0], shift[:, :1, 0], atol=1e-9)


def test_viewer_frame_holds_the_state_it_was_asked_at():
    """advance() starts a frame when the viewer asks and publishes it only after one or more
    further blocks are launched (the device never waits for the viewer): each frame must still
    hold the state of the step it was asked at. Three grains fall freely, so every step changes
    the positions."""
    falling = dict(grain_x=[[2.0, 10.0], [5.0, 12.0], [8.0, 14.0]], grain_r=[0.5, 0.4, 0.5], grain_v=[[0.1, 0.0]] * 3)
    twin = make_sim(**falling)
    expected = {}
    for _ in range(6):
        twin.step(10)
        expected[twin.step_count] = (twin.grain_positions().copy(), twin.node_positions().copy())

    class Viewer:  # asks for a frame whenever none is pending
        def __init__(self):
            self.frames = []

        def wanted(self):
            return True

        def publish(self, f):
            self.frames.append(f)

    cfg = load_config(None, [])
    for lag, steps in ((None, [10, 20, 30, 40, 50, 60]), (3, [10, 40])):  # None: sim.frame_lag, 1 on the CPU
        sim, viewer = make_sim(**falling), Viewer()
        seg = np.zeros((sim.m.n_seg, 2))
        assert advance(sim, 60, 10, viewer, lambda: frame(sim, cfg, seg), lag) == len(steps)
        assert [f.step for f in viewer.frames] == steps
        for f in viewer.frames:
            np.testing.assert_array_equal(f.grain_pos, expected[f.step][0])
            np.testing.assert_array_equal(f.nodes, expected[f.step][1])
    assert viewer.frames[0].grain_pos[0, 1] > viewer.frames[1].grain_pos[0, 1]  # they did fall
