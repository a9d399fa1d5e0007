"""Damaged files and concurrent writers (issue 23's items 1-8), through the installed `warpfiber`
command on the demo's file: each command refuses a bad file within seconds in one line with exit
code 2, never hangs (every call has a time limit), and leaves the file's bytes as they were."""
import csv
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

from warpfiber.runfile import STATUS_FINISHED, STATUS_KILLED, DamagedFile, open_run, read_status

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(sys.executable).with_name("warpfiber")
WARPFIBER = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "warpfiber.cli"]
# the demo for 3 d: a checkpoint at 2 d, and a steady window (2-3 d) of one 1 d block, too short
# for standard errors
SHORT = ["--set", "drag.distance=3", "--set", "drag.steady_from=2"]
DEMO = ["run", str(ROOT / "configs" / "quick.toml"), *SHORT]
SECONDS = 30  # time limit of a command that only reads (a hang is what fails)
RUN_SECONDS = 240  # of a command that prepares and drags (a first preparation of the bed included)


def warpfiber(*args, cwd, timeout=SECONDS):
    """Run the command; (exit code, stdout, stderr)."""
    p = subprocess.run([*WARPFIBER, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def refused(rc, err, *words):
    """Exit 2 with one line on stderr naming the cause."""
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    for w in words:
        assert w in lines[0], err


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo's file (3 d of drag), written while a second run on the same output was tried
    (item 3); and a run SIGKILLed once it wrote a sample (item 8)."""
    d = tmp_path_factory.mktemp("files")
    os.environ.setdefault("WARPFIBER_CACHE", str(tmp_path_factory.getbasetemp() / "beds"))
    log = open(d / "first.txt", "w")  # a file, not a pipe: the run's progress never blocks on it
    first = subprocess.Popen([*WARPFIBER, *DEMO, "--out", "demo.h5"], cwd=d, stdout=log, stderr=log)
    try:
        deadline = time.time() + RUN_SECONDS
        while not (d / "demo.h5").exists() and first.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        try:
            second = warpfiber(*DEMO, "--out", "demo.h5", cwd=d, timeout=60)  # refused at once, or it hangs
        except subprocess.TimeoutExpired:
            second = (None, "", "timed out")
        first.wait(timeout=RUN_SECONDS)
    except subprocess.TimeoutExpired:
        pass
    finally:
        first.kill()
        first.wait()
        log.close()
    second = (*second, first.returncode, digest(d / "demo.h5") if (d / "demo.h5").exists() else "")
    try:
        finished = read_status(d / "demo.h5")[0] == STATUS_FINISHED
    except Exception:
        finished = False
    if not finished:  # the other items need the demo's file whatever item 3 did to it
        os.unlink(d / "demo.h5")
        assert warpfiber(*DEMO, "--out", "demo.h5", cwd=d, timeout=RUN_SECONDS)[0] == 0

    killed = subprocess.Popen([*WARPFIBER, *DEMO, "--out", "killed.h5"], cwd=d, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + RUN_SECONDS
        while time.time() < deadline and killed.poll() is None:
            try:
                with open_run(d / "killed.h5") as f:
                    if f["series/drag"].shape[0] > 0:
                        break
            except DamagedFile:  # empty: the run still prepares
                pass
            time.sleep(0.2)
    finally:
        killed.send_signal(signal.SIGKILL)
        killed.wait()
    return d, second


def test_1_a_file_cut_in_its_metadata_is_refused_by_every_command_at_once(demo):
    d, _ = demo
    cut = d / "cut.h5"
    cut.write_bytes((d / "demo.h5").read_bytes()[:20000])
    before = digest(cut)
    for args in (["analyze", "cut.h5"], ["run", "--resume", "cut.h5"], ["bench", "--from-run", "cut.h5"],
                 ["view", "cut.h5", "--port", "8391"]):
        refused(*warpfiber(*args, cwd=d)[::2], "cut.h5 is cut short (20000 of", "copy it again")
    assert digest(cut) == before


def test_2_a_file_cut_in_its_data_is_refused_and_resume_writes_nothing(demo):
    d, _ = demo
    data = (d / "demo.h5").read_bytes()
    cut = d / "c70.h5"
    cut.write_bytes(data[:len(data) * 7 // 10])
    before = digest(cut)
    refused(*warpfiber("analyze", "c70.h5", cwd=d)[::2], "c70.h5 is cut short")
    refused(*warpfiber("run", "--resume", "c70.h5", cwd=d)[::2], "c70.h5 is cut short")
    assert digest(cut) == before  # not extended, not rerun


def test_3_a_second_run_on_a_file_being_written_is_refused_and_a_finished_file_kept(demo):
    d, (rc, _, err, first_rc, first_digest) = demo
    refused(rc, err, "demo.h5 is being written by")
    assert first_rc == 0 and digest(d / "demo.h5") == first_digest, (d / "first.txt").read_text()
    assert read_status(d / "demo.h5")[0] == STATUS_FINISHED
    with h5py.File(d / "demo.h5", "r") as f:
        drag = f["series/drag"][()]
    assert len(drag) == 60 and (drag != 0).all()
    before = digest(d / "demo.h5")
    refused(*warpfiber(*DEMO, "--out", "demo.h5", cwd=d, timeout=RUN_SECONDS)[::2],
            "demo.h5 holds a finished run", "--force")
    assert digest(d / "demo.h5") == before


def test_4_a_file_that_is_no_hdf5_or_missing_is_refused_in_one_line(demo):
    d, _ = demo
    (d / "text.h5").write_text("not a run file\n")
    before = digest(d / "text.h5")
    for args in (["analyze", "text.h5"], ["run", "--resume", "text.h5"], ["bench", "--from-run", "text.h5"],
                 ["view", "text.h5", "--port", "8392"]):
        refused(*warpfiber(*args, cwd=d)[::2], "text.h5 is not an HDF5 file")
    assert digest(d / "text.h5") == before
    refused(*warpfiber("view", "missing.h5", "--port", "8393", cwd=d)[::2], "missing.h5: no such file")


def test_5_resuming_a_finished_run_says_so_and_changes_nothing(demo):
    d, _ = demo
    before = digest(d / "demo.h5")
    rc, out, err = warpfiber("run", "--resume", "demo.h5", cwd=d, timeout=RUN_SECONDS)
    assert rc == 0 and "demo.h5 is finished: nothing to resume" in err, err
    assert digest(d / "demo.h5") == before


def test_6_report_of_a_missing_directory_is_refused(demo):
    d, _ = demo
    refused(*warpfiber("report", "nonexist_dir", cwd=d)[::2], "nonexist_dir: no such directory")
    assert not (d / "nonexist_dir").exists()


def test_7_missing_values_are_null_in_json_and_said_in_the_sweep(demo):
    d, _ = demo
    before = digest(d / "demo.h5")
    rc, out, err = warpfiber("analyze", "--json", "demo.h5", cwd=d)
    assert rc == 0, err
    summary = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert summary["drag_sem"] is None and summary["lift_sem"] is None and summary["drag_mean"] > 0
    assert "fewer than 2 blocks" in err
    assert digest(d / "demo.h5") == before  # the same summary is not stored again
    # a window beyond the recorded 3 d is named as such
    rc, out, err = warpfiber("analyze", "--no-write", "--steady-from", "1", "--steady-to", "5", "demo.h5", cwd=d)
    assert rc == 0 and "lies partly beyond the recorded data (up to 3" in err, err  # 3 d or a sample past it
    # a sweep whose one run is this finished file: skipped, its missing values said, not `nan`
    sweep = d / "s.toml"
    sweep.write_text(f'[sweep]\nname = "s"\nbase = "{ROOT / "configs" / "quick.toml"}"\nout_dir = "s"\n'
                     '[set]\n"drag.distance" = 3\n"drag.steady_from" = 2\n')
    (d / "s").mkdir()
    shutil.copy(d / "demo.h5", d / "s" / "s.h5")
    rc, out, err = warpfiber("sweep", "s.toml", cwd=d)
    assert rc == 0 and "skipped" in out and "nan" not in out, out + err
    assert "warning: s: drag_sem, lift_sem n/a (missing)" in out
    with open(d / "s" / "sweep.csv") as fh:
        row = next(csv.DictReader(fh))
    assert row["drag_sem"] == "n/a" and float(row["drag_mean"]) > 0


def test_8_a_killed_run_is_reported_killed(demo):
    d, _ = demo
    killed = d / "killed.h5"
    assert read_status(killed)[0] == STATUS_KILLED
    before = digest(killed)
    rc, out, err = warpfiber("analyze", "killed.h5", "--steady-from", "0", "--steady-to", "1", cwd=d)
    assert rc == 0 and "summary not stored: killed.h5 is killed (its writer died)" in err, err
    assert digest(killed) == before
