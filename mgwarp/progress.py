"""Progress of long work: a tqdm bar on a terminal, a log line every ``interval`` seconds elsewhere (files, CI)."""

from __future__ import annotations

import sys
import time


class _LogLines:
    """``update``/``close`` like a tqdm bar, printing ``desc: done/total (pct) elapsed, ETA`` at most every
    ``interval`` seconds, and once at the end."""

    def __init__(self, total: int, desc: str, interval: float, stream):
        self.total, self.desc, self.interval, self.stream = int(total), desc, float(interval), stream
        self.n, self.start = 0, time.perf_counter()
        self._last = self.start

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if now - self._last >= self.interval:
            self._last = now
            self._line(now)

    def _line(self, now: float, end: str = "") -> None:
        elapsed = now - self.start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.n) / rate if rate > 0 and self.total > self.n else 0.0
        pct = 100.0 * self.n / self.total if self.total else 100.0
        print(
            f"{self.desc}: {self.n}/{self.total} ({pct:.0f}%) {elapsed:.0f} s{end or f', ETA {eta:.0f} s'}",
            file=self.stream,
            flush=True,
        )

    def close(self, note: str = "") -> None:
        self._line(time.perf_counter(), end=f", done{note}")


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def close(self, note: str = "") -> None:
        pass


def progress_bar(total: int, desc: str, enabled: bool | None = True, interval: float = 10.0, stream=None):
    """A progress reporter with ``update(n)`` and ``close()``: tqdm on a terminal, plain log lines every
    ``interval`` s otherwise; ``enabled=False`` reports nothing, None: only for more than 200 units of work."""
    stream = sys.stderr if stream is None else stream
    if enabled is None:
        enabled = total > 200
    if not enabled:
        return _Silent()
    if getattr(stream, "isatty", lambda: False)():
        from tqdm import tqdm

        bar = tqdm(total=total, desc=desc, file=stream, leave=False, dynamic_ncols=True)
        bar_close = bar.close
        bar.close = lambda note="": bar_close()  # the same close(note) as the log lines
        return bar
    return _LogLines(total, desc, interval, stream)
