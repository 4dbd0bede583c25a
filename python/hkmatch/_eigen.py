"""Fast eigensolver: a multilevel subspace iteration with one sparse Cholesky factor per level.

The ``k`` smallest pairs of ``L φ = λ M φ`` (stiffness ``L``, lumped mass ``M``)
after the Hierarchical Subspace Iteration Method of Nasikun and Hildebrandt
(2022), with an algebraic hierarchy in place of their mesh hierarchy:

1. *Hierarchy.*  Vertices are grouped into aggregates of about one vertex and
   its ring (pyamg's standard aggregation of the edge graph, which never crosses
   a connected component); the piecewise-constant prolongator is smoothed by one
   damped Jacobi step of ``M⁻¹L``, so each coarse basis function is a locally
   supported bump (the reduced bases of Nasikun, Brandt and Hildebrandt 2018).
   Galerkin projection ``Pᵀ L P``, ``Pᵀ M P`` gives the next level; repeated
   until a level is small enough for a dense solve.
2. *Coarse to fine.*  The coarsest level is solved densely for ``p > k`` pairs;
   on every finer level the prolongated Ritz vectors are improved by a
   Chebyshev-filtered subspace iteration with the shift-inverted operator
   ``(L − σM)⁻¹ M`` (one Cholesky factor per level; the filter damps the
   unwanted end of the spectrum ``λ > θ_cut`` in a few block solves, where
   plain subspace iteration converges as ``λ_k / λ_{p+1}`` per solve) and a
   Rayleigh–Ritz step.
3. *Check.*  On the finest level every returned pair must pass the residual
   test below; otherwise :class:`NotConverged` is raised and the caller falls
   back to the exact shift-invert Lanczos solve.

Residual test: for an M-normalised Ritz pair ``(θ, x)`` with residual
``r = L x − θ M x``, the eigenvalue error is at most ``‖r‖²_{M⁻¹} / δ``
(Kato–Temple) where ``δ`` is the distance from ``θ`` to the rest of the
spectrum; ``δ`` is estimated by the distance to the largest Ritz value of the
block (the ``p − k`` extra vectors keep it away from the wanted ones).  Every
pair must satisfy ``‖r‖²_{M⁻¹} / (δ · max(θ, θ_1)) ≤ tol`` (``tol`` = 2e-4,
so eigenvalues are within 1e-3 relative with margin), and ``‖r‖_{M⁻¹} /
max(θ, θ_1) ≤ 0.05`` so that the estimate of ``δ`` cannot hide a bad vector.
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import scipy.linalg
import scipy.sparse as sp

__all__ = ["FastSpectrum", "NotConverged", "fast_eigensolve", "heat_kernel_deviation"]

#: a level with at most this many unknowns (or ``_COARSE_PER_PAIR · p``) is solved densely
_COARSE_MIN = 600
_COARSE_PER_PAIR = 2
#: a level below 2p unknowns is made only when the level above has more than this many
#: (its dense solve would dominate)
_DENSE_MAX = 1200
#: ... and a coarsest level below this many unknowns is not made (too little to start from;
#: the next level pads its start with random vectors when it has fewer than p)
_COARSE_SMALLEST = 20
#: Kato–Temple estimate of the relative eigenvalue error each returned pair must reach
_TOL = 2e-4
#: plain relative residual bound (guards the estimate of the spectral gap)
_TOL_RESIDUAL = 0.05
#: coarser levels stop at this multiple of the tolerances
_COARSE_LOOSE = 10.0
#: pairs whose estimates are this fraction of the tolerances are locked (not filtered again)
_LOCK = 0.1
#: damped Jacobi steps smoothing the aggregates
_SMOOTH = 1
#: Chebyshev degree of the filter (block solves per Rayleigh–Ritz step)
_DEGREE = 3
#: Rayleigh–Ritz steps on the finest level before giving up
_MAX_STEPS = 4
#: ... and on each coarser level (cheap: a level has about a tenth of the unknowns)
_MAX_STEPS_COARSE = 6
#: random columns added to the prolongated block on the finest level (a safeguard:
#: a low eigenvector the coarse space missed is amplified from them by the filter)
_N_RANDOM = 8


#: HKMATCH_EIGEN_DEBUG=1 prints the residual test of every step (for tuning)
_DEBUG = bool(os.environ.get("HKMATCH_EIGEN_DEBUG"))


#: the last successful result (benchmarks read its levels and steps)
last_result: FastSpectrum | None = None


class NotConverged(RuntimeError):
    """The fast eigensolver did not reach its tolerance (the caller falls back)."""


_F = TypeVar("_F", bound=Callable[..., Any])


@contextlib.contextmanager
def _plain_pages() -> Iterator[None]:
    """Ask numpy not to back new arrays with transparent huge pages while inside.

    numpy advises the kernel to use huge pages for large arrays. Where the kernel then
    compacts memory synchronously (``defrag = madvise``, common on cloud VMs), paging
    in a fresh 126 MiB block took 0.38 s instead of 0.04 s (measured on the 2-core
    benchmark machine), more than the arithmetic of a block solve. The flag is numpy's
    own (``_set_madvise_hugepage``); it is restored on exit.
    """
    try:
        from numpy._core import multiarray as ma
    except ImportError:  # numpy < 2
        from numpy.core import multiarray as ma  # type: ignore[no-redef]
    setter = getattr(ma, "_set_madvise_hugepage", None)
    if setter is None:
        yield
        return
    previous = setter(False)
    try:
        yield
    finally:
        setter(previous)


def _without_huge_pages(func: _F) -> _F:
    """Decorator: run ``func`` inside :func:`_plain_pages`."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with _plain_pages():
            return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


@dataclass(frozen=True)
class FastSpectrum:
    """Result of :func:`fast_eigensolve`: pairs and how well they passed the check."""

    evals: np.ndarray
    evecs: np.ndarray
    #: the largest Kato–Temple estimate of a relative eigenvalue error over the pairs
    error_estimate: float
    #: Rayleigh–Ritz steps taken on the finest level
    steps: int
    #: unknowns per level, finest first
    levels: tuple[int, ...]


class _Factor:
    """Sparse Cholesky factor of ``A`` (the Rust core's supernodal ``LLᵀ``) for block solves."""

    def __init__(self, A: sp.spmatrix, threads: int | None) -> None:
        from . import _core

        A = sp.csc_matrix(A, dtype=np.float64)
        A.sum_duplicates()
        A.sort_indices()
        self._factor = _core.Cholesky(A.indptr.astype(np.int64), A.indices.astype(np.int64), A.data)
        self._threads = threads

    def solve(self, B: np.ndarray) -> np.ndarray:
        """``A⁻¹ B`` for an (n, r) block, computed in place when ``B`` is Fortran-ordered."""
        B = np.asfortranarray(B, dtype=np.float64)
        self._factor.solve_in_place(B.T, threads=self._threads)
        return B

    def step(
        self,
        mass: np.ndarray,
        Y1: np.ndarray,
        Y0: np.ndarray | None,
        out: np.ndarray,
        a: float,
        b: float,
        c: float,
    ) -> None:
        """``out = a A⁻¹ diag(mass) Y1 + b Y1 + c Y0`` for Fortran-ordered (n, r) blocks."""
        self._factor.filter_step(
            np.ascontiguousarray(mass, dtype=np.float64),
            np.asfortranarray(Y1).T,
            None if Y0 is None else np.asfortranarray(Y0).T,
            out.T,
            a,
            b,
            c,
            threads=self._threads,
        )


def _cholesky(A: sp.spmatrix, threads: int | None = None) -> _Factor:
    """Factor ``A``; ValueError when it is not positive definite."""
    return _Factor(A, threads)


def _local_order(A: sp.spmatrix) -> tuple[np.ndarray, sp.csr_matrix]:
    """Reverse Cuthill–McKee order of symmetric ``A`` and ``A`` permuted to it (CSR).

    Neighbours of the mesh near each other in memory: a factor, its solves and the
    sparse products read nearby rows whatever order the mesh's vertices came in.
    """
    from scipy.sparse import csgraph

    A = sp.csr_matrix(A, dtype=np.float64)
    order = csgraph.reverse_cuthill_mckee(A, symmetric_mode=True).astype(np.int64)
    return order, sp.csr_matrix(A[order][:, order])


def _prolongator(L: sp.csr_matrix, mass: np.ndarray) -> sp.csr_matrix:
    """Smoothed-aggregation prolongator ``(I − ω D⁻¹ L) P_agg`` (n × m), D = the row masses."""
    from pyamg.aggregation import standard_aggregation  # type: ignore[import-untyped,unused-ignore]

    G = sp.csr_matrix(L, copy=True)
    G.data = np.abs(G.data)
    agg, _ = standard_aggregation(G)
    agg = sp.csr_matrix(agg, dtype=np.float64)
    # damped Jacobi with ω = 4 / (3 ρ), ρ ≥ the largest eigenvalue of D⁻¹L (Gershgorin)
    rho = float(np.max(np.asarray(abs(L).sum(axis=1)).ravel() / mass))
    S = sp.diags(4.0 / (3.0 * rho) / mass) @ L
    P = agg
    for _ in range(_SMOOTH):
        P = sp.csr_matrix(P - S @ P)
    return P


def _diagonal(A: sp.spmatrix) -> np.ndarray | None:
    """The diagonal of ``A`` when it is stored as a diagonal matrix (the lumped mass), else None."""
    if A.format == "dia" and A.offsets.tolist() == [0]:
        return A.data[0][: A.shape[0]]
    return None


def _spmm(
    A: sp.spmatrix, Y: np.ndarray, out: np.ndarray | None = None, threads: int | None = None
) -> np.ndarray:
    """``A @ Y`` into the Fortran-ordered block ``out`` (new when None).

    The blocks of the iteration are Fortran-ordered (the layout of the block solves);
    scipy's sparse product reads them row by row and is 3-6x slower than one sparse
    product per column, so the product runs in the Rust core, columns in parallel.
    A diagonal ``A`` scales the rows.
    """
    if out is None:
        out = np.empty((A.shape[0], Y.shape[1]), order="F")
    diagonal = _diagonal(A)
    if diagonal is not None:
        np.multiply(diagonal[:, None], Y, out=out)
        return out
    from . import _core

    A = sp.csr_matrix(A, dtype=np.float64)
    _core.csr_matmul(
        A.indptr.astype(np.int64),
        A.indices.astype(np.int64),
        A.data,
        A.shape[1],
        np.asfortranarray(Y).T,
        out.T,
        threads=threads,
    )
    return out


#: columns per task of the dense block products (fixed, so the thread count never changes
#: the arithmetic)
_GEMM_CHUNK = 40


def _workers(threads: int | None) -> int:
    if threads is not None:
        return threads
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _in_chunks(
    threads: int | None,
    n: int,
    task: Callable[[slice], None],
    size: int = _GEMM_CHUNK,
    last_first: bool = False,
) -> None:
    """Run ``task`` on the fixed chunks ``[j, j + size)`` of ``range(n)``, in parallel.

    At most ``threads`` threads; numpy releases the GIL in its BLAS calls and copies
    (one BLAS thread each here), so the chunks run in parallel; the same chunks
    whatever the thread count. ``last_first`` starts with the last chunk (for tasks
    whose cost grows along the range).
    """
    chunks = [slice(j, min(j + size, n)) for j in range(0, n, size)]
    if last_first:
        chunks.reverse()
    workers = min(_workers(threads), len(chunks))
    if workers <= 1:
        for c in chunks:
            task(c)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers) as pool:
        for _ in pool.map(task, chunks):
            pass


#: columns per task of the symmetric products (smaller: their costs grow along the range)
_SYM_CHUNK = 16


def _sym_gram(A: np.ndarray, B: np.ndarray, threads: int | None) -> np.ndarray:
    """``Aᵀ B`` for (n, m) blocks whose product is symmetric (``B = S A``, S symmetric).

    Only the upper triangle is multiplied (column chunks of B against the columns of
    A up to the chunk's end, half the work of the full product); the lower triangle
    is its mirror, so the result is exactly symmetric.
    """
    m = B.shape[1]
    out = np.empty((m, m))

    def task(c: slice) -> None:
        out[: c.stop, c] = A[:, : c.stop].T @ B[:, c]

    _in_chunks(threads, m, task, _SYM_CHUNK, last_first=True)
    lower = np.tril_indices(m, -1)
    out[lower] = out.T[lower]
    return out


def _combine(Y: np.ndarray, C: np.ndarray, out: np.ndarray, threads: int | None) -> None:
    """``out = Y C`` for a tall Fortran-ordered ``Y`` (n, m) and a small ``C`` (m, r)."""

    def task(c: slice) -> None:
        np.matmul(Y, C[:, c], out=out[:, c])

    _in_chunks(threads, C.shape[1], task)


class _Blocks:
    """The n x width Fortran-ordered blocks of one level, allocated once.

    Fresh blocks of this size (126 MiB at 100k vertices, 630 MiB at 500k) cost more
    to page in than the arithmetic done on them, so the iteration reuses five.
    """

    def __init__(self, n: int, width: int, threads: int | None) -> None:
        self._bufs = [np.empty((n, width), order="F") for _ in range(5)]
        #: thread budget of the sparse products on these blocks
        self.threads = threads

    def __getitem__(self, i: int) -> np.ndarray:
        return self._bufs[i]

    def view(self, i: int, m: int) -> np.ndarray:
        """The first ``m`` columns of block ``i`` (contiguous)."""
        return self._bufs[i][:, :m]


# roles of the blocks: the basis X, the filtered block Y, three temporaries
_X, _Y, _T0, _T1, _T2 = range(5)


def _rayleigh_ritz(
    L: sp.spmatrix, M: sp.spmatrix, Y: np.ndarray, blocks: _Blocks
) -> tuple[np.ndarray, np.ndarray]:
    """Ritz pairs of ``(L, M)`` on span(Y), ascending, M-orthonormal.

    Dependent columns are dropped. The Ritz vectors are written into block ``_X``
    (Y must not live there).
    """
    m = Y.shape[1]
    G = _sym_gram(Y, _spmm(M, Y, blocks.view(_T0, m), blocks.threads), blocks.threads)
    d = 1.0 / np.sqrt(np.maximum(np.diag(G), np.finfo(float).tiny))
    w, U = np.linalg.eigh(d[:, None] * G * d[None, :])
    keep = w > 1e-12 * w[-1]
    W = (d[:, None] * U[:, keep]) / np.sqrt(w[keep])  # Y W is M-orthonormal
    K = _sym_gram(Y, _spmm(L, Y, blocks.view(_T0, m), blocks.threads), blocks.threads)
    K = W.T @ K @ W
    theta, Z = np.linalg.eigh((K + K.T) / 2)
    X = blocks.view(_X, Z.shape[1])
    _combine(Y, W @ Z, X, blocks.threads)
    return theta, X


def _filter(
    fac, M: sp.spmatrix, X: np.ndarray, cut: float, sigma: float, degree: int, blocks: _Blocks
) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Chebyshev filter ``T_d`` of ``(L − σM)⁻¹M`` damping its spectrum in [0, 1/(cut − σ)].

    ``X`` is read only; the result is one of the temporary blocks.
    """
    c = 0.5 / (cut - sigma)  # centre and half-width of the damped interval
    m = X.shape[1]
    free = [blocks.view(_T2, m), blocks.view(_T1, m), blocks.view(_T0, m)]

    def step(Y1: np.ndarray, Y0: np.ndarray | None, alpha: float, beta: float) -> np.ndarray:
        """``alpha (L − σM)⁻¹ M Y1 + beta Y1 − Y0`` into a free block."""
        out = free.pop()
        if diagonal is not None:  # fused in the Rust core: scale, solve, combine
            fac.step(diagonal, Y1, Y0, out, alpha, beta, -1.0)
            return out
        fac.solve(_spmm(M, Y1, out, blocks.threads))
        out *= alpha
        out += beta * Y1
        if Y0 is not None:
            out -= Y0
        return out

    diagonal = _diagonal(M)
    # e = c: T_1(x) = x / c - 1, T_{j+1} = 2 (x / c - 1) T_j - T_{j-1}
    Y0, Y1 = X, step(X, None, 1.0 / c, -1.0)
    for _ in range(degree - 1):
        Z = step(Y1, Y0, 2.0 / c, -2.0)
        if Y0 is not X:
            free.append(Y0)
        Y0, Y1 = Y1, Z
    Y1 /= np.sqrt(np.einsum("ij,ij->j", Y1, Y1))
    return Y1


def _error_estimate(
    L: sp.spmatrix,
    mass: np.ndarray,
    theta: np.ndarray,
    X: np.ndarray,
    k: int,
    lam1: float,
    blocks: _Blocks,
) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (Kato–Temple relative eigenvalue error estimate, relative residual), (k,) each."""
    R = _spmm(L, X[:, :k], blocks.view(_T0, k), blocks.threads)
    T = blocks.view(_T1, k)
    np.multiply(mass[:, None], X[:, :k], out=T)
    T *= theta[:k]
    R -= T
    np.divide(R, mass[:, None], out=T)
    r = np.sqrt(np.einsum("ij,ij->j", R, T))
    scale = np.maximum(theta[:k], lam1)
    gap = np.maximum(theta[-1] - theta[:k], 1e-300)
    return r * r / (gap * scale), r / scale


def _next_degree(degree: int, before: float, after: float, tol: float) -> int:
    """Chebyshev degree of the next step: what the last step's rate predicts is enough.

    The last step of ``degree`` solves took the error estimate from ``before`` to
    ``after``; at that rate per solve, the next step aims at half the tolerance.  It is
    never more than ``_DEGREE`` (a step that falls short is followed by another one)
    and the first step of a level (no rate known yet) always uses ``_DEGREE``.
    """
    if not (np.isfinite(before) and after > 0.0 and before > after):
        return _DEGREE
    rate = (before / after) ** (1.0 / degree)
    need = np.log(after / (0.5 * tol)) / np.log(rate)
    return int(min(_DEGREE, max(1, np.ceil(need))))


@_without_huge_pages
def fast_eigensolve(
    L: sp.spmatrix,
    mass: np.ndarray,
    k: int,
    *,
    seed: int = 0,
    oversample: float = 0.5,
    tol: float | None = None,
    max_steps: int | None = None,
    coarse_min: int | None = None,
    threads: int | None = None,
) -> FastSpectrum:
    """The ``k`` smallest pairs of ``L φ = λ diag(mass) φ``; see the module docstring.

    Parameters
    ----------
    L : (n, n) sparse float64
        Symmetric positive semi-definite stiffness matrix (no empty rows).
    mass : (n,) float64
        Positive lumped masses.
    k : int
        Number of pairs.
    oversample : float
        The block holds ``p = k + max(10, oversample · k)`` vectors.
    tol : float, optional
        Bound on the estimated relative eigenvalue error of every returned pair
        (default 2e-4).
    max_steps : int, optional
        Rayleigh–Ritz steps allowed on the finest level (default 4).
    coarse_min : int, optional
        Levels up to this many unknowns are solved densely (default 600).
    threads : int, optional
        Threads of the block solves (the Rust core's pool; None: all cores). The
        result does not depend on it.

    Returns
    -------
    FastSpectrum

    Raises
    ------
    NotConverged
        When the residual test fails after ``max_steps`` steps, or a
        factorisation fails.

    Notes
    -----
    The unknowns are first put in reverse Cuthill–McKee order (neighbours of the
    mesh near each other in memory), the eigenvectors returned in the caller's order.
    The sparse products, the aggregation and the factor's permutations read the
    blocks row by row through the graph: on a randomly numbered 500k-vertex mesh
    the solve took 38.0 s in the given order and 25.3 s after it (0.24 s).
    """
    t_start = time.perf_counter()
    tol = _TOL if tol is None else tol
    max_steps = _MAX_STEPS if max_steps is None else max_steps
    coarse_min = _COARSE_MIN if coarse_min is None else coarse_min
    order, L = _local_order(L)
    mass = np.asarray(mass, dtype=np.float64)[order]

    def result(evals: np.ndarray, X: np.ndarray, est: float, steps: int) -> FastSpectrum:
        """The pairs, the eigenvectors back in the caller's numbering."""
        global last_result
        evecs = np.empty(X[:, :k].shape)
        evecs[order] = X[:, :k]
        levs = tuple(lv[0].shape[0] for lv in levels)
        last_result = FastSpectrum(evals[:k].copy(), evecs, est, steps, levs)
        return last_result

    n = L.shape[0]
    p = min(n - 1, k + max(10, int(oversample * k)))
    # the hierarchy, finest first
    levels: list[tuple[sp.csr_matrix, sp.spmatrix]] = [(L, sp.diags(mass))]
    prolong: list[sp.csr_matrix] = []
    limit = max(coarse_min, _COARSE_PER_PAIR * p)
    while levels[-1][0].shape[0] > limit:
        Ll, Ml = levels[-1]
        P = _prolongator(Ll, np.asarray(Ml.sum(axis=1)).ravel())
        if P.shape[1] >= 0.7 * Ll.shape[0] or P.shape[1] < _COARSE_SMALLEST:
            break  # aggregation stalls (many tiny components), or too few unknowns left
        if P.shape[1] < 2 * p and Ll.shape[0] <= _DENSE_MAX:
            break  # a level this small is a poor start; this one is still cheap to solve
        prolong.append(P)
        levels.append((sp.csr_matrix(P.T @ Ll @ P), sp.csr_matrix(P.T @ Ml @ P)))
    Lc, Mc = levels[-1]
    pc = min(p, Lc.shape[0] - 1)
    try:
        theta, X = scipy.linalg.eigh(Lc.toarray(), Mc.toarray(), subset_by_index=(0, pc - 1))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise NotConverged(f"coarse level: {exc}") from None
    if not prolong:  # small enough for the dense solve: exact
        return result(theta, X, 0.0, 0)
    # shift: far enough below 0 that the zero eigenvalues do not swamp the filter
    scale = float(theta[min(pc - 1, k - 1)])
    sigma = -max(scale, 1e-12) / 100.0
    rng = np.random.default_rng(seed)
    steps = 0
    est = np.inf
    for lev in range(len(prolong) - 1, -1, -1):
        Ll, Ml = levels[lev]
        nl = Ll.shape[0]
        finest = lev == 0
        want = min(nl - 1, p + (_N_RANDOM if finest else 0))
        m = X.shape[1]
        blocks = _Blocks(nl, max(m, want), threads)
        _spmm(prolong[lev], X, blocks.view(_X, m), threads)
        if m < want:  # a coarse level with fewer unknowns than p; the safeguard
            blocks[_X][:, m:want] = rng.standard_normal((nl, want - m))
        X = blocks.view(_X, max(m, want))
        lumped = np.asarray(Ml.sum(axis=1)).ravel()
        if _DEBUG:
            print(f"level {lev} start t {time.perf_counter() - t_start:.2f}s", flush=True)
        try:
            fac = _cholesky(Ll - sigma * Ml, threads)
        except (RuntimeError, ValueError) as exc:
            raise NotConverged(f"factorisation of level {lev}: {exc}") from None
        if _DEBUG:
            print(f"level {lev} factored t {time.perf_counter() - t_start:.2f}s", flush=True)
        locked = 0
        degree, last_est = _DEGREE, np.inf
        for step in range(max_steps if finest else _MAX_STEPS_COARSE):
            # damp everything above the Ritz value half way between k and p (Weyl's law,
            # λ_j ∝ j on a surface, where fewer Ritz values are known)
            j = (k + p) // 2
            cut = float(theta[j]) if theta.shape[0] > j else float(theta[-1]) * j / theta.shape[0]
            # pairs that passed the test with a margin are kept as they are (locked)
            Y = blocks.view(_Y, X.shape[1])
            Y[:, :locked] = X[:, :locked]
            Y[:, locked:] = _filter(fac, Ml, X[:, locked:], cut, sigma, degree, blocks)
            theta, X = _rayleigh_ritz(Ll, Ml, Y, blocks)
            if X.shape[1] < want:  # dependent columns were dropped: fresh random ones
                m = X.shape[1]
                X = blocks.view(_X, want)
                X[:, m:] = rng.standard_normal((nl, want - m))
            if finest:
                steps += 1
            if theta.shape[0] < k:
                continue
            # the first non-zero Ritz value scales the test of the zero eigenvalues
            first = min(int(np.searchsorted(theta, 1e-8 * theta[k - 1], "right")), len(theta) - 1)
            lam1 = max(float(theta[first]), 1e-300)
            ests, rels = _error_estimate(Ll, lumped, theta[:p], X[:, :p], k, lam1, blocks)
            est, rel = float(ests.max()), float(rels.max())
            X, theta = X[:, :p], theta[:p]
            bad = (ests > _LOCK * tol) | (rels > _LOCK * _TOL_RESIDUAL)
            locked = int(np.argmax(bad)) if bad.any() else k
            if _DEBUG:
                print(
                    f"level {lev} n={nl} step {step} degree {degree} est {est:.2e} rel {rel:.2e} "
                    f"locked {locked} t {time.perf_counter() - t_start:.2f}s",
                    flush=True,
                )
            loose = 1.0 if finest else _COARSE_LOOSE  # coarse levels only prepare a start
            if est <= loose * tol and rel <= loose * _TOL_RESIDUAL:
                break
            degree, last_est = _next_degree(degree, last_est, est, loose * tol), est
        else:
            if finest:
                break
            continue
        if finest:
            return result(theta, X, est, steps)
    raise NotConverged(
        f"after {steps} Rayleigh-Ritz steps the estimated eigenvalue error is {est:.2g} "
        f"(tolerance {tol:g})"
    )


def heat_kernel_deviation(
    exact: tuple[np.ndarray, np.ndarray],
    approx: tuple[np.ndarray, np.ndarray],
    points: np.ndarray,
    n_times: int = 16,
) -> float:
    """Largest deviation of the heat kernel map ``t_j k_{t_j}(p, ·)`` between two spectra.

    For each ``p`` in ``points`` and the default times of the exact spectrum
    (``geomspace(4 ln10 / λ_k, 4 ln10 / λ_1, n_times)``): ``max |H_approx − H_exact|``
    over vertices and times, relative to ``max |H_exact|``; the largest over ``points``.
    ``exact`` and ``approx`` are ``(evals (k,), evecs (n, k))``.
    """
    we, Xe = np.clip(exact[0], 0.0, None), exact[1]
    wa, Xa = np.clip(approx[0], 0.0, None), approx[1]
    nonzero = we[we > 1e-8 * max(float(we[-1]), 1.0)]
    t = np.geomspace(4 * np.log(10) / we[-1], 4 * np.log(10) / nonzero[0], n_times)
    worst = 0.0
    for p in np.asarray(points).reshape(-1):
        He = (Xe * Xe[p]) @ np.exp(-np.outer(we, t)) * t
        Ha = (Xa * Xa[p]) @ np.exp(-np.outer(wa, t)) * t
        worst = max(worst, float(np.abs(Ha - He).max() / np.abs(He).max()))
    return worst
