"""Shared helpers of the benchmark scripts: where the data is, what machine the numbers
come from, timed matches."""

from __future__ import annotations

import os
import platform
import time
import warnings
from pathlib import Path

#: the benchmark meshes: $HKMATCH_DATA, default ../shared/data beside the repository
DATA = Path(os.environ.get("HKMATCH_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (or platform's guess)."""
    cpu = platform.processor() or "unknown cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def timed_match(source, target):
    """``(hkmatch.match(source, target), seconds)`` with the defaults, warnings silenced."""
    import hkmatch

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = hkmatch.match(source, target)
    return m, time.perf_counter() - t0
