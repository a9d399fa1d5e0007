"""`warpfiber export`: the ParaView time series, read back with VTK's own VTKHDF reader."""

import math
from pathlib import Path

import h5py
import numpy as np
import pytest

import vtk  # the `export` extra, part of `test`
from vtk.util.numpy_support import vtk_to_numpy

from warpfiber.cli import main
from warpfiber.config import load_config
from warpfiber.runfile import Recorder, read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
# the demo with a short drag; a checkpoint at 1 d, where a bed snapshot is taken too
SHORT = ["drag.distance=2", "drag.steady_from=1", "output.snapshot_every=0.5", "output.checkpoint_every=1"]


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    base = tmp_path_factory.getbasetemp()
    out = tmp_path_factory.mktemp("export") / "demo.h5"
    args = ["run", str(ROOT / "configs" / "quick.toml"), "--out", str(out)]
    for kv in SHORT:
        args += ["--set", kv]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WARPFIBER_CACHE", str(base / "beds"))
        assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def exported(run_file):
    assert main(["export", str(run_file)]) == 0
    return run_file.with_name("demo-paraview")


def read_steps(path):
    """[(time, vtkPolyData)] of every step of a VTKHDF file, through vtkHDFReader."""
    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(path))
    reader.UpdateInformation()
    times = reader.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    steps = []
    for i in range(reader.GetNumberOfSteps()):
        reader.SetStep(i)
        reader.Update()
        out = vtk.vtkPolyData()
        out.DeepCopy(reader.GetOutput())
        steps.append((times[i], out))
    return steps


def points(poly):
    return vtk_to_numpy(poly.GetPoints().GetData())


def point_array(poly, name):
    return vtk_to_numpy(poly.GetPointData().GetArray(name))


def cell_array(poly, name):
    return vtk_to_numpy(poly.GetCellData().GetArray(name))


def test_grains_are_the_snapshots_at_their_displacement(run_file, exported):
    with h5py.File(run_file, "r") as f:
        pos, t_snap, radii = f["bed/positions"][()], f["bed/snapshot_time"][()], f["bed/radii"][()]
        disp_at = dict(zip(f["series/time"][()], f["series/displacement"][()]))
    steps = read_steps(exported / "grains.vtkhdf")
    assert len(steps) == len(pos) == 5  # 0, 0.5, ..., 2 d
    for (time, poly), p, t in zip(steps, pos, t_snap):
        assert time == disp_at.get(t, 0.0)  # the sample's displacement, 0 for the first snapshot
        assert poly.GetNumberOfVerts() == len(p)
        np.testing.assert_array_equal(points(poly)[:, :2], p)  # float64 kept: exact
        np.testing.assert_array_equal(points(poly)[:, 2], 0.0)
        np.testing.assert_array_equal(point_array(poly, "radius"), radii)


def test_fiber_is_a_polyline_with_the_segment_forces_of_each_sample(run_file, exported):
    with h5py.File(run_file, "r") as f:
        nodes, force, disp = f["fiber/nodes"][()], f["fiber/segment_force"][()], f["series/displacement"][()]
        d_f = float(f.attrs["fiber_diameter"])
    steps = read_steps(exported / "fiber.vtkhdf")
    assert [t for t, _ in steps] == list(disp)
    n_nodes = nodes.shape[1]
    for (_, poly), x, fs in zip(steps, nodes, force):
        np.testing.assert_array_equal(points(poly)[:, :2], x)
        assert poly.GetNumberOfLines() == n_nodes - 1  # one cell per segment, node i to i + 1
        cells = [[poly.GetCell(i).GetPointId(k) for k in range(poly.GetCell(i).GetNumberOfPoints())]
                 for i in range(poly.GetNumberOfCells())]
        assert cells == [[i, i + 1] for i in range(n_nodes - 1)]
        np.testing.assert_array_equal(cell_array(poly, "drag"), fs[:, 0])
        np.testing.assert_array_equal(cell_array(poly, "lift"), fs[:, 1])
        np.testing.assert_array_equal(point_array(poly, "radius"), d_f / 2)
    assert np.abs(force[-1]).sum() > 0  # the dragged fiber has forces to compare


def test_checkpoint_step_has_velocities_and_resting_grains_carry_their_weight(run_file, exported):
    arrays, scalars = read_checkpoint(run_file)
    steps = read_steps(exported / "grains.vtkhdf")
    at = [i for i, (t, _) in enumerate(steps) if t == scalars["displacement"]]
    assert at == [2]  # the checkpoint at 1 d is the snapshot at 1 d, not an extra step
    for i, (_, poly) in enumerate(steps):
        fields = point_array(poly, "velocity"), point_array(poly, "contact_force")
        assert all(np.isnan(a).all() != (i == 2) for a in fields)  # only the checkpoint's step has them
    poly = steps[2][1]
    np.testing.assert_array_equal(points(poly)[:, :2], arrays["grain_x"][0])
    np.testing.assert_array_equal(point_array(poly, "velocity")[:, :2], arrays["grain_v"][0])
    # a grain at rest has a net contact force equal to its weight (m g, m = rho_g 4/3 pi r^3);
    # far from the fiber most grains rest, so the median ratio is 1 (the demo's: 0.999; a sum
    # of |f| over contacts, or a force in other units, would be far off)
    cfg = load_config(ROOT / "configs" / "quick.toml", SHORT)
    r = point_array(poly, "radius")
    weight = cfg.bed.density * 4.0 / 3.0 * math.pi * r**3 * cfg.gravity.g
    nodes = read_steps(exported / "fiber.vtkhdf")[int(scalars["sample"]) - 1][1]
    gap = np.min(np.linalg.norm(points(poly)[:, None, :2] - points(nodes)[None, :, :2], axis=2), axis=1)
    far = gap > 5.0
    assert far.sum() > 500
    assert np.median(point_array(poly, "contact_force")[far] / weight[far]) == pytest.approx(1.0, abs=0.05)


def test_walls(run_file, exported):
    cfg = load_config(ROOT / "configs" / "quick.toml", SHORT)
    steps = read_steps(exported / "walls.vtkhdf")
    assert len(steps) == 5
    for _, poly in steps:  # a free surface: the floor alone, across the box
        assert poly.GetNumberOfLines() == 1
        np.testing.assert_array_equal(points(poly), [[0, 0, 0], [cfg.bed.length, 0, 0]])


def fake_run_file(path, overrides, snapshots):
    """A run file with `snapshots` bed snapshots of 3 grains and no checkpoint."""
    cfg = load_config(None, overrides)
    rec = Recorder.create(path, attrs={"config": cfg.to_toml(), "device": "cpu", "dt": 1e-3, "phi": 0.8,
                                       "rho": 1.5, "chi": 1.0},
                          radii=np.array([0.5, 0.45, 0.55]), n_nodes=3, n_segments=2,
                          checkpoint_template={"x": ((2,), np.float64)}, checkpoint_scalars=["step"])
    with rec:
        for k in range(snapshots):
            rec.append_sample(0.1 * (k + 1), 0.05 * (k + 1), 1.0, 0.5, np.zeros((3, 2)), np.ones((2, 2)))
            rec.append_snapshot(0.1 * (k + 1), np.array([[1.0, 0.5], [2.0, 0.45], [1.5, 1.3 + k]]))
        rec.mark_finished()
    return path


def test_top_wall_rests_on_the_highest_grain_and_no_checkpoint_is_a_note(tmp_path, capsys):
    run = fake_run_file(tmp_path / "top.h5", ["bed.top_pressure=10", "bed.length=8", "bed.height=4",
                                              "fiber.length=1.5", "fiber.depth=2"], snapshots=2)
    assert main(["export", str(run), "--to", str(tmp_path / "pv")]) == 0
    assert "no velocities or contact forces" in capsys.readouterr().err
    walls = read_steps(tmp_path / "pv" / "walls.vtkhdf")
    assert [t for t, _ in walls] == [0.05, 0.1]
    for k, (_, poly) in enumerate(walls):
        top = 1.3 + k + 0.55
        np.testing.assert_array_equal(points(poly), [[0, 0, 0], [8, 0, 0], [0, top, 0], [8, top, 0]])
    grains = read_steps(tmp_path / "pv" / "grains.vtkhdf")
    assert all(np.isnan(point_array(p, "contact_force")).all() for _, p in grains)


def test_file_without_snapshots_is_a_one_line_error(tmp_path, capsys):
    run = fake_run_file(tmp_path / "empty.h5", [], snapshots=0)
    assert main(["export", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no bed snapshots" in err and "empty.h5" in err
    assert not (tmp_path / "empty-paraview").exists()
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    assert main(["export", str(other)]) == 2
    assert "not a warpfiber run file" in capsys.readouterr().err


def test_to_names_a_directory(run_file, tmp_path, capsys):
    assert main(["export", str(run_file), "--to", str(tmp_path / "run.vtkhdf")]) == 2
    assert "give a directory" in capsys.readouterr().err and not (tmp_path / "run.vtkhdf").exists()
