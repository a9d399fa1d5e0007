"""`warpfiber export`: a run file as time series that ParaView (>= 5.12) opens directly.

The output is a directory of three VTKHDF files (Kitware's HDF5 layout for VTK data, PolyData
with a ``Steps`` group; docs/export.md), each a time series whose time is the fiber's displacement
in d (the x of its driven node from where the drag started):

- ``grains.vtkhdf``: one vertex per grain at each bed snapshot (``/bed/positions``), with point
  data ``radius`` (d). The step of the run's latest checkpoint also has ``velocity`` (d/sqrt(d/g))
  and ``contact_force`` (|sum of the contact forces on the grain|, m g, gravity excluded): the run
  file stores them at no other instant, so they are NaN at every other step.
- ``fiber.vtkhdf``: the fiber's nodes as a polyline at each sample (``/fiber/nodes``), point data
  ``radius`` (d_f / 2), cell data per segment ``drag`` and ``lift`` (m g, the force from grains
  against the drag and upwards, averaged over the sample's interval).
- ``walls.vtkhdf``: the floor (y = 0) and, under a top pressure, the top wall resting on the
  highest grain, at each bed snapshot, as lines across the box.

Points are 3-D with z = 0 (the bed is pseudo-2D).

    from warpfiber.export import export_run
    paths = export_run("run.h5", "run-paraview")
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np

from .h5check import DamagedFile
from .runfile import RunFileError, open_run

__all__ = ["export_run", "default_target", "FILES"]

FILES = ("grains.vtkhdf", "fiber.vtkhdf", "walls.vtkhdf")
_TOPOLOGIES = ("Vertices", "Lines", "Polygons", "Strips")  # the order of VTKHDF PolyData's cells


def default_target(run_file) -> Path:
    """Where `export` writes without --to: ``RUN-paraview/`` beside ``RUN.h5``."""
    run_file = Path(run_file)
    return run_file.with_name(run_file.stem + "-paraview")


def _rows(f, *names) -> int:
    """Rows common to the datasets (a run still being written may be a row ahead in one)."""
    return min(len(f[n]) for n in names)


def _displacement(times: np.ndarray, sample_time: np.ndarray, sample_disp: np.ndarray, velocity: float):
    """Displacement at each snapshot time: the sample's own value where a sample was taken at that
    instant (every snapshot but the first, at t = 0), so that grain and fiber steps share one time."""
    at = dict(zip(sample_time.tolist(), sample_disp.tolist()))
    return np.array([at.get(t, t * velocity) for t in times.tolist()])


def _xyz(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.zeros(len(xy))])


def _checkpoint_state(path) -> dict | None:
    """Grain positions, velocities and contact forces at the latest checkpoint, or None (with a
    note on stderr) if the file has none this version can load. The contact forces are not stored:
    one CPU step from the checkpoint computes them from its state (positions, velocities, contact
    histories), before that step moves anything."""
    from .experiment import checkpoint_simulation
    from .simulation import SimulationError

    try:
        _, sim, _, (scalars,) = checkpoint_simulation(path, device="cpu")
    except (RunFileError, DamagedFile, SimulationError, KeyError) as e:  # KeyError: a file without the run attrs
        print(f"warpfiber export: note: no velocities or contact forces ({e})", file=sys.stderr)
        return None
    state = {"displacement": float(scalars["displacement"]), "positions": sim.grain_positions().copy(),
             "velocity": sim.grain_velocities().copy()}
    sim.step(1)
    state["contact_force"] = np.hypot(*sim.grain_forces().T)
    return state


def _dataset(group, name: str, data) -> None:
    """An HDF5 dataset, gzip-compressed where large (the NaN fields and repeated radii shrink most)."""
    data = np.asarray(data)
    big = data.size > 4096
    group.create_dataset(name, data=data, compression="gzip" if big else None, shuffle=big)


def _starts(counts: np.ndarray) -> np.ndarray:
    """Where each step's rows start in an array of all steps' rows, one after the other."""
    return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)


def _write_series(path: Path, steps: list[dict]) -> None:
    """Write a temporal VTKHDF PolyData file (format version 2.0, one part per step).

    Each step: ``time``, ``points`` (n, 3), ``verts`` (bool: one vertex cell per point), ``lines``
    ((m, 2) point indices or None), ``point_data`` and ``cell_data`` ({name: array}; every step
    has the same names)."""
    n_steps = len(steps)
    cells = {t: [] for t in _TOPOLOGIES}
    for s in steps:
        n = len(s["points"])
        verts = np.arange(n, dtype=np.int64)[:, None] if s.get("verts") else np.zeros((0, 1), np.int64)
        cells["Vertices"].append(verts)
        cells["Lines"].append(np.zeros((0, 2), np.int64) if s.get("lines") is None else np.asarray(s["lines"]))
        cells["Polygons"].append(np.zeros((0, 3), np.int64))
        cells["Strips"].append(np.zeros((0, 3), np.int64))
    n_points = np.array([len(s["points"]) for s in steps], np.int64)
    with h5py.File(path, "w") as f:
        root = f.create_group("VTKHDF")
        root.attrs["Version"] = np.array([2, 0], np.int64)
        root.attrs["Type"] = np.bytes_("PolyData")
        _dataset(root, "NumberOfPoints", n_points)
        _dataset(root, "Points", np.concatenate([s["points"] for s in steps]).astype(np.float64))
        st = root.create_group("Steps")
        st.attrs["NSteps"] = np.int64(n_steps)
        _dataset(st, "Values", np.array([s["time"] for s in steps], np.float64))
        _dataset(st, "PartOffsets", np.arange(n_steps, dtype=np.int64))
        _dataset(st, "NumberOfParts", np.ones(n_steps, np.int64))
        _dataset(st, "PointOffsets", _starts(n_points))
        cell_offsets, conn_offsets = np.zeros((n_steps, 4), np.int64), np.zeros((n_steps, 4), np.int64)
        n_cells_step = np.zeros(n_steps, np.int64)
        for j, name in enumerate(_TOPOLOGIES):
            g = root.create_group(name)
            counts = np.array([len(c) for c in cells[name]], np.int64)
            ids = np.array([c.size for c in cells[name]], np.int64)
            n_cells_step += counts
            cell_offsets[:, j], conn_offsets[:, j] = _starts(counts), _starts(ids)
            _dataset(g, "NumberOfCells", counts)
            _dataset(g, "NumberOfConnectivityIds", ids)
            _dataset(g, "Offsets", np.concatenate([np.arange(len(c) + 1, dtype=np.int64) * c.shape[1]
                                                   for c in cells[name]]))
            _dataset(g, "Connectivity", np.concatenate([c.reshape(-1) for c in cells[name]]).astype(np.int64))
        _dataset(st, "CellOffsets", cell_offsets)
        _dataset(st, "ConnectivityIdOffsets", conn_offsets)
        for key, group, offsets_group, counts in (("point_data", "PointData", "PointDataOffsets", n_points),
                                                  ("cell_data", "CellData", "CellDataOffsets", n_cells_step)):
            names = list(steps[0].get(key, {}))
            if names:
                data, offsets = root.create_group(group), st.create_group(offsets_group)
            for name in names:
                _dataset(data, name, np.concatenate([np.asarray(s[key][name], np.float64) for s in steps]))
                _dataset(offsets, name, _starts(counts))


def export_run(path, to=None) -> list[Path]:
    """Write the ParaView time series of run file ``path`` into directory ``to`` (default
    `default_target`); returns the paths written. RunFileError for a file without bed snapshots."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    out = Path(to) if to is not None else default_target(path)
    if (out.exists() and not out.is_dir()) or out.suffix in (".vtkhdf", ".hdf", ".h5"):
        raise ValueError(f"--to {out}: give a directory (the export is {len(FILES)} files: {', '.join(FILES)})")
    with open_run(path) as f:
        missing = [n for n in ("bed/radii", "bed/positions", "bed/snapshot_time", "series/time",
                               "series/displacement", "fiber/nodes", "fiber/segment_force") if n not in f]
        if missing or "config" not in f.attrs:
            raise RunFileError(f"{path}: not a warpfiber run file (no {', '.join(missing) or 'config'})")
        n_snap = _rows(f, "bed/positions", "bed/snapshot_time")
        if n_snap == 0:
            raise RunFileError(f"{path}: no bed snapshots to export (the run wrote none yet)")
        cfg = f.config()
        n = _rows(f, "series/time", "series/displacement", "fiber/nodes", "fiber/segment_force")
        radii = f["bed/radii"][()]
        positions = f["bed/positions"][:n_snap]
        sample_time, sample_disp = f["series/time"][:n], f["series/displacement"][:n]
        nodes, seg_force = f["fiber/nodes"][:n], f["fiber/segment_force"][:n]
        snap_disp = _displacement(f["bed/snapshot_time"][:n_snap], sample_time, sample_disp, cfg.drag.velocity)
        fiber_radius = 0.5 * float(f.attrs.get("fiber_diameter", cfg.fiber.diameter))
    checkpoint = _checkpoint_state(path)

    nan = np.full(len(radii), np.nan)
    grains = [{"time": float(d), "points": _xyz(p), "verts": True,
               "point_data": {"radius": radii, "velocity": np.full((len(radii), 3), np.nan), "contact_force": nan}}
              for d, p in zip(snap_disp, positions)]
    if checkpoint is not None:
        step = {"time": checkpoint["displacement"], "points": _xyz(checkpoint["positions"]), "verts": True,
                "point_data": {"radius": radii, "velocity": _xyz(checkpoint["velocity"]),
                               "contact_force": checkpoint["contact_force"]}}
        same = [i for i, s in enumerate(grains) if s["time"] == step["time"]]
        if same:  # a snapshot taken at the checkpoint: the same positions, now with the fields
            grains[same[0]] = step
        else:
            grains = sorted(grains + [step], key=lambda s: s["time"])

    n_nodes = nodes.shape[1]
    segments = np.column_stack([np.arange(n_nodes - 1), np.arange(1, n_nodes)])
    fiber = [{"time": float(d), "points": _xyz(x), "lines": segments,
              "point_data": {"radius": np.full(n_nodes, fiber_radius)},
              "cell_data": {"drag": fs[:, 0], "lift": fs[:, 1]}} for d, x, fs in zip(sample_disp, nodes, seg_force)]

    top_wall = cfg.bed.top_pressure > 0
    walls = []
    for s in grains:
        ys = [0.0] + ([float((s["points"][:, 1] + radii).max())] if top_wall else [])  # the wall rests on it
        pts = np.array([[x, y, 0.0] for y in ys for x in (0.0, cfg.bed.length)])
        walls.append({"time": s["time"], "points": pts, "lines": np.arange(len(pts)).reshape(-1, 2)})

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, steps in zip(FILES, (grains, fiber, walls)):
        if steps:
            _write_series(out / name, steps)
            written.append(out / name)
        else:  # no fiber steps before the run's first sample: no file, not an older export's
            (out / name).unlink(missing_ok=True)
    return written
