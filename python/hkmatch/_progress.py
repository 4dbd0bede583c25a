"""A small stage progress bar on stderr (no dependency), silent unless enabled."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO

__all__ = ["Progress"]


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
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty()) if callable(isatty) else False

    def _draw(self, label: str, elapsed: float, final: bool = False) -> None:
        width = 24
        filled = int(width * min(self.done + (1 if final else 0), self.stages) / self.stages)
        bar = "#" * filled + "-" * (width - filled)
        line = f"\r[{bar}] {self.done + (1 if final else 0)}/{self.stages} {label} {elapsed:6.1f}s"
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
