"""Progress lines on stderr for long work (preparation, drag): throttled, one line rewritten in
place on a terminal, plain lines otherwise (logs, CI)."""

from __future__ import annotations

import sys
import threading
import time

_stop = threading.Event()


def request_stop() -> None:
    """Ask the long work in progress to stop at its next `stop_point` (called by the CLI's signal
    handler, which also raises KeyboardInterrupt at once)."""
    _stop.set()


def clear_stop() -> None:
    """Forget a stop request (at the start and end of each `warpfiber` command)."""
    _stop.clear()


def terminate(signum, frame) -> None:
    """Signal handler: SIGTERM (a batch scheduler's time limit, `kill`, `timeout`) and SIGINT
    (Ctrl-C) stop the long work: a run's file is closed and marked interrupted, ready for
    `--resume`. The stop is also requested, so a KeyboardInterrupt that Python swallows still stops
    the run at its next block."""
    request_stop()
    raise KeyboardInterrupt


def stop_requested() -> bool:
    """Whether a stop was requested (`request_stop`)."""
    return _stop.is_set()


def stop_point() -> None:
    """Raise KeyboardInterrupt if a stop was requested. The preparation and drag loops call it
    between blocks of steps: the KeyboardInterrupt raised by a signal handler is lost when it lands
    where Python ignores exceptions (a weakref callback or __del__, e.g. as Warp frees an array)."""
    if _stop.is_set():
        raise KeyboardInterrupt


class Progress:
    """Throttled status line: `update` shows at most one line per `every` seconds, `note` always.
    Each line starts with `prefix`; plain: whole lines even on a terminal (for processes that
    share one, e.g. a sweep's workers)."""

    def __init__(self, stream=None, every: float = 2.0, enabled: bool = True, prefix: str = "",
                 plain: bool = False):
        self.stream = stream or sys.stderr
        self.every = every
        self.enabled = enabled
        self.prefix = prefix
        self._last = 0.0
        self._tty = not plain and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._open = False

    @classmethod
    def of(cls, progress: "bool | Progress") -> "Progress":
        """The Progress to report to: `progress` itself, or a default one shown if it is true."""
        return progress if isinstance(progress, Progress) else cls(enabled=bool(progress))

    def update(self, line: str, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self._last < self.every):
            return
        self._last = now
        line = self.prefix + line
        if self._tty:
            self.stream.write("\r\033[K" + line)
            self._open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def note(self, line: str) -> None:
        if not self.enabled:
            return
        if self._open:
            self.stream.write("\n")
            self._open = False
        self.stream.write(self.prefix + line + "\n")
        self.stream.flush()


def eta_text(seconds: float) -> str:
    """Human-readable duration (ETA)."""
    if seconds != seconds or seconds == float("inf"):
        return "?"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"
