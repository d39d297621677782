"""Progress of the long phases (dataset generation, training epochs), on a terminal and off it.

On a terminal, a tqdm bar. Elsewhere (a log file, CI, a pipe, a notebook's captured output), where a bar's
redraws would pile up, one line at least every ``interval`` seconds while the phase runs, with what is done and
an ETA::

    pairs: 40,000/100,000 pairs (40%), 0:32 elapsed, ETA 0:48
    epoch 1/2: 120/390 steps (31%), 0:42 elapsed, ETA 1:31, loss=0.0123

A background thread writes the line when the phase's own updates are further apart than ``interval`` (a shard
of IK traversals takes longer than that on the CPU). ``MGWARP_PROGRESS_INTERVAL`` sets the default interval [s]
(10; 0 writes a line at every update). stdout is flushed before each line, so that headers printed to stdout
come before the progress lines of the work they head when both streams go to one file.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import weakref
from typing import Any, TextIO

#: Seconds between the lines written off a terminal, unless ``MGWARP_PROGRESS_INTERVAL`` says otherwise.
DEFAULT_INTERVAL = 10.0


def _interval() -> float:
    text = os.environ.get("MGWARP_PROGRESS_INTERVAL")
    if not text:
        return DEFAULT_INTERVAL
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"MGWARP_PROGRESS_INTERVAL must be a number of seconds, got {text!r}") from None
    if not value >= 0:
        raise ValueError(f"MGWARP_PROGRESS_INTERVAL must be >= 0 seconds, got {text!r}")
    return value


def _clock(seconds: float) -> str:
    """``m:ss`` (or ``h:mm:ss``)."""
    minutes, s = divmod(int(round(seconds)), 60)
    h, m = divmod(minutes, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Progress of ``total`` units of work, shown as a bar on a terminal and as lines elsewhere.

    Args:
        total: Units of work in the phase.
        desc: What is counted, the line's prefix (``pairs``, ``epoch 2/10``).
        unit: Name of one unit (``pair``, ``step``); plural with an ``s``.
        initial: Units already done (a resumed phase); the ETA counts from the units done here.
        enabled: False: show nothing.
        leave: Keep the bar, and write a last line at :meth:`close` off a terminal.
        interval: Most seconds between two lines off a terminal (default: ``MGWARP_PROGRESS_INTERVAL`` or 10).
        file: Stream to write to (default: stderr); a bar when it is a terminal.
        unit_scale: The bar counts in k, M (the lines always count in full).
    """

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "it",
        initial: int = 0,
        enabled: bool = True,
        leave: bool = True,
        interval: float | None = None,
        file: TextIO | None = None,
        unit_scale: bool = False,
    ) -> None:
        self.total, self.desc, self.unit, self.n, self.leave = int(total), desc, unit, int(initial), leave
        self.file = file if file is not None else sys.stderr
        self.interval = _interval() if interval is None else float(interval)
        self._initial, self._postfix, self._bar, self._thread, self._lines = int(initial), "", None, None, False
        self._t0 = self._last = time.perf_counter()
        self._written: int | None = None  # the count of the last line written
        self._lock = threading.Lock()
        self._stop = threading.Event()
        if not enabled:
            return
        if getattr(self.file, "isatty", lambda: False)():
            from tqdm.auto import tqdm

            self._bar = tqdm(
                total=total,
                initial=initial,
                desc=desc,
                unit=unit,
                unit_scale=unit_scale,
                leave=leave,
                dynamic_ncols=True,
                file=self.file,
            )
            return
        self._lines = True
        if self.interval > 0:
            self._thread = threading.Thread(
                target=_beat, args=(weakref.ref(self), self._stop), name=f"progress {desc}", daemon=True
            )
            self._thread.start()

    def update(self, n: int = 1) -> None:
        """``n`` more units done."""
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        elif self._lines and time.perf_counter() - self._last >= self.interval:
            self._write()

    def set_postfix(self, **values: Any) -> None:
        """Values shown after the count (``loss=0.0123``)."""
        if self._bar is not None:
            self._bar.set_postfix(**values)
        self._postfix = "".join(f", {k}={v}" for k, v in values.items())

    def line(self) -> str:
        """The line written off a terminal."""
        elapsed = time.perf_counter() - self._t0
        done_here, left = self.n - self._initial, max(0, self.total - self.n)
        if left == 0:
            eta = "done"
        elif done_here > 0:
            eta = f"ETA {_clock(elapsed / done_here * left)}"
        else:
            eta = "ETA ?"
        share = f" ({100 * self.n / self.total:.0f}%)" if self.total > 0 else ""
        count = f"{self.n:,}/{self.total:,} {self.unit}s{share}"
        return f"{self.desc}: {count}, {_clock(elapsed)} elapsed, {eta}{self._postfix}"

    def close(self) -> None:
        """Ends the phase: closes the bar, or stops the lines (and writes a last one if ``leave``)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._lines:
            self._lines = False
            if self.leave and self._written != self.n:
                self._write()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write(self) -> None:
        with self._lock:
            self._last, self._written = time.perf_counter(), self.n
            sys.stdout.flush()  # what was printed before this line comes first in a shared log
            self.file.write(self.line() + "\n")
            self.file.flush()

    def __del__(self) -> None:
        stop = getattr(self, "_stop", None)  # None: __init__ failed before making it
        if stop is not None:
            stop.set()  # a phase left by an exception, never closed: its lines stop once it is gone


def _beat(ref: weakref.ref[Progress], stop: threading.Event) -> None:
    """Writes a line whenever the interval has passed without one (the phase's updates are further apart); holds
    the Progress weakly, so a phase left without :meth:`Progress.close` stops writing once it is collected."""
    while True:
        progress = ref()
        if progress is None:
            return
        wait = max(0.1, progress.interval - (time.perf_counter() - progress._last))
        del progress
        if stop.wait(wait):
            return
        progress = ref()
        if progress is not None and time.perf_counter() - progress._last >= progress.interval:
            progress._write()
        del progress
