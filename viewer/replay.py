"""Replay of a recorded HDF5 run (SPEC §4 layout), also while another process still writes it."""

from __future__ import annotations

import math
import time

import numpy as np

from ..runfile import open_run
from .frames import Frame

REFRESH_S = 1.0  # how often the file is re-read for new samples
MAX_SHAPES = 80  # fiber shapes drawn from the history window
SPEEDS = ("0.25", "0.5", "1", "2", "5", "10", "20")  # d of displacement per second


class ReplaySource:
    """Frames of a recorded run; the grains of the nearest earlier snapshot with each sample's fiber."""

    def __init__(self, path: str):
        self.path = str(path)
        self._file = None
        self._open()
        attrs = self._file.attrs
        cfg = self._file.config()  # keys the file lacks: the config key table's defaults
        n_nodes = int(attrs["n_nodes"])
        self.dt = float(attrs.get("dt", 0.0))
        self.driven_node = int(attrs.get("driven_node", n_nodes // 2))
        self.has_top_wall = cfg.bed.top_pressure > 0
        self.info = {
            "name": cfg.run.name,
            "L_f": float(attrs.get("fiber_length", cfg.fiber.length)),
            "eta": cfg.fiber.eta,
            "chi": float(attrs["chi"]) if "chi" in attrs else None,
            "h": cfg.fiber.depth,
            "L_x": float(attrs.get("bed_length", cfg.bed.length)),
            "L_y": float(attrs.get("bed_height", cfg.bed.height)),
            "d_f": float(attrs.get("fiber_diameter", cfg.fiber.diameter)),
            "steady_from": float(attrs.get("steady_from", cfg.drag.steady_from)),
            "steady_to": float(attrs.get("steady_to", cfg.drag.distance)),
            "n_grains": int(attrs["n_grains"]),
            "n_nodes": n_nodes,
        }
        if "rho" in attrs:
            self.info["rho"] = float(attrs["rho"])
        self.radii = self._file["bed/radii"][()]
        self.running = False  # playing
        self._index = 0
        self._pos = 0.0
        self._last_poll = time.perf_counter()
        self._frame: Frame | None = None
        self._speed_cache: dict = {}
        self._hist_key = None
        self._refresh()

    # ------------------------------------------------------------------ file
    def _open(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file = open_run(self.path)
        self._swmr = self._file.swmr  # a file without SWMR is reopened to see new rows

    def _refresh(self) -> None:
        """Re-read the sample and snapshot tables (new rows appear while a run is being written)."""
        if not self._swmr:
            self._open()
        f = self._file
        columns = [f[f"series/{k}"] for k in ("time", "displacement", "drag", "lift")]
        n = min([len(c) for c in columns] + [len(f["fiber/nodes"]), len(f["fiber/segment_force"])])
        self.time, self.disp, self.drag, self.lift = (c[:n] for c in columns)
        n_snap = min(len(f["bed/positions"]), len(f["bed/snapshot_time"]))
        self.snap_time = f["bed/snapshot_time"][:n_snap]
        self.x_end = float(self.disp[-1]) if n else 0.0
        self._last_refresh = time.perf_counter()
        if hasattr(self, "_slider"):
            self._slider.max = max(self.x_end, 1e-3)

    # -------------------------------------------------------------- controls
    def attach(self, app) -> None:
        """Add the replay controls to the app's panel."""
        gui = app.server.gui
        with gui.add_folder("Replay"):
            self._play = gui.add_button("Play")
            step = gui.add_button_group("Step", ("◀ back", "forward ▶"))
            self._speed = gui.add_dropdown("Speed (d/s)", SPEEDS, initial_value="1")
            self._slider = gui.add_slider("Displacement (d)", 0.0, max(self.x_end, 1e-3), 0.01, 0.0)

        @self._play.on_click
        def _(_event) -> None:
            if not self.running and self._index >= len(self.disp) - 1:
                self._seek(0)
            self.running = not self.running
            self._play.label = "Pause" if self.running else "Play"
            self._last_poll = time.perf_counter()

        @step.on_click
        def _(event) -> None:
            self.running = False
            self._play.label = "Play"
            self._seek(self._index + (1 if event.target.value.startswith("forward") else -1))

        @self._slider.on_update
        def _(event) -> None:
            if event.client is not None:  # moved by a user, not by playback
                self._seek(int(np.searchsorted(self.disp, self._slider.value)))

    def _seek(self, index: int) -> None:
        self._index = int(np.clip(index, 0, max(len(self.disp) - 1, 0)))
        self._pos = float(self.disp[self._index]) if len(self.disp) else 0.0

    # ------------------------------------------------------------------ poll
    def poll(self, window: float):
        now = time.perf_counter()
        if now - self._last_refresh >= REFRESH_S:
            self._refresh()
        n = len(self.disp)
        if n == 0:
            return None, []
        if self.running:
            self._pos = min(self._pos + float(self._speed.value) * (now - self._last_poll), self.x_end)
            self._index = int(np.clip(np.searchsorted(self.disp, self._pos, side="right") - 1, 0, n - 1))
        self._last_poll = now
        i = self._index
        if self._frame is None or self._frame_index != i:
            self._frame, self._frame_index = self._frame_at(i), i
            self._slider.value = round(float(self.disp[i]), 2)
        return self._frame, self._history(i, window)

    def _frame_at(self, i: int) -> Frame:
        f = self._file
        t = float(self.time[i])
        k = max(int(np.searchsorted(self.snap_time, t, side="right")) - 1, 0)
        pos = f["bed/positions"][k]
        top = float((pos[:, 1] + self.radii).max()) if self.has_top_wall else None
        return Frame(
            step=int(round(t / self.dt)) if self.dt > 0 else i,
            time=t,
            displacement=float(self.disp[i]),
            grain_pos=pos,
            grain_radius=self.radii,
            grain_speed=self._snapshot_speed(k),
            grain_force=None,
            nodes=f["fiber/nodes"][i],
            segment_force=f["fiber/segment_force"][i],
            driven_node=self.driven_node,
            top_wall=top,
        )

    def _snapshot_speed(self, k: int) -> np.ndarray | None:
        """Grain speeds from snapshot k and its neighbour (minimum image in x); None with one snapshot."""
        if len(self.snap_time) < 2:
            return None
        a, b = (k - 1, k) if k > 0 else (0, 1)
        if (a, b) not in self._speed_cache:
            pa, pb = self._file["bed/positions"][a], self._file["bed/positions"][b]
            d = pb - pa
            L_x = self.info["L_x"]
            d[:, 0] -= L_x * np.round(d[:, 0] / L_x)
            dt = float(self.snap_time[b] - self.snap_time[a])
            self._speed_cache = {(a, b): np.linalg.norm(d, axis=1) / dt if dt > 0 else None}
        return self._speed_cache[(a, b)]

    def _history(self, i: int, window: float) -> list:
        """(displacement, nodes, segment_force) of the samples in the last `window` d, at most MAX_SHAPES."""
        if self._hist_key == (i, window):
            return self._hist
        j = int(np.searchsorted(self.disp, self.disp[i] - window, side="left"))
        stride = max(1, math.ceil((i + 1 - j) / MAX_SHAPES))
        rows = list(range(i, j - 1, -stride))[::-1]
        nodes = self._file["fiber/nodes"][rows]
        force = self._file["fiber/segment_force"][rows]
        self._hist_key = (i, window)
        self._hist = [(float(self.disp[r]), nodes[n], force[n]) for n, r in enumerate(rows)]
        return self._hist

    def series(self):
        i = self._index + 1
        return self.disp[:i], self.drag[:i], self.lift[:i]

    def close(self) -> None:
        self._file.close()
