"""The run file (one HDF5 file per run): its schema, its one writer (`Recorder`) and its one
reader (`open_run` -> `RunFile`). The layout is SPEC §4 and docs/output.md:

    root attrs   config (resolved TOML), version, device, dt, phi, rho, chi, n_grains, n_nodes,
                 writer (host:pid), resume_log, and what analysis and the viewer read
                 (run_attrs in experiment.py)
    /series/{time, displacement, drag, lift}      (samples,)       one row per output interval
    /fiber/nodes (samples, n_nodes, 2), /fiber/segment_force (samples, n_segments, 2)
    /bed/radii (n_grains,), /bed/positions (snapshots, n_grains, 2), /bed/snapshot_time
    /summary     attrs (analysis.SUMMARY_KEYS)
    /checkpoint/{a,b}/...  two alternating slots for exact resume; _meta = valid, seq,
                 n_samples, n_snapshots
    /status      STATUS_RUNNING, STATUS_FINISHED, STATUS_FAILED, STATUS_INTERRUPTED;
                 /status_message says why

The writer uses HDF5 SWMR: every object is created up front, then SWMR mode is switched on, so
readers follow a file that is still being written and the file stays readable if the writer is
killed; a kill while one checkpoint slot is written leaves the other intact.

Who writes: a process that writes a run file (a run, a resume, analyze storing /summary) holds the
file's write lock (`WriteLock`: an fcntl lock on the file itself, released by the kernel when the
process ends, however it ends). A second writer is refused (`FileBusy`); a reader asks the lock
whether a writer is alive, so a file whose /status still says running with nobody holding the lock
is reported as STATUS_KILLED (never stored). Readers never change a file. Damaged files are
`h5check`'s business.
"""
from __future__ import annotations

import errno
import fcntl
import os
import socket
import struct
from datetime import datetime, timezone

import h5py
import numpy as np

from . import h5check
from .h5check import DamagedFile

__all__ = ["RunFileError", "FileBusy", "DamagedFile", "WriteLock", "RunFile", "open_run", "claim_output",
           "Recorder", "compact_copy", "read_checkpoint", "read_status", "write_summary", "status_name",
           "STATUS_RUNNING", "STATUS_FINISHED", "STATUS_FAILED", "STATUS_INTERRUPTED", "STATUS_KILLED"]

# ----------------------------------------------------------------------------- schema
STATUS_RUNNING, STATUS_FINISHED, STATUS_FAILED, STATUS_INTERRUPTED = 0, 1, 2, 3
STATUS_KILLED = 4  # reported, never stored: /status says running and no process holds the write lock
_STATUS_NAMES = {STATUS_RUNNING: "running", STATUS_FINISHED: "finished", STATUS_FAILED: "failed",
                 STATUS_INTERRUPTED: "interrupted", STATUS_KILLED: "killed (its writer died)"}
SERIES = ("time", "displacement", "drag", "lift")
SAMPLE_DATASETS = tuple(f"series/{n}" for n in SERIES) + ("fiber/nodes", "fiber/segment_force")
SNAPSHOT_DATASETS = ("bed/positions", "bed/snapshot_time")
REQUIRED_ATTRS = ("config", "device", "dt", "phi", "rho", "chi")
_MSG_LEN = 512
_SLOTS = ("a", "b")


def status_name(status: int | None) -> str:
    """"running", "finished", ... for a status code (None: a file without /status)."""
    return _STATUS_NAMES.get(status, "unknown (no /status)" if status is None else f"status {status}")


class RunFileError(RuntimeError):
    """A run file that cannot be used as asked (no checkpoint, finished, misuse of the writer)."""


class FileBusy(RunFileError):
    """Another process holds the file's write lock (it is writing the file)."""


# ----------------------------------------------------------------------------- lock
# struct flock: l_type, l_whence, l_start, l_len (0: to the end of file), l_pid, padding
_FLOCK = "hhqqi4x"
# Linux open-file-description locks: owned by the open file (not the process), so a reader of the
# same file in the writer's process cannot release them, and they do not mix with the flock()
# locks HDF5 takes. Elsewhere POSIX record locks (released when the process closes any copy).
_SETLK = getattr(fcntl, "F_OFD_SETLK", fcntl.F_SETLK)
_GETLK = getattr(fcntl, "F_OFD_GETLK", fcntl.F_GETLK)


def _flock(kind: int) -> bytes:
    return struct.pack(_FLOCK, kind, os.SEEK_SET, 0, 0, 0)


def writer_alive(path) -> bool:
    """Whether a process holds the write lock of `path` (is writing it)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        return struct.unpack(_FLOCK, fcntl.fcntl(fd, _GETLK, _flock(fcntl.F_WRLCK)))[0] != fcntl.F_UNLCK
    finally:
        os.close(fd)


def _busy(path) -> FileBusy:
    who = "another process"
    try:
        layout = h5check.inspect(path)
        with h5check.open_read(path, layout, h5check.LIVE_ATTEMPTS) as f:
            host, _, pid = str(f.attrs.get("writer", "")).rpartition(":")
        if pid.isdigit():
            who = f"process {pid}" + ("" if host == socket.gethostname() else f" on {host}")
    except Exception:  # still empty (the run prepares), or unreadable: the lock is what counts
        pass
    return FileBusy(f"{path} is being written by {who} (a run still going?): wait for it, stop it, or choose another "
                    "output; `warpfiber view` and `warpfiber analyze --no-write` read it meanwhile")


class WriteLock:
    """The exclusive write lock of one run file, held from before the file is written until the
    writer closes it. create: make an empty file if there is none (a new run's output, claimed
    before the run prepares its bed)."""

    def __init__(self, path, create: bool = False):
        self.path = str(path)
        self.created = create and not os.path.exists(self.path)
        self._fd = os.open(self.path, os.O_RDWR | (os.O_CREAT if create else 0), 0o666)
        try:
            fcntl.fcntl(self._fd, _SETLK, _flock(fcntl.F_WRLCK))
        except OSError as e:
            os.close(self._fd)
            self._fd = None
            if e.errno in (errno.EAGAIN, errno.EACCES):
                raise _busy(self.path) from None
            raise

    def release(self, remove_empty: bool = False) -> None:
        """Give the lock up (idempotent); remove_empty: also delete the file this lock created if
        nothing was written into it."""
        if self._fd is None:
            return
        if remove_empty and self.created and os.fstat(self._fd).st_size == 0:
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None


def claim_output(path, force: bool = False) -> WriteLock:
    """The write lock of a new run's output file, taken before the run starts: FileBusy while
    another process writes the file; RunFileError for a finished run's file or a file that is
    no run file, unless force (then it is overwritten)."""
    lock = WriteLock(path, create=True)
    if lock.created or force or os.path.getsize(path) == 0:
        return lock
    try:
        h5check.inspect(path)
    except DamagedFile as e:
        lock.release()
        raise RunFileError(f"{e}; it exists: give --force to overwrite it, or choose another output") from None
    try:
        with RunFile(path, attempts=1) as rf:
            finished = rf.status == STATUS_FINISHED
    except DamagedFile:
        finished = False  # a damaged run file: nothing in it to keep
    if finished:
        lock.release()
        raise RunFileError(f"{path} holds a finished run: give --force to overwrite it, or choose another output")
    return lock


# ----------------------------------------------------------------------------- reader
def _text(v) -> str:
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)


class RunFile:
    """A run file open for reading (`open_run`): checked before HDF5 reads it (h5check), opened
    read-only with bounded metadata retries, never changed. Also while a writer appends to it:
    ``rf[name]`` returns the object refreshed to the rows written so far (lengths of different
    datasets may differ by a row while the writer appends; `n_samples` is the minimum).

    attempts: metadata read attempts (None: `h5check.LIVE_ATTEMPTS` while a writer holds the
    file's lock, else 1)."""

    def __init__(self, path, attempts: int | None = None):
        self.path = str(path)
        self.layout = h5check.inspect(self.path)
        self.writer_alive = writer_alive(self.path)
        if attempts is None:
            attempts = h5check.LIVE_ATTEMPTS if self.writer_alive else 1
        self.h5 = h5check.open_read(self.path, self.layout, attempts)
        self.swmr = self.layout.version >= 2
        try:
            # visiting every object reads every object header (damage shows here, not later);
            # a writer's file may reach past its end until the writer's next write
            self.lost = h5check.beyond_end(self.h5, self.layout.size)
            if self.lost and not self.writer_alive:
                raise self.cut_short(self.lost, "copy it again, or continue its run with `warpfiber run --resume`")
            missing = [n for n in ("series/drag", "series/displacement", "fiber/nodes") if n not in self.h5]
            if missing:
                raise DamagedFile(f"{self.path} is not a warpfiber run file (no /{missing[0]}): give a file written "
                                  "by `warpfiber run`")
        except DamagedFile:
            self.h5.close()
            raise
        except (OSError, RuntimeError, KeyError, ValueError) as e:
            self.h5.close()
            raise h5check.damaged(self.path, e, None if self.writer_alive else self.layout) from None

    def cut_short(self, lost: dict, advice: str) -> DamagedFile:
        """The DamagedFile for datasets `lost` ({name: first row}) that reach past the file's end."""
        names = sorted(lost)
        more = f" and {len(names) - 1} more" if len(names) > 1 else ""
        return h5check.cut_short(self.path, self.layout, f"/{names[0]}{more} reach past its end", advice)

    # ---- objects
    def __getitem__(self, name):
        try:
            obj = self.h5[name]
            if self.swmr and isinstance(obj, h5py.Dataset):
                obj.refresh()
        except (OSError, RuntimeError, ValueError) as e:  # a KeyError (no such object) stays one
            raise h5check.damaged(self.path, e) from None
        return obj

    def __contains__(self, name) -> bool:
        return name in self.h5

    @property
    def attrs(self):
        return self.h5.attrs

    def read(self, name, rows=slice(None)) -> np.ndarray:
        """The rows `rows` of dataset `name` as numpy (h5py's errors as DamagedFile)."""
        ds = self[name]
        try:
            return ds[rows] if ds.shape else ds[()]
        except (OSError, RuntimeError, ValueError) as e:
            raise h5check.damaged(self.path, e) from None

    @property
    def n_samples(self) -> int:
        """Rows present in every sample dataset (/series, /fiber)."""
        return min(self[n].shape[0] for n in SAMPLE_DATASETS if n in self.h5)

    # ---- run
    def config(self):
        """The run's Config (the stored TOML, keys it lacks from the config key table)."""
        from .config import load_config_text

        return load_config_text(_text(self.attrs.get("config", "")), source=f"{self.path}:/config")

    @property
    def status(self) -> int | None:
        """STATUS_* of the run; STATUS_KILLED for a running file whose writer is gone; None
        for a file without /status."""
        if "status" not in self.h5:
            return None
        status = int(self.read("status"))
        return STATUS_KILLED if status == STATUS_RUNNING and not self.writer_alive else status

    @property
    def message(self) -> str:
        return _text(bytes(self.read("status_message"))).rstrip("\0") if "status_message" in self.h5 else ""

    @property
    def summary(self) -> dict:
        """The /summary attrs (numbers as Python floats)."""
        g = self.h5.get("summary")
        return {} if g is None else {k: (v.item() if hasattr(v, "item") else _text(v)) for k, v in g.attrs.items()}

    def checkpoint(self) -> tuple[dict, dict, list]:
        """(arrays, scalars, meta) of the latest valid checkpoint slot; re-checks meta so that a
        slot the writer rewrites meanwhile is not taken. RunFileError if there is none."""
        if "checkpoint" not in self.h5:
            raise RunFileError(f"{self.path} has no /checkpoint: it cannot be resumed")
        names = [_text(n) for n in self.h5["checkpoint"].attrs["scalar_names"]]
        for _ in range(5):
            metas = {s: [int(v) for v in self.read(f"checkpoint/{s}/_meta")] for s in _SLOTS}
            for seq, s in sorted(((m[1], s) for s, m in metas.items() if m[0]), reverse=True):
                g = self[f"checkpoint/{s}"]
                arrays = {k: self.read(f"checkpoint/{s}/{k}") for k in g if not k.startswith("_")}
                scalars = dict(zip(names, (float(v) for v in self.read(f"checkpoint/{s}/_scalars"))))
                meta = [int(v) for v in self.read(f"checkpoint/{s}/_meta")]
                if meta[0] and meta[1] == seq:
                    return arrays, scalars, meta + [s]
        raise RunFileError(f"{self.path}: no valid checkpoint (the run never wrote one): run it again")

    def close(self) -> None:
        self.h5.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def open_run(path) -> RunFile:
    """Open a run file for reading: the one way the package opens a run file (see `RunFile`).
    DamagedFile (one line: what is wrong, what to do) for a missing, damaged or foreign file."""
    return RunFile(path)


def read_checkpoint(path) -> tuple[dict, dict]:
    """(arrays, scalars) of the latest valid checkpoint slot; RunFileError if none."""
    with open_run(path) as rf:
        arrays, scalars, _ = rf.checkpoint()
    return arrays, scalars


def read_status(path) -> tuple[int | None, str]:
    """(status, message) of a run file: STATUS_* (STATUS_KILLED when its writer died)."""
    with open_run(path) as rf:
        return rf.status, rf.message


def write_summary(path, summary: dict) -> None:
    """Set ``/summary`` attrs (floats; strings kept as is), holding the file's write lock
    (FileBusy while another process writes it)."""
    lock = WriteLock(path)
    try:
        with h5py.File(path, "r+", locking=False) as f:
            g = f.require_group("summary")
            for k, v in summary.items():
                g.attrs[k] = v if isinstance(v, str) else float(v)
    finally:
        lock.release()


def compact_copy(src, dst, *, state: bool = False, local_forces: bool = True) -> None:
    """A small copy of the run file `src` (or of a compact copy) at `dst`, to carry finished runs
    off a machine: the root attributes, /status, /summary and the series as they are, the bed's
    radii and its last snapshot, the fiber's shapes and segment forces in float32 (relative
    round-off 6e-8: what `warpfiber report`, `plot` and `analyze` read), no checkpoint. With
    state=True the latest checkpoint is kept (the other slot only marked empty) and the shapes stay
    float64 instead (what `warpfiber bench --from-run` reads). With local_forces=False the segment
    forces (the local drag and lift along the fiber, Fig. 7: ~40 % of a copy) are left out too.
    Root attribute `compact` says which; gzip-compressed. A compact copy is never resumed
    (`Recorder.resume` refuses it)."""
    with open_run(src) as rf, h5py.File(dst, "w", libver="latest") as out:
        out.attrs.update(dict(rf.attrs))
        out.attrs["compact"] = ("the latest checkpoint kept, older bed snapshots dropped" if state else
                                "fiber shapes and segment forces in float32, older bed snapshots and checkpoints "
                                "dropped") + ("" if local_forces else "; no segment forces")
        older = None
        if state and "checkpoint" in rf:
            latest = rf.checkpoint()[2][4]
            older = f"checkpoint/{'b' if latest == 'a' else 'a'}/"
            out[older + "_meta"] = np.zeros(4, dtype=np.int64)  # not valid: `RunFile.checkpoint` skips it

        def copy(name, obj):
            if (name.startswith("checkpoint") and not state) or (older and (name + "/").startswith(older)) or \
                    (name == "fiber/segment_force" and not local_forces):
                return
            if isinstance(obj, h5py.Group):
                out.require_group(name).attrs.update(dict(obj.attrs))
                return
            data = obj[-1:] if name in SNAPSHOT_DATASETS else obj[()]
            if name in SAMPLE_DATASETS[len(SERIES):] and not state:
                data = data.astype(np.float32)
            kw = {"compression": "gzip", "shuffle": True} if np.size(data) > 256 else {}
            out.create_dataset(name, data=data, **kw).attrs.update(dict(obj.attrs))

        rf.h5.visititems(copy)


# ----------------------------------------------------------------------------- writer
def _rows_per_chunk(row_shape, itemsize=8, cap=64, max_bytes=1 << 20):
    row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * itemsize)
    return max(1, min(cap, max_bytes // row_bytes))


def _extendable(group, name, row_shape, rows=None, **kw):
    rows = rows or _rows_per_chunk(row_shape)
    maxshape = (None, *(d if d else None for d in row_shape))  # HDF5 rejects 0-size chunks
    return group.create_dataset(name, shape=(0, *row_shape), maxshape=maxshape,
                                chunks=(rows, *(max(1, d) for d in row_shape)), dtype="f8",
                                **kw)


def _go_live(f: h5py.File) -> None:
    """The file written from here on by this process: its writer noted, flushed, SWMR on (readers
    see each appended row)."""
    f.attrs["writer"] = _writer_id()
    f.flush()
    f.swmr_mode = True


def _writer_id() -> str:
    """host:pid of this process, stored in the file by its writer (root attr `writer`)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _resumable(path) -> tuple[h5check.Layout, dict, dict, list]:
    """(layout, arrays, scalars, meta) of the latest checkpoint of a file to resume, checked
    read-only before anything is written (call it holding the write lock): not finished, a valid
    checkpoint, and the rows it needs all present (a killed writer may leave the newest rows,
    past the checkpoint, beyond the file's end; nothing else)."""
    with RunFile(path, attempts=1) as rf:  # the lock is ours: no other writer
        if "compact" in rf.attrs:
            raise RunFileError(f"{path} is a compact copy of a run file ({_text(rf.attrs['compact'])}): resume the "
                               "run file it was copied from")
        if rf.status == STATUS_FINISHED:
            raise RunFileError(f"{path} is finished: nothing to resume")
        arrays, scalars, meta = rf.checkpoint()
        needs = {**dict.fromkeys(SAMPLE_DATASETS, meta[2]), **dict.fromkeys(SNAPSHOT_DATASETS, meta[3])}
        for name in needs:
            if rf[name].shape[0] < needs[name]:
                raise DamagedFile(f"{path}: /{name} has {rf[name].shape[0]} rows, its checkpoint needs {needs[name]}: "
                                  "run it again (--force)")
        lost = {n: row for n, row in rf.lost.items() if row < needs.get(n, 1) and not n.startswith(
            f"checkpoint/{'b' if meta[4] == 'a' else 'a'}/")}  # the older slot is rewritten anyway
        if lost:
            raise rf.cut_short(lost, "its checkpoint needs them: run it again (--force)")
        return rf.layout, arrays, scalars, meta


class Recorder:
    """Append-only SWMR writer of one run file; holds the file's write lock until `close`."""

    def __init__(self, f: h5py.File, n_samples: int, n_snapshots: int, lock: WriteLock):
        self._f = f
        self._lock = lock
        self._path = f.filename
        self._n_samples = n_samples
        self._n_snapshots = n_snapshots
        self._scalar_names = [_text(n) for n in f["checkpoint"].attrs["scalar_names"]]
        self._template = {k: (ds.shape, ds.dtype) for k, ds in f["checkpoint/a"].items()
                          if not k.startswith("_")}
        self._latest, self._seq = None, 0  # (slot, seq) of the valid slot with the highest seq
        for s in _SLOTS:
            valid, seq = (int(v) for v in f[f"checkpoint/{s}/_meta"][:2])
            if valid and (self._latest is None or seq > self._seq):
                self._latest, self._seq = s, seq

    # ---- construction
    @classmethod
    def create(cls, path, *, attrs: dict, radii: np.ndarray, n_nodes: int, n_segments: int,
               checkpoint_template: dict, checkpoint_scalars: list, lock: WriteLock | None = None) -> "Recorder":
        """Create (overwrite) ``path`` with the full layout and switch SWMR on. lock: the file's
        write lock (`claim_output`), else taken here (FileBusy while another process writes it)."""
        missing = [k for k in REQUIRED_ATTRS if k not in attrs]
        if missing:
            raise RunFileError(f"missing root attrs: {', '.join(missing)}")
        bad = [k for k in checkpoint_template if k.startswith("_") or "/" in k]
        if bad:
            raise RunFileError(f"invalid checkpoint array names: {bad}")
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        n_grains = radii.shape[0]
        lock = lock or WriteLock(path, create=True)
        try:
            f = h5py.File(path, "w", libver="latest", locking=False)  # the write lock says who writes
        except BaseException:
            lock.release()
            raise
        try:
            from . import __version__
            f.attrs["version"] = __version__
            for k, v in attrs.items():
                f.attrs[k] = v
            f.attrs["n_grains"] = n_grains
            f.attrs["n_nodes"] = int(n_nodes)

            s = f.create_group("series")
            for name in SERIES:
                _extendable(s, name, (), rows=64)
            fib = f.create_group("fiber")
            _extendable(fib, "nodes", (int(n_nodes), 2))
            _extendable(fib, "segment_force", (int(n_segments), 2))
            bed = f.create_group("bed")
            bed.create_dataset("radii", data=radii)
            _extendable(bed, "positions", (n_grains, 2), rows=1, compression="gzip",
                        compression_opts=4, shuffle=True)
            _extendable(bed, "snapshot_time", (), rows=64)
            f.create_group("summary")

            cp = f.create_group("checkpoint")
            cp.attrs["scalar_names"] = np.array([str(n) for n in checkpoint_scalars], dtype="S")
            for slot in _SLOTS:
                g = cp.create_group(slot)
                for name, (shape, dtype) in checkpoint_template.items():
                    g.create_dataset(name, shape=tuple(shape), dtype=np.dtype(dtype))
                g.create_dataset("_meta", data=np.zeros(4, dtype=np.int64))
                g.create_dataset("_scalars", data=np.zeros(len(checkpoint_scalars)))

            f.create_dataset("status", data=np.int64(STATUS_RUNNING))
            f.create_dataset("status_message", data=np.bytes_(b""), dtype=f"S{_MSG_LEN}")
            _go_live(f)
        except BaseException:
            f.close()
            lock.release()
            raise
        return cls(f, 0, 0, lock)

    @classmethod
    def resume(cls, path, device: str = "") -> tuple["Recorder", dict, dict]:
        """Reopen for appending at the latest valid checkpoint.

        Takes the write lock (FileBusy while another process writes the file), checks the file
        read-only (`RunFileError` for a finished run or one without checkpoint, DamagedFile when
        the rows the checkpoint needs are damaged), then makes a killed writer's file writable
        again (h5check.open_write), truncates series/fiber rows to the checkpoint's n_samples
        and bed snapshots to its n_snapshots, sets status back to running, adds a line (UTC time,
        sample, device) to the root attribute `resume_log`, switches SWMR on, and returns
        ``(recorder, arrays, scalars)``.
        """
        lock = WriteLock(path)
        try:
            layout, arrays, scalars, meta = _resumable(path)
            f = h5check.open_write(path, layout)
        except BaseException:
            lock.release()
            raise
        try:
            n_samples, n_snapshots = meta[2], meta[3]
            rec = cls(f, n_samples, n_snapshots, lock)
            for names, n in ((SAMPLE_DATASETS, n_samples), (SNAPSHOT_DATASETS, n_snapshots)):
                for name in names:
                    f[name].resize(n, axis=0)
            f["status"][()] = STATUS_RUNNING
            f["status_message"][()] = b""
            when = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
            f.attrs["resume_log"] = (_text(f.attrs.get("resume_log", ""))
                                     + f"{when} resumed at sample {n_samples} on {device or '?'}\n")
            _go_live(f)
        except BaseException:
            f.close()
            lock.release()
            raise
        return rec, arrays, scalars

    # ---- state
    @property
    def n_samples(self) -> int:
        return self._n_samples

    @property
    def n_snapshots(self) -> int:
        return self._n_snapshots

    @property
    def path(self) -> str:
        return self._path

    def _file(self) -> h5py.File:
        if self._f is None:
            raise RunFileError("recorder is closed")
        return self._f

    # ---- appending
    def append_sample(self, time: float, displacement: float, drag: float, lift: float,
                      nodes: np.ndarray, segment_force: np.ndarray) -> None:
        """Append one output-interval row to /series and /fiber, then flush."""
        f = self._file()
        i = self._n_samples
        nodes_ds, seg_ds = f["fiber/nodes"], f["fiber/segment_force"]
        nodes = np.asarray(nodes, dtype=np.float64)
        segment_force = np.asarray(segment_force, dtype=np.float64)
        if nodes.shape != nodes_ds.shape[1:] or segment_force.shape != seg_ds.shape[1:]:
            raise RunFileError(f"nodes {nodes.shape} / segment_force {segment_force.shape} "
                                f"do not match {nodes_ds.shape[1:]} / {seg_ds.shape[1:]}")
        for name, v in zip(SERIES, (time, displacement, drag, lift)):
            ds = f[f"series/{name}"]
            ds.resize(i + 1, axis=0)
            ds[i] = v
        for ds, v in ((nodes_ds, nodes), (seg_ds, segment_force)):
            ds.resize(i + 1, axis=0)
            ds[i] = v
        self._n_samples = i + 1
        f.flush()

    def append_snapshot(self, time: float, positions: np.ndarray) -> None:
        """Append one bed snapshot (n_grains, 2) and its time, then flush."""
        f = self._file()
        i = self._n_snapshots
        pos_ds, t_ds = f["bed/positions"], f["bed/snapshot_time"]
        positions = np.asarray(positions, dtype=np.float64)
        if positions.shape != pos_ds.shape[1:]:
            raise RunFileError(f"positions {positions.shape} != {pos_ds.shape[1:]}")
        pos_ds.resize(i + 1, axis=0)
        pos_ds[i] = positions
        t_ds.resize(i + 1, axis=0)
        t_ds[i] = time
        self._n_snapshots = i + 1
        f.flush()

    # ---- checkpoint
    def write_checkpoint(self, arrays: dict, scalars: dict) -> None:
        """Write into the slot that is not the latest valid one (invalidate, write, validate)."""
        f = self._file()
        if set(arrays) != set(self._template):
            raise RunFileError(f"checkpoint arrays {sorted(arrays)} != template "
                                f"{sorted(self._template)}")
        if set(scalars) != set(self._scalar_names):
            raise RunFileError(f"checkpoint scalars {sorted(scalars)} != "
                                f"{sorted(self._scalar_names)}")
        checked = {}
        for k, v in arrays.items():
            shape, dtype = self._template[k]
            v = np.asarray(v)
            if v.shape != shape or v.dtype != dtype:
                raise RunFileError(f"checkpoint array {k!r}: got {v.shape} {v.dtype}, "
                                    f"template {shape} {dtype}")
            checked[k] = v
        slot = "b" if self._latest == "a" else "a"
        g = f[f"checkpoint/{slot}"]
        g["_meta"][0] = 0
        f.flush()
        for k, v in checked.items():
            if v.size:
                g[k][...] = v
        g["_scalars"][...] = np.array([float(scalars[n]) for n in self._scalar_names])
        f.flush()
        g["_meta"][...] = np.array([1, self._seq + 1, self._n_samples, self._n_snapshots],
                                   dtype=np.int64)
        f.flush()
        self._latest, self._seq = slot, self._seq + 1

    # ---- status / lifetime
    def _set_status(self, status: int, message: str) -> None:
        f = self._file()
        f["status_message"][()] = message.encode("utf-8")[:_MSG_LEN]
        f["status"][()] = status
        f.flush()

    def mark_finished(self) -> None:
        """Set /status = finished."""
        self._set_status(STATUS_FINISHED, "")

    def mark_failed(self, message: str) -> None:
        """Set /status = failed with a message (truncated to 512 bytes)."""
        self._set_status(STATUS_FAILED, str(message))

    def mark_interrupted(self, message: str) -> None:
        """Set /status = interrupted (a signal stopped the run) with a message."""
        self._set_status(STATUS_INTERRUPTED, str(message))

    def close(self) -> None:
        """Flush and close, then give the write lock up; idempotent."""
        if self._f is not None:
            try:
                self._f.close()
            finally:
                self._f = None
                self._lock.release()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc is not None and self._f is not None:
            try:
                if int(self._f["status"][()]) == STATUS_RUNNING:
                    mark = self.mark_interrupted if issubclass(exc_type, KeyboardInterrupt) else self.mark_failed
                    mark(f"{exc_type.__name__}: {exc}")
            except Exception:
                pass
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
