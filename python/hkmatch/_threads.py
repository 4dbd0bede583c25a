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
from collections.abc import Iterator
from typing import Any, Callable, TypeVar

import numpy as np

__all__ = ["bounded", "cores", "current", "default_budget", "limit", "serial_blas"]

_CURRENT: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "hkmatch_threads", default=None
)

F = TypeVar("F", bound=Callable[..., Any])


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
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped,unused-ignore]

    token = _CURRENT.set(n)
    try:
        with threadpool_limits(limits=n):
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
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped,unused-ignore]

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def bounded(func: F) -> F:
    """Decorator: run ``func`` under :func:`limit` of its ``threads`` keyword argument."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with limit(kwargs.get("threads")):
            return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
