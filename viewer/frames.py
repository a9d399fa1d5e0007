"""Frames handed from a running simulation to the viewer, without ever blocking the simulation."""

from __future__ import annotations

import threading
import numpy as np

from warpfiber.frame import Frame  # noqa: F401 (the viewer's frames are the run's)


class FrameBuffer:
    """Latest frame plus the scalar series of a run, shared between the simulation and the viewer.

    The simulation calls `wanted()` after each chunk of steps and, only if it returns True, builds a
    Frame and `publish()`es it. The viewer calls `request()` at its own rate and reads `latest()`.
    `info` holds the run's constants (name, L_f, eta, chi, h, L_x, L_y, d_f, steady_from, steady_to,
    n_grains, n_nodes; optional: rho, the bed density, which scales the force arrows, and distance, the
    total drag) and is updated by the simulation with step, displacement, steps_per_s.
    """

    def __init__(self, info: dict | None = None):
        self.info = dict(info or {})
        self._frame: Frame | None = None
        self._wanted = True
        self._lock = threading.Lock()
        self._series: tuple[list, list, list] = ([], [], [])

    def publish(self, frame: Frame) -> None:
        """Replace the latest frame (no copy, no wait)."""
        self._frame = frame
        self._wanted = False

    def latest(self) -> Frame | None:
        return self._frame

    def wanted(self) -> bool:
        """True when the viewer asked for a frame since the last publish."""
        return self._wanted

    def request(self) -> None:
        self._wanted = True

    def append_series(self, displacement: float, drag: float, lift: float) -> None:
        """Add one output interval's (displacement, F_d, F_l)."""
        with self._lock:
            for column, value in zip(self._series, (displacement, drag, lift)):
                column.append(float(value))

    def series(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(displacement, drag, lift) so far, as copies."""
        with self._lock:
            return tuple(np.array(column) for column in self._series)
