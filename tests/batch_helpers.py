"""Matchers for the batch tests, importable by worker processes (by module name)."""

import os
import signal
import time
from pathlib import Path

import hkmatch

_CALLS = [0]


def die_once(source, target, *, marker, **options):
    """hkmatch.match, but the first call kills its own process (a worker lost mid-task)."""
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return hkmatch.match(source, target, **options)
    os.write(fd, f"{os.getpid()} {source.name} {target.name}\n".encode())
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(60)  # pragma: no cover - never reached


def stall_after(source, target, *, n, flag, **options):
    """hkmatch.match for the first ``n`` calls of this process; then wait for ever."""
    _CALLS[0] += 1
    if _CALLS[0] > n:
        Path(flag).write_text("stalled\n")
        while True:
            time.sleep(1)
    return hkmatch.match(source, target, **options)


def exit_now():
    """End the worker process at once (as a crash would)."""
    os._exit(1)


def add(a, b):
    return a + b
