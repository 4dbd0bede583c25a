"""One thread budget for the Rust core (rayon) and BLAS/LAPACK/OpenMP (threadpoolctl).

``threads=n`` of :func:`hkmatch.match`, :func:`hkmatch.symmetry`,
:meth:`hkmatch.Shape.spectrum` and the CLI's ``--threads`` bounds both: the Rust
calls get ``threads=n`` (a dedicated rayon pool of ``n`` threads) and numpy's and
scipy's BLAS/LAPACK (and any OpenMP runtime) are limited to ``n`` threads for the
duration of the call with ``threadpoolctl.threadpool_limits``.  Code that runs
inside such a call and has no ``threads`` argument of its own (the refinement's
nearest-neighbour search) reads the budget with :func:`current`.

``threads=None`` keeps the defaults: rayon's global pool (``RAYON_NUM_THREADS``
or all cores) and the BLAS library's own setting (``OPENBLAS_NUM_THREADS`` ...).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import os
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, TypeVar

import numpy as np

__all__ = ["both", "bounded", "cores", "current", "default_budget", "limit", "serial_blas"]

_CURRENT: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "hkmatch_threads", default=None
)

F = TypeVar("F", bound=Callable[..., Any])
A = TypeVar("A")
B = TypeVar("B")


def current() -> int | None:
    """The thread budget of the enclosing :func:`limit` (None: no bound)."""
    return _CURRENT.get()


def cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def default_budget() -> int:
    """The budget without ``threads=``: what the Rust core's global pool gets.

    ``RAYON_NUM_THREADS`` where it is set (the batch's worker processes set it to
    their share of the cores), else :func:`cores`.
    """
    env = os.environ.get("RAYON_NUM_THREADS", "")
    if env.isdigit() and int(env) >= 1:
        return int(env)
    return cores()


def check(threads: Any) -> int | None:
    """Validate a ``threads`` argument: None or an integer >= 1."""
    from .shape import InputError

    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise InputError(f"`threads` must be an integer >= 1, got {threads!r}")
    return int(threads)


@contextlib.contextmanager
def limit(threads: int | None) -> Iterator[int | None]:
    """Bound BLAS/LAPACK/OpenMP to ``threads`` and publish it to :func:`current`.

    Nested limits keep the smaller budget.  ``None`` changes nothing.
    """
    outer = _CURRENT.get()
    n = check(threads)
    if n is None:
        n = outer
    elif outer is not None:
        n = min(n, outer)
    if n is None:
        yield None
        return
    token = _CURRENT.set(n)
    try:
        with _controller().limit(limits=n):
            yield n
    finally:
        _CURRENT.reset(token)


@contextlib.contextmanager
def serial_blas() -> Iterator[None]:
    """One BLAS/LAPACK thread inside (the Rust core keeps its budget).

    For loops that alternate small numpy products with the Rust core's parallel
    kernels (the ZoomOut iterations): OpenBLAS workers spin for a while after each
    call and take the cores from the rayon threads that run next.  Measured on a
    12.5k-vertex SCAPE pair on 2 cores: 5.6 s per match with two BLAS threads,
    4.9 s with one.
    """
    with _controller().limit(limits=1, user_api="blas"):
        yield


_CONTROLLER: tuple[int, Any] | None = None


def _controller() -> Any:
    """The loaded BLAS/OpenMP libraries as threadpoolctl found them, found once.

    ``threadpool_limits`` walks every loaded shared library on each call (about 1 ms,
    several per match); the controller keeps what it found and is found again only
    when a module has been imported since (a new native library comes with one).
    """
    global _CONTROLLER
    from threadpoolctl import ThreadpoolController  # type: ignore[import-untyped,unused-ignore]

    n = len(sys.modules)
    kept = _CONTROLLER
    if kept is None or kept[0] != n:
        kept = _CONTROLLER = (n, ThreadpoolController())
    return kept[1]


def bounded(func: F) -> F:
    """Decorator: run ``func`` under :func:`limit` of its ``threads`` keyword argument."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with limit(kwargs.get("threads")):
            return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


_LOCAL = threading.local()


def _helper() -> ThreadPoolExecutor:
    """The calling thread's one helper thread for :func:`both` (a new one after a fork)."""
    ex = getattr(_LOCAL, "helper", None)
    if ex is None or _LOCAL.pid != os.getpid():
        ex = ThreadPoolExecutor(1, thread_name_prefix="hkmatch-both")
        _LOCAL.helper, _LOCAL.pid = ex, os.getpid()
    return ex  # type: ignore[no-any-return]


def both(f: Callable[[], A], g: Callable[[], B]) -> tuple[A, B]:
    """``(f(), g())``, run at the same time on half of the budget each.

    For two independent chains of small numpy products and Rust calls (the
    forward and backward maps of a ZoomOut iteration): each runs on one core with
    its own share of the thread budget (:func:`current`, or :func:`default_budget`
    without one) passed to the Rust calls, instead of both taking turns on all
    cores; numpy and the Rust core release the GIL while they compute.  With a
    budget of one thread, ``f`` then ``g``.  The results are those of the
    sequential calls (the Rust core's do not depend on the thread count, and BLAS
    keeps whatever limit the caller set, which is process-wide).
    """
    n = _CURRENT.get() or default_budget()
    if n < 2:
        return f(), g()
    ctx = contextvars.copy_context()
    ctx.run(_CURRENT.set, n // 2)
    fut = _helper().submit(ctx.run, g)
    token = _CURRENT.set(n - n // 2)
    try:
        a = f()
    except BaseException:
        fut.exception()  # g has ended before f's error goes up
        raise
    finally:
        _CURRENT.reset(token)
    return a, fut.result()
