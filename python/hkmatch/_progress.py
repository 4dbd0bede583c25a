"""A small stage progress bar on stderr (no dependency), silent unless enabled."""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO, Callable

__all__ = ["PairProgress", "Progress", "fmt_seconds"]


def _bar(done: int, total: int, width: int = 24) -> str:
    filled = int(width * min(done, total) / max(total, 1))
    return "[" + "#" * filled + "-" * (width - filled) + "]"


def _is_tty(stream: IO[str]) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty()) if callable(isatty) else False


def fmt_seconds(s: float) -> str:
    """``42s``, ``3m05s``, ``1h02m``; ``--`` when unknown."""
    if not math.isfinite(s):
        return "--"
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class Progress:
    """Per-stage progress on stderr.

    A stage that runs longer than ``delay`` seconds gets a live line with a bar
    over the planned stages and the elapsed time; quick stages print nothing.
    A disabled Progress only records timings.

    Parameters
    ----------
    stages : int
        Number of stages planned (for the bar).
    enabled : bool
        Draw on ``stream``.
    delay : float
        Seconds before a stage shows itself.
    """

    def __init__(
        self,
        stages: int,
        *,
        enabled: bool = True,
        delay: float = 1.0,
        stream: IO[str] | None = None,
    ) -> None:
        self.stages = max(int(stages), 1)
        self.enabled = enabled
        self.delay = delay
        self.stream = stream if stream is not None else sys.stderr
        self.done = 0
        self.timings: dict[str, float] = {}
        self._drawn = False
        # a log file gets one line per slow stage instead of a redrawn bar
        self.tty = _is_tty(self.stream)

    def _draw(self, label: str, elapsed: float, final: bool = False) -> None:
        done = self.done + (1 if final else 0)
        line = f"\r{_bar(done, self.stages)} {done}/{self.stages} {label} {elapsed:6.1f}s"
        self.stream.write(line.ljust(72))
        self.stream.flush()
        self._drawn = True

    @contextmanager
    def stage(self, label: str) -> Iterator[None]:
        """Time a stage; draw it while it runs longer than ``delay``."""
        start = time.perf_counter()
        stop = threading.Event()
        ticker = None
        if self.enabled and self.tty:

            def tick() -> None:
                if stop.wait(self.delay):
                    return
                while not stop.is_set():
                    self._draw(label, time.perf_counter() - start)
                    stop.wait(0.25)

            ticker = threading.Thread(target=tick, daemon=True)
            ticker.start()
        try:
            yield
        finally:
            stop.set()
            if ticker is not None:
                ticker.join()
            elapsed = time.perf_counter() - start
            self.timings[label] = self.timings.get(label, 0.0) + elapsed
            if self.enabled and self._drawn:
                self._draw(label, elapsed, final=True)
            elif self.enabled and not self.tty and elapsed > self.delay:
                self.stream.write(f"{self.done + 1}/{self.stages} {label} {elapsed:.1f}s\n")
                self.stream.flush()
            self.done += 1

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


class PairProgress:
    """Pairs of a batch: done / total, failures, throughput and ETA on stderr.

    On a terminal one redrawn line, in a log one line per finished pair.

    Parameters
    ----------
    total : int
        Pairs of the run, including those finished by an earlier run.
    done : int
        Pairs already finished when this run starts (not counted in the throughput).
    extra : callable, optional
        ``extra(row) -> str`` appended to the line (``bench``: the running mean error).
    """

    def __init__(
        self,
        total: int,
        done: int = 0,
        *,
        enabled: bool = True,
        stream: IO[str] | None = None,
        extra: Callable[[dict], str] | None = None,
    ) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.failed = 0
        self.enabled = enabled
        self.extra = extra
        self.stream = stream if stream is not None else sys.stderr
        self.tty = _is_tty(self.stream)
        self.t0 = time.perf_counter()

    @property
    def pairs_per_minute(self) -> float:
        """Pairs finished by this run per minute of wall time so far."""
        elapsed = time.perf_counter() - self.t0
        return 60.0 * (self.done - self.start_done) / elapsed if elapsed > 0 else float("nan")

    def shape(self, name: str, done: int, total: int, *, failed: bool = False) -> None:
        """Report the per-shape stage: ``done`` of ``total`` shapes ready."""
        if not self.enabled:
            return
        what = "failed" if failed else "ready"
        line = f"{_bar(done, total)} {done}/{total} shapes  ({name} {what})"
        if self.tty:
            self.stream.write("\r" + line.ljust(100))
            if done == total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def update(self, row: dict, *, failed: bool = False) -> None:
        """Count one finished pair (``row`` names its ``source`` and ``target``)."""
        self.done += 1
        self.failed += bool(failed)
        if not self.enabled:
            return
        new = self.done - self.start_done
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / new * (self.total - self.done) if new else float("nan")
        fails = f"  {self.failed} failed" if self.failed else ""
        extra = f"  {self.extra(row)}" if self.extra is not None else ""
        line = (
            f"{_bar(self.done, self.total)} {self.done}/{self.total} pairs{fails}  "
            f"{self.pairs_per_minute:.1f} pairs/min{extra}  ETA {fmt_seconds(eta)}  "
            f"({row.get('source')} -> {row.get('target')})"
        )
        if self.tty:
            self.stream.write("\r" + line.ljust(100))
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled and self.tty and self.done != self.total:
            self.stream.write("\n")
            self.stream.flush()
