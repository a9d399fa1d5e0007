"""Incremental, crash-safe HDF5 recorder for one run (layout: SPEC §4).

The writer uses HDF5 SWMR: every object is created up front, then ``swmr_mode`` is switched
on, so readers (``open_for_reading``) can follow a file that is still being written and the
file stays readable if the writer is killed. A checkpoint for exact resume lives in two
alternating fixed-shape slots ``/checkpoint/{a,b}``; a kill while writing one slot leaves
the other intact.
"""
from __future__ import annotations

import os
import re
import socket
import sys
from datetime import datetime, timezone

import h5py
import numpy as np

__all__ = ["RecorderError", "Recorder", "read_checkpoint", "read_status",
           "open_for_reading", "write_summary",
           "STATUS_RUNNING", "STATUS_FINISHED", "STATUS_FAILED"]

STATUS_RUNNING, STATUS_FINISHED, STATUS_FAILED = 0, 1, 2
_MSG_LEN = 512
_SERIES = ("time", "displacement", "drag", "lift")
_SLOTS = ("a", "b")
_REQUIRED_ATTRS = ("config", "device", "dt", "phi", "rho", "chi")


class RecorderError(RuntimeError):
    """Raised for a malformed file, a missing checkpoint, or misuse of the recorder."""


class FileBusy(RecorderError):
    """Raised when a file is to be opened for writing while its writer is still alive."""


# --------------------------------------------------------------------------- helpers
def _rows_per_chunk(row_shape, itemsize=8, cap=64, max_bytes=1 << 20):
    row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * itemsize)
    return max(1, min(cap, max_bytes // row_bytes))


def _extendable(group, name, row_shape, rows=None, **kw):
    rows = rows or _rows_per_chunk(row_shape)
    maxshape = (None, *(d if d else None for d in row_shape))  # HDF5 rejects 0-size chunks
    return group.create_dataset(name, shape=(0, *row_shape), maxshape=maxshape,
                                chunks=(rows, *(max(1, d) for d in row_shape)), dtype="f8",
                                **kw)


def _rot(x, k):
    return ((x << k) | (x >> (32 - k))) & 0xFFFFFFFF


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``, the checksum HDF5 puts on its superblock."""
    m = 0xFFFFFFFF
    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & m
    i = 0

    def word(j):
        return int.from_bytes(data[j:j + 4].ljust(4, b"\0"), "little")

    while n - i > 12:
        a, b, c = (a + word(i)) & m, (b + word(i + 4)) & m, (c + word(i + 8)) & m
        a = (a - c) & m; a ^= _rot(c, 4); c = (c + b) & m
        b = (b - a) & m; b ^= _rot(a, 6); a = (a + c) & m
        c = (c - b) & m; c ^= _rot(b, 8); b = (b + a) & m
        a = (a - c) & m; a ^= _rot(c, 16); c = (c + b) & m
        b = (b - a) & m; b ^= _rot(a, 19); a = (a + c) & m
        c = (c - b) & m; c ^= _rot(b, 4); b = (b + a) & m
        i += 12
    if n - i == 0:
        return c
    tail = data[i:].ljust(12, b"\0")
    a = (a + int.from_bytes(tail[0:4], "little")) & m
    b = (b + int.from_bytes(tail[4:8], "little")) & m
    c = (c + int.from_bytes(tail[8:12], "little")) & m
    c ^= b; c = (c - _rot(b, 14)) & m
    a ^= c; a = (a - _rot(c, 11)) & m
    b ^= a; b = (b - _rot(a, 25)) & m
    c ^= b; c = (c - _rot(b, 16)) & m
    a ^= c; a = (a - _rot(c, 4)) & m
    b ^= a; b = (b - _rot(a, 14)) & m
    c ^= b; c = (c - _rot(b, 24)) & m
    return c


def _edit_superblock(path, edit) -> bool:
    """Rewrite the file's (version >= 2) superblock through ``edit(sb, size_of_offsets)``, which
    changes the bytearray in place and returns whether it did; a change is written only over an
    intact checksum, which is recomputed. Returns what ``edit`` returned (False for a version 0/1
    superblock)."""
    with open(path, "r+b") as fh:
        for base in (0, 512, 1024, 2048, 4096, 8192):
            fh.seek(base)
            head = fh.read(12)
            if head[:8] == b"\x89HDF\r\n\x1a\n":
                break
        else:
            raise RecorderError(f"{path}: no HDF5 superblock found")
        version, size_off = head[8], head[9]
        if version < 2:
            return False
        n = 12 + 4 * size_off
        fh.seek(base)
        sb = bytearray(fh.read(n + 4))
        intact = _lookup3(bytes(sb[:n])) == int.from_bytes(sb[n:n + 4], "little")
        if not edit(sb, size_off):
            return False
        if not intact:
            raise RecorderError(f"{path}: superblock checksum mismatch, not touching it")
        sb[n:n + 4] = _lookup3(bytes(sb[:n])).to_bytes(4, "little")
        fh.seek(base)
        fh.write(sb)
    return True


def _clear_status_flags(path) -> bool:
    """Clear the superblock "open for (SWMR) write" flags a killed writer leaves behind.

    Equivalent to ``h5clear -s``. Only call this when no writer is alive. Returns True if
    flags were cleared.
    """

    def clear(sb, _):
        cleared, sb[11] = sb[11] != 0, 0
        return cleared

    return _edit_superblock(path, clear)


def _writer_id() -> str:
    """host:pid of this process, stored in the file by its writer (root attr `writer`)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _live_writer(path) -> int | None:
    """PID of the process on this host that the file names as its writer, if it is alive."""
    with open_for_reading(path) as f:
        host, _, pid = str(f.attrs.get("writer", "")).rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return None  # another machine's (or an older file's) writer: cannot tell, taken as dead
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    return int(pid)


def _extend_truncated(path, message: str) -> bool:
    """A writer killed while its file grew can leave the file shorter than the end of file that
    its superblock records (HDF5's "truncated file", which only SWMR readers tolerate): the last
    bytes it had not written yet. Extend the file with zeros to that length (at most 64 MiB more),
    so that it opens for writing again; whatever those bytes held (the newest rows) reads as 0.
    Returns False if the message is not such a case. Only call this when no writer is alive."""
    m = re.search(r"truncated file: eof = (\d+), sblock->base_addr = 0, stored_eof = (\d+)", message)
    if not m:
        return False
    eof, stored = int(m[1]), int(m[2])
    if not eof == os.path.getsize(path) < stored <= eof + 64 * 2**20:
        return False
    os.truncate(path, stored)
    print(f"warning: {path} was cut short by its killed writer; extended by {stored - eof} bytes of zeros "
          "to open it", file=sys.stderr)
    return True


def _open_rw(path) -> h5py.File:
    """Open r+ (libver latest); repairs what a dead SWMR writer left (its status flags, a file
    cut short), and raises FileBusy if the writer is alive (clearing its flags would let two
    writers corrupt the file)."""
    for _ in range(2):  # a dead writer may have left both
        try:
            return h5py.File(path, "r+", libver="latest")
        except OSError as exc:
            error = exc
        message = str(error)
        if "already open for write" not in message and "truncated file" not in message:
            raise error
        pid = _live_writer(path)
        if pid is not None:
            raise FileBusy(f"{path} is being written by process {pid} on this machine (a run still going?); "
                           "read it with `warpfiber analyze --no-write` or `warpfiber view`, or stop that process")
        if "truncated file" not in message:
            _clear_status_flags(path)
        elif not _extend_truncated(path, message):
            raise error
    return h5py.File(path, "r+", libver="latest")


def _refreshed(ds):
    """``ds`` after ``refresh()`` where the file is open SWMR (no-op otherwise)."""
    try:
        ds.refresh()
    except Exception:
        pass
    return ds


def _slot_meta(f, slot):
    return [int(v) for v in _refreshed(f[f"checkpoint/{slot}/_meta"])[...]]


def _latest_slot(f):
    """(slot, seq) of the valid slot with the highest seq, or (None, 0)."""
    best, best_seq = None, 0
    for s in _SLOTS:
        valid, seq = _slot_meta(f, s)[:2]
        if valid and (best is None or seq > best_seq):
            best, best_seq = s, seq
    return best, best_seq


def _read_slot(f, slot):
    g = f[f"checkpoint/{slot}"]
    names = [n.decode() if isinstance(n, bytes) else str(n)
             for n in f["checkpoint"].attrs["scalar_names"]]
    arrays = {k: _refreshed(g[k])[...] for k in g if not k.startswith("_")}
    scalars = dict(zip(names, (float(v) for v in _refreshed(g["_scalars"])[...])))
    return arrays, scalars


def _read_latest(f):
    """(arrays, scalars, meta) of the latest valid slot; re-checks meta to avoid torn reads."""
    if "checkpoint" not in f:
        raise RecorderError(f"{f.filename}: no /checkpoint group")
    for _ in range(5):
        metas = {s: _slot_meta(f, s) for s in _SLOTS}
        valid = sorted(((m[1], s) for s, m in metas.items() if m[0]), reverse=True)
        for seq, s in valid:
            arrays, scalars = _read_slot(f, s)
            meta = _slot_meta(f, s)
            if meta[0] and meta[1] == seq:
                return arrays, scalars, meta
    raise RecorderError(f"{f.filename}: no valid checkpoint (the run never wrote one)")


# --------------------------------------------------------------------------- public API
def open_for_reading(path) -> h5py.File:
    """Open read-only; SWMR-aware, works for finished files and files still being written.

    Call ``ds.refresh()`` on a dataset to see rows appended since the open. Lengths of
    different datasets may momentarily differ by a row while the writer appends; use the
    minimum.
    """
    try:
        return h5py.File(path, "r", libver="latest", swmr=True)
    except OSError:
        return h5py.File(path, "r")


def read_checkpoint(path) -> tuple[dict, dict]:
    """(arrays, scalars) of the latest valid checkpoint slot; RecorderError if none."""
    with open_for_reading(path) as f:
        arrays, scalars, _ = _read_latest(f)
    return arrays, scalars


def read_status(path) -> tuple[int, str]:
    """(status, message): 0 running (or writer died), 1 finished, 2 failed."""
    with open_for_reading(path) as f:
        status = int(_refreshed(f["status"])[()])
        return status, bytes(_refreshed(f["status_message"])[()]).decode("utf-8", "replace")


def write_summary(path, summary: dict) -> None:
    """Set ``/summary`` attrs (floats; strings kept as is) on a file no writer has open."""
    with _open_rw(path) as f:
        g = f.require_group("summary")
        for k, v in summary.items():
            g.attrs[k] = v if isinstance(v, str) else float(v)


class Recorder:
    """Append-only SWMR writer for one run's HDF5 file."""

    def __init__(self, f: h5py.File, n_samples: int, n_snapshots: int):
        self._f = f
        self._path = f.filename
        self._n_samples = n_samples
        self._n_snapshots = n_snapshots
        self._scalar_names = [n.decode() if isinstance(n, bytes) else str(n)
                              for n in f["checkpoint"].attrs["scalar_names"]]
        self._template = {k: (ds.shape, ds.dtype) for k, ds in f["checkpoint/a"].items()
                          if not k.startswith("_")}
        self._latest, self._seq = _latest_slot(f)

    # ---- construction
    @classmethod
    def create(cls, path, *, attrs: dict, radii: np.ndarray, n_nodes: int, n_segments: int,
               checkpoint_template: dict, checkpoint_scalars: list) -> "Recorder":
        """Create (overwrite) ``path`` with the full SPEC §4 layout and switch SWMR on."""
        missing = [k for k in _REQUIRED_ATTRS if k not in attrs]
        if missing:
            raise RecorderError(f"missing root attrs: {', '.join(missing)}")
        bad = [k for k in checkpoint_template if k.startswith("_") or "/" in k]
        if bad:
            raise RecorderError(f"invalid checkpoint array names: {bad}")
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        n_grains = radii.shape[0]
        f = h5py.File(path, "w", libver="latest")
        try:
            from . import __version__
            f.attrs["version"] = __version__
            for k, v in attrs.items():
                f.attrs[k] = v
            f.attrs["n_grains"] = n_grains
            f.attrs["n_nodes"] = int(n_nodes)

            s = f.create_group("series")
            for name in _SERIES:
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
            f.attrs["writer"] = _writer_id()
            f.flush()
            f.swmr_mode = True
        except BaseException:
            f.close()
            raise
        return cls(f, 0, 0)

    @classmethod
    def resume(cls, path, device: str = "") -> tuple["Recorder", dict, dict]:
        """Reopen for appending at the latest valid checkpoint.

        Truncates series/fiber rows to the checkpoint's n_samples and bed snapshots to its
        n_snapshots, sets status back to running, adds a line (UTC time, sample, device) to the
        root attribute `resume_log`, switches SWMR on, and returns ``(recorder, arrays, scalars)``.
        The previous writer must be dead.
        """
        f = _open_rw(path)
        try:
            arrays, scalars, meta = _read_latest(f)
            n_samples, n_snapshots = meta[2], meta[3]
            rows = [f[f"series/{n}"] for n in _SERIES] + [f["fiber/nodes"], f["fiber/segment_force"]]
            snaps = [f["bed/positions"], f["bed/snapshot_time"]]
            for group, n in ((rows, n_samples), (snaps, n_snapshots)):
                for ds in group:
                    if ds.shape[0] < n:
                        raise RecorderError(f"{path}: {ds.name} has {ds.shape[0]} rows, "
                                            f"checkpoint needs {n}")
                    ds.resize(n, axis=0)
            f["status"][()] = STATUS_RUNNING
            f["status_message"][()] = b""
            when = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
            f.attrs["resume_log"] = (f.attrs.get("resume_log", "")
                                     + f"{when} resumed at sample {n_samples} on {device or '?'}\n")
            f.attrs["writer"] = _writer_id()
            f.flush()
            f.swmr_mode = True
        except BaseException:
            f.close()
            raise
        return cls(f, n_samples, n_snapshots), arrays, scalars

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
            raise RecorderError("recorder is closed")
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
            raise RecorderError(f"nodes {nodes.shape} / segment_force {segment_force.shape} "
                                f"do not match {nodes_ds.shape[1:]} / {seg_ds.shape[1:]}")
        for name, v in zip(_SERIES, (time, displacement, drag, lift)):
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
            raise RecorderError(f"positions {positions.shape} != {pos_ds.shape[1:]}")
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
            raise RecorderError(f"checkpoint arrays {sorted(arrays)} != template "
                                f"{sorted(self._template)}")
        if set(scalars) != set(self._scalar_names):
            raise RecorderError(f"checkpoint scalars {sorted(scalars)} != "
                                f"{sorted(self._scalar_names)}")
        checked = {}
        for k, v in arrays.items():
            shape, dtype = self._template[k]
            v = np.asarray(v)
            if v.shape != shape or v.dtype != dtype:
                raise RecorderError(f"checkpoint array {k!r}: got {v.shape} {v.dtype}, "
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
        """Set /status = 1 (finished)."""
        self._set_status(STATUS_FINISHED, "")

    def mark_failed(self, message: str) -> None:
        """Set /status = 2 (failed) with a message (truncated to 512 bytes)."""
        self._set_status(STATUS_FAILED, str(message))

    def close(self) -> None:
        """Flush and close; idempotent."""
        if self._f is not None:
            try:
                self._f.close()
            finally:
                self._f = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc is not None and self._f is not None:
            try:
                if int(self._f["status"][()]) == STATUS_RUNNING:
                    self.mark_failed(f"{exc_type.__name__}: {exc}")
            except Exception:
                pass
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
