"""Tests for warpfiber.runfile (h5py only, no Warp)."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

from warpfiber.runfile import (STATUS_KILLED, DamagedFile, FileBusy, Recorder, RunFileError, open_run, read_checkpoint,
                                read_status, write_summary)

N_GRAINS, N_NODES, N_SEG = 7, 5, 4
SCALARS = ["step", "time", "displacement"]
TEMPLATE = {"pos": ((N_GRAINS, 2), np.float64), "partners": ((N_GRAINS, 3), np.int32),
            "empty": ((0,), np.int32)}
ATTRS = {"config": "[run]\nname = 't'\n", "device": "cpu", "dt": 2e-6, "phi": 0.8,
         "rho": 0.95, "chi": 1.5, "note": "extra"}


def make(path, **kw):
    return Recorder.create(path, attrs=ATTRS, radii=np.linspace(0.45, 0.55, N_GRAINS),
                           n_nodes=N_NODES, n_segments=N_SEG, checkpoint_template=TEMPLATE,
                           checkpoint_scalars=SCALARS, **kw)


def sample(rec, i):
    rec.append_sample(0.1 * i, 0.05 * i, 1.0 + i, -0.5 * i, np.full((N_NODES, 2), float(i)),
                      np.full((N_SEG, 2), -float(i)))


def cp_arrays(k):
    rng = np.random.default_rng(k)
    return {"pos": rng.standard_normal((N_GRAINS, 2)),
            "partners": rng.integers(-2**31, 2**31 - 1, (N_GRAINS, 3), dtype=np.int32),
            "empty": np.zeros(0, np.int32)}


def cp_scalars(k):
    return {"step": float(k), "time": 0.1 * k + 1e-17, "displacement": np.pi * k}


def test_layout(tmp_path):
    p = tmp_path / "run.h5"
    with make(p) as rec:
        for i in range(3):
            sample(rec, i)
        rec.append_snapshot(0.2, np.ones((N_GRAINS, 2)))
        assert (rec.n_samples, rec.n_snapshots) == (3, 1)
        rec.mark_finished()
    with h5py.File(p, "r") as f:
        for k in ("config", "version", "device", "dt", "phi", "rho", "chi", "n_grains",
                  "n_nodes", "note"):
            assert k in f.attrs
        assert f.attrs["n_grains"] == N_GRAINS and f.attrs["n_nodes"] == N_NODES
        assert f.attrs["config"] == ATTRS["config"]
        assert sorted(f["series"]) == ["displacement", "drag", "lift", "time"]
        for k in f["series"]:
            assert f["series"][k].shape == (3,) and f["series"][k].dtype == np.float64
        np.testing.assert_array_equal(f["series/drag"][...], [1.0, 2.0, 3.0])
        assert sorted(f["fiber"]) == ["nodes", "segment_force"]
        assert f["fiber/nodes"].shape == (3, N_NODES, 2)
        assert f["fiber/segment_force"].shape == (3, N_SEG, 2)
        assert f["fiber/nodes"].dtype == f["fiber/segment_force"].dtype == np.float64
        assert sorted(f["bed"]) == ["positions", "radii", "snapshot_time"]
        assert f["bed/radii"].shape == (N_GRAINS,)
        assert f["bed/positions"].shape == (1, N_GRAINS, 2)
        assert f["bed/positions"].dtype == np.float64
        assert f["bed/snapshot_time"].shape == (1,)
        assert isinstance(f["summary"], h5py.Group)
        assert set(f["checkpoint"]) == {"a", "b"}
        assert set(f["checkpoint/a"]) == {"pos", "partners", "empty", "_meta", "_scalars"}
        assert f["checkpoint/a/partners"].dtype == np.int32
    assert read_status(p) == (1, "")


def test_zero_segments(tmp_path):
    p = tmp_path / "disk.h5"
    with Recorder.create(p, attrs=ATTRS, radii=np.ones(3), n_nodes=1, n_segments=0,
                         checkpoint_template={}, checkpoint_scalars=["step"]) as rec:
        rec.append_sample(0.0, 0.0, 1.0, 0.0, np.zeros((1, 2)), np.zeros((0, 2)))
        rec.write_checkpoint({}, {"step": 1.0})
    with open_run(p) as f:
        assert f["fiber/segment_force"].shape == (1, 0, 2)
    assert read_checkpoint(p) == ({}, {"step": 1.0})


def test_missing_attrs_rejected(tmp_path):
    with pytest.raises(RunFileError, match="chi"):
        Recorder.create(tmp_path / "x.h5", attrs={"config": "", "device": "cpu", "dt": 1.0,
                                                  "phi": 1.0, "rho": 1.0},
                        radii=np.ones(2), n_nodes=2, n_segments=1, checkpoint_template={},
                        checkpoint_scalars=[])


def test_live_reader_sees_rows(tmp_path):
    p = tmp_path / "live.h5"
    rec = make(p)
    sample(rec, 0)
    f = open_run(p)
    try:
        assert f["series/time"].shape == (1,)
        for i in range(1, 4):
            sample(rec, i)
        rec.append_snapshot(1.0, np.zeros((N_GRAINS, 2)))
        for name in ("series/time", "fiber/nodes", "bed/positions"):
            f[name].refresh()
        assert f["series/time"].shape == (4,)
        assert f["fiber/nodes"].shape == (4, N_NODES, 2)
        assert f["fiber/nodes"][3, 0, 0] == 3.0
        assert f["bed/positions"].shape == (1, N_GRAINS, 2)
        rec.write_checkpoint(cp_arrays(1), cp_scalars(1))
        assert read_checkpoint(p)[1] == cp_scalars(1)
        assert read_status(p)[0] == 0
    finally:
        f.close()
        rec.close()


def test_checkpoint_slots(tmp_path):
    p = tmp_path / "cp.h5"
    with make(p) as rec:
        with pytest.raises(RunFileError):
            read_checkpoint(p)
        for k in range(1, 4):
            sample(rec, k)
            rec.write_checkpoint(cp_arrays(k), cp_scalars(k))
            arrays, scalars = read_checkpoint(p)
            assert scalars == cp_scalars(k)
            for name, v in cp_arrays(k).items():
                assert arrays[name].dtype == v.dtype
                assert arrays[name].tobytes() == v.tobytes()
        with pytest.raises(RunFileError, match="partners"):
            rec.write_checkpoint({**cp_arrays(0), "partners": np.zeros((N_GRAINS, 3))},
                                 cp_scalars(0))
    with h5py.File(p, "r") as f:
        metas = {s: f[f"checkpoint/{s}/_meta"][...].tolist() for s in "ab"}
    assert metas == {"a": [1, 3, 3, 0], "b": [1, 2, 2, 0]}
    # simulate a kill mid-write of the newest slot: fall back to the other one
    with h5py.File(p, "r+") as f:
        f["checkpoint/a/_meta"][0] = 0
    arrays, scalars = read_checkpoint(p)
    assert scalars == cp_scalars(2)
    assert arrays["partners"].tobytes() == cp_arrays(2)["partners"].tobytes()


def test_resume_truncates_and_appends(tmp_path):
    p = tmp_path / "res.h5"
    rec = make(p)
    for i in range(5):
        sample(rec, i)
    rec.append_snapshot(0.0, np.zeros((N_GRAINS, 2)))
    rec.write_checkpoint(cp_arrays(7), cp_scalars(7))  # at 5 samples, 1 snapshot
    for i in range(5, 9):
        sample(rec, i)
    rec.append_snapshot(1.0, np.ones((N_GRAINS, 2)))
    rec.close()  # left "running", like a dead writer

    rec, arrays, scalars = Recorder.resume(p)
    try:
        assert (rec.n_samples, rec.n_snapshots) == (5, 1)
        assert scalars == cp_scalars(7)
        assert arrays["pos"].tobytes() == cp_arrays(7)["pos"].tobytes()
        with open_run(p) as f:
            assert f["series/lift"].shape == (5,) and f["fiber/nodes"].shape[0] == 5
            assert f["bed/positions"].shape[0] == 1 and f["bed/snapshot_time"].shape == (1,)
        sample(rec, 50)
        rec.write_checkpoint(cp_arrays(8), cp_scalars(8))
        rec.mark_failed("boom " * 200)
    finally:
        rec.close()
    with h5py.File(p, "r") as f:
        np.testing.assert_array_equal(f["series/drag"][...], [1, 2, 3, 4, 5, 51])
        assert f["fiber/segment_force"].shape == (6, N_SEG, 2)
    status, msg = read_status(p)
    assert status == 2 and msg.startswith("boom") and len(msg) <= 512
    _, scalars = read_checkpoint(p)
    assert scalars == cp_scalars(8)


def test_resume_without_checkpoint(tmp_path):
    p = tmp_path / "nocp.h5"
    with make(p) as rec:
        sample(rec, 0)
    with pytest.raises(RunFileError, match="no valid checkpoint"):
        Recorder.resume(p)


def test_write_summary(tmp_path):
    p = tmp_path / "sum.h5"
    with make(p) as rec:
        sample(rec, 0)
        rec.mark_finished()
    write_summary(p, {"drag_mean": 1.5, "Cd": np.float32(2.0), "n_blocks": 4})
    write_summary(p, {"Cl": 0.25})
    with open_run(p) as f:
        a = dict(f["summary"].attrs)
    assert a == {"drag_mean": 1.5, "Cd": 2.0, "n_blocks": 4.0, "Cl": 0.25}


WRITER = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {root!r})
    from test_recorder import make, sample, cp_arrays, cp_scalars
    rec = make({path!r})
    i = 0
    while True:
        sample(rec, i)
        if i % 3 == 2:
            rec.append_snapshot(float(i), np.full(({n}, 2), float(i)))
            rec.write_checkpoint(cp_arrays(i), cp_scalars(i))
        i += 1
""")


def rows_seen(p) -> int:
    try:
        with open_run(p) as f:
            return f["series/time"].shape[0]
    except (OSError, KeyError, DamagedFile):
        return 0


def wait_for_rows(proc, p, n) -> int:
    deadline, seen = time.time() + 60, 0
    while seen < n:
        assert proc.poll() is None, "writer died on its own"
        assert time.time() < deadline, "writer too slow"
        time.sleep(0.05)
        seen = rows_seen(p)
    return seen


def test_sigkill_safety(tmp_path):
    p = str(tmp_path / "kill.h5")
    code = WRITER.format(root=os.path.dirname(__file__), path=p, n=N_GRAINS)
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        seen = wait_for_rows(proc, p, 40)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with open_run(p) as f:
        lengths = [f[f"series/{k}"].shape[0] for k in ("time", "displacement", "drag", "lift")]
        lengths += [f["fiber/nodes"].shape[0], f["fiber/segment_force"].shape[0]]
        # a kill inside a flush can leave one dataset a row ahead of the others
        assert min(lengths) >= seen and max(lengths) - min(lengths) <= 1
        n = min(lengths)
        np.testing.assert_array_equal(f["series/drag"][:n], 1.0 + np.arange(n))
    arrays, scalars = read_checkpoint(p)
    k = int(scalars["step"])
    assert scalars == cp_scalars(k) and k % 3 == 2
    assert arrays["partners"].tobytes() == cp_arrays(k)["partners"].tobytes()
    # a dead writer's file says so, and resumes
    assert read_status(p)[0] == STATUS_KILLED
    rec, _, scalars = Recorder.resume(p)
    assert rec.n_samples == k + 1 and rec.n_snapshots == (k + 1) // 3
    sample(rec, 1000)
    rec.close()
    with h5py.File(p, "r") as f:
        assert f["series/time"].shape == (k + 2,)


def test_a_live_writers_file_is_not_opened_for_writing(tmp_path):
    """Summarising or resuming a file whose writer is alive is refused (its write lock: two
    processes writing one file corrupt it); the writer goes on, readers follow it."""
    p = str(tmp_path / "live.h5")
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=os.path.dirname(__file__), path=p, n=N_GRAINS)])
    try:
        seen = wait_for_rows(proc, p, 5)
        with pytest.raises(FileBusy, match=f"process {proc.pid} "):
            write_summary(p, {"drag_mean": 1.0})
        with pytest.raises(FileBusy, match=f"process {proc.pid} "):
            Recorder.resume(p)
        wait_for_rows(proc, p, seen + 20)  # still appending, still readable
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert read_status(p)[0] == STATUS_KILLED  # once it is dead, it resumes
    Recorder.resume(p)[0].close()
