"""The one progress bar of the package: a line on stderr that long jobs (fit, track, export,
sim-prior) rewrite in place with the count, the loss or a note, the rate and the time left."""

from __future__ import annotations

import math
import sys
import time

__all__ = ["ProgressBar"]


class ProgressBar:
    """``label [#####.....] i/total loss L  R it/s ETA m:ss`` on ``stream`` (default stderr),
    redrawn at most every 0.25 s (and always at the end or with ``force``).

    Args:
        total: the count at which the job is done.
        start: the count the job starts from (a resumed fit): the rate counts from there.
        label: the job's name, first on the line.
        enabled: False draws nothing (tests, quiet runs).
    """

    def __init__(self, total: int, *, start: int = 0, label: str = "fit", stream=None, width: int = 24, enabled: bool = True):
        self.total, self.start, self.label, self.width = max(1, int(total)), int(start), label, width
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, i: int, loss: float | None = None, *, text: str = "", force: bool = False) -> None:
        """Show count ``i`` with an optional ``loss`` and a free ``text``."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.25 and i < self.total:
            return
        self._last = now
        done = max(i - self.start, 0)
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - i) / rate if rate > 0 else float("inf")
        fill = int(self.width * min(i, self.total) / self.total)
        eta_s = "--:--" if not math.isfinite(eta) else f"{int(eta) // 60:d}:{int(eta) % 60:02d}"
        shown = (f" loss {loss:.4g}" if loss is not None else "") + (f" {text}" if text else "")
        self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {i}/{self.total}{shown} "
                          f"{rate:.2f} it/s ETA {eta_s}  ")
        self.stream.flush()

    def close(self) -> None:
        """End the line."""
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
