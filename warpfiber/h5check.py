"""Damaged run files: check a file before HDF5 reads it, open it read-only so that no read can
hang, and make a killed writer's file writable again (used by `warpfiber.runfile` only).

Why a reader could hang: a reader of a file opened for SWMR writing retries a metadata read whose
checksum fails (a torn read while the writer rewrites that piece), by default 100 times with a
sleep that doubles each time. On a damaged file that is hours inside one C call, where Python
runs no signal handler (Ctrl-C, SIGTERM wait for it). Here the retries are bounded: a reader
makes `attempts` reads of a piece of metadata (the caller passes 1 when no writer holds the file,
so there is nothing to retry for, and `LIVE_ATTEMPTS` while one does).

HDF5's own calls do the work: ``H5Pset_metadata_read_attempts`` bounds the retries, and the file
access property ``clear_status_flags`` (what ``h5clear -s`` sets) clears the "open for writing"
flags that a killed SWMR writer leaves in the superblock. h5py wraps neither, so both are called
through ctypes on the HDF5 library that h5py loaded. The one thing read by hand is the
superblock's end-of-file address (HDF5 file format, "Superblock"), read-only: HDF5 reports it only
inside the message of a refused open, and it tells a file cut short (an incomplete copy, or a
writer killed while its file grew) from a whole one.
"""
from __future__ import annotations

import ctypes
import glob
import os
from dataclasses import dataclass

import h5py

__all__ = ["DamagedFile", "Layout", "inspect", "open_read", "beyond_end", "open_write", "cut_short", "damaged",
           "LIVE_ATTEMPTS"]

SIGNATURE = b"\x89HDF\r\n\x1a\n"
LIVE_ATTEMPTS = 30  # the retries' sleeps double from 1 ns: 30 reads give up after about 1 s
_SIGNATURE_AT = (0, 512, 1024, 2048, 4096, 8192)  # where HDF5 looks (after a user block)
# byte offset of the base address in the superblock, by superblock version (the end-of-file
# address follows the base address and one more address)
_BASE_AT = {0: 24, 1: 28, 2: 12, 3: 12}


class DamagedFile(RuntimeError):
    """A file that is not a readable run file; str() is one line: what is wrong, what to do."""


@dataclass(frozen=True)
class Layout:
    """What the superblock says about a file, before HDF5 opens it."""

    size: int        # bytes on disk
    stored_eof: int  # end of file the superblock records, bytes
    version: int     # superblock version (2 and 3 are written with libver="latest", SWMR-capable)

    @property
    def short(self) -> bool:
        """Whether the file ends before the end its superblock records."""
        return self.size < self.stored_eof


def inspect(path) -> Layout:
    """The file's size and superblock; DamagedFile for a missing, empty or non-HDF5 file."""
    path = str(path)
    if os.path.isdir(path):
        raise DamagedFile(f"{path} is a directory, not a run file")
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size == 0:
                raise DamagedFile(f"{path} is empty (0 bytes): its run stopped before it wrote anything; run it again")
            for at in _SIGNATURE_AT:
                fh.seek(at)
                head = fh.read(64)
                if head[:8] == SIGNATURE:
                    break
            else:
                raise DamagedFile(f"{path} is not an HDF5 file (no HDF5 signature): give a file written by "
                                  "`warpfiber run`")
    except FileNotFoundError:
        raise DamagedFile(f"{path}: no such file") from None
    except OSError as e:
        raise DamagedFile(f"{path}: cannot read it ({e.strerror or e})") from None
    version = head[8]
    if version not in _BASE_AT:
        raise DamagedFile(f"{path}: unknown HDF5 superblock version {version}: a damaged file, or one from a "
                          "newer HDF5")
    width = head[13] if version < 2 else head[9]  # size of offsets, bytes
    base_at = _BASE_AT[version]
    if width not in (2, 4, 8) or len(head) < base_at + 3 * width:
        raise DamagedFile(f"{path}: damaged HDF5 superblock; copy the file again, or run it again")
    word = lambda k: int.from_bytes(head[base_at + k * width:base_at + (k + 1) * width], "little")  # noqa: E731
    return Layout(size=size, stored_eof=word(0) + word(2), version=version)


def _library() -> ctypes.CDLL:
    """The HDF5 shared library h5py runs on (loaded by h5py, found in this process's maps)."""
    if not hasattr(_library, "lib"):
        paths = []
        try:
            with open("/proc/self/maps") as maps:
                paths = [line.split()[-1] for line in maps if "libhdf5" in line and "_hl" not in line]
        except OSError:
            pass
        here = os.path.dirname(h5py.__file__)
        paths += glob.glob(os.path.join(here, os.pardir, "h5py.libs", "libhdf5-*"))
        paths += glob.glob(os.path.join(here, ".dylibs", "libhdf5.*"))
        if not paths:
            raise DamagedFile("cannot locate the HDF5 library that h5py uses (needed to read run files safely)")
        lib = ctypes.CDLL(paths[0])
        lib.H5Pset_metadata_read_attempts.argtypes = [ctypes.c_int64, ctypes.c_uint]
        lib.H5Pset.argtypes = [ctypes.c_int64, ctypes.c_char_p, ctypes.c_void_p]
        _library.lib = lib
    return _library.lib


def _fapl(attempts: int, clear_flags: bool = False, locking: bool = False) -> h5py.h5p.PropFAID:
    """File access properties of a run file: libver latest, no HDF5 file locks (the run file's
    own write lock says who writes), `attempts` metadata reads, and h5clear's flag clearing if
    asked."""
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_LATEST, h5py.h5f.LIBVER_LATEST)
    fapl.set_file_locking(locking, True)
    if _library().H5Pset_metadata_read_attempts(fapl.id, attempts) < 0:
        raise DamagedFile("HDF5 refused to bound its metadata read attempts")
    if clear_flags and _library().H5Pset(fapl.id, b"clear_status_flags", ctypes.byref(ctypes.c_bool(True))) < 0:
        raise DamagedFile("HDF5 refused to clear a file's status flags")
    return fapl


def cut_short(path, layout: Layout, what: str = "its data cannot all be read",
              advice: str = "copy it again, or run it again") -> DamagedFile:
    """The one-line DamagedFile for a file that ends before the end its superblock records."""
    return DamagedFile(f"{path} is cut short ({layout.size} of {layout.stored_eof} bytes: an incomplete copy, or its "
                       f"run was killed while the file grew): {what}; {advice}")


def damaged(path, error: BaseException, short: Layout | None = None) -> DamagedFile:
    """The one-line DamagedFile for an error HDF5 (h5py) raised while reading `path`; short: the
    layout of a file cut short (no writer left to finish it), named as the cause."""
    text = str(error).splitlines()[0] if str(error) else type(error).__name__
    if short is not None and short.short:
        return cut_short(path, short, f"it cannot be read (HDF5: {text})")
    return DamagedFile(f"{path} is damaged (HDF5: {text}); copy it again from where it came from, or run it again")


def open_read(path, layout: Layout, attempts: int) -> h5py.File:
    """Open read-only, also while a SWMR writer appends; each metadata read is tried `attempts`
    times (1: no writer, a failed read is damage). HDF5's own file locks are not taken (the
    run file's write lock says who writes). A file without a SWMR-capable superblock (version
    < 2) is opened plainly (HDF5 retries only under SWMR)."""
    for locking in (False, True):  # HDF5 wants one locking setting for all opens of a file in a process:
        try:                        # with locks where this process opened it with them (plain h5py)
            if layout.version < 2:
                return h5py.File(path, "r", locking=locking)
            flags = h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ
            return h5py.File(h5py.h5f.open(os.fsencode(path), flags, fapl=_fapl(attempts, locking=locking)))
        except (OSError, RuntimeError, ValueError, KeyError) as e:
            if locking or "locking flag values don't match" not in str(e):
                raise damaged(path, e, layout if attempts == 1 else None) from None


def beyond_end(f: h5py.File, size: int) -> dict[str, int]:
    """{dataset name: first row} of the datasets whose stored data reach past byte `size` (what a
    file cut short has lost: HDF5 reads those bytes back as zeros); row 0 for a contiguous one."""
    lost: dict[str, int] = {}

    def visit(name, obj):
        if not isinstance(obj, h5py.Dataset):
            return
        dsid = obj.id
        if obj.chunks is None:
            offset = dsid.get_offset()
            if offset is not None and offset + dsid.get_storage_size() > size:
                lost[name] = 0
            return
        rows = [info.chunk_offset[0] for info in map(dsid.get_chunk_info, range(dsid.get_num_chunks()))
                if info.byte_offset + info.size > size]
        if rows:
            lost[name] = min(rows)

    f.visititems(visit)
    return lost


def open_write(path, layout: Layout) -> h5py.File:
    """Open for writing a file whose writer is dead: a file that ends before the end its superblock
    records (a killed writer's unused, never-written space) is extended with zeros to that end, and
    the writer's status flags are cleared (h5clear -s). Only call this with the file's write lock
    held and its needed data checked (`beyond_end`)."""
    if layout.short:
        os.truncate(path, layout.stored_eof)
    try:
        fid = h5py.h5f.open(os.fsencode(path), h5py.h5f.ACC_RDWR, fapl=_fapl(1, clear_flags=True))
        return h5py.File(fid)
    except (OSError, RuntimeError, ValueError) as e:
        raise damaged(path, e) from None
