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

import os
from dataclasses import dataclass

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


def _cholesky(A: sp.spmatrix):  # type: ignore[no-untyped-def]
    import cholespy  # type: ignore[import-untyped,unused-ignore]

    A = sp.coo_matrix(A)
    return cholespy.CholeskySolverD(
        A.shape[0],
        A.row.astype(np.int32),
        A.col.astype(np.int32),
        np.ascontiguousarray(A.data, dtype=np.float64),
        cholespy.MatrixType.COO,
    )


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


def _rayleigh_ritz(L: sp.spmatrix, M: sp.spmatrix, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ritz pairs of ``(L, M)`` on span(Y), ascending, M-orthonormal; dependent columns dropped."""
    MY = M @ Y
    G = Y.T @ MY
    G = (G + G.T) / 2
    d = 1.0 / np.sqrt(np.maximum(np.diag(G), np.finfo(float).tiny))
    w, U = np.linalg.eigh(d[:, None] * G * d[None, :])
    keep = w > 1e-12 * w[-1]
    W = (d[:, None] * U[:, keep]) / np.sqrt(w[keep])  # Y W is M-orthonormal
    K = Y.T @ (L @ Y)
    K = W.T @ ((K + K.T) / 2) @ W
    theta, Z = np.linalg.eigh((K + K.T) / 2)
    return theta, Y @ (W @ Z)


def _filter(
    fac, M: sp.spmatrix, X: np.ndarray, cut: float, sigma: float, degree: int
) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Chebyshev filter ``T_d`` of ``(L − σM)⁻¹M`` damping its spectrum in [0, 1/(cut − σ)]."""
    c = 0.5 / (cut - sigma)  # centre and half-width of the damped interval

    def op(Y: np.ndarray) -> np.ndarray:
        B = np.ascontiguousarray(M @ Y)
        out = np.empty_like(B)
        fac.solve(B, out)
        return out

    # e = c: T_1(x) = x / c - 1, T_{j+1} = 2 (x / c - 1) T_j - T_{j-1}; in place (n x p
    # arrays are the memory of the solve: 600 MiB each at 500k vertices, k = 100)
    Y0, Y1 = X, op(X)
    Y1 *= 1.0 / c
    Y1 -= X
    for _ in range(degree - 1):
        Z = op(Y1)
        Z *= 2.0 / c
        Z -= Y1
        Z -= Y1
        Z -= Y0
        Y0, Y1 = Y1, Z
    Y1 /= np.linalg.norm(Y1, axis=0)
    return Y1


def _error_estimate(
    L: sp.spmatrix, mass: np.ndarray, theta: np.ndarray, X: np.ndarray, k: int, lam1: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (Kato–Temple relative eigenvalue error estimate, relative residual), (k,) each."""
    R = L @ X[:, :k] - (mass[:, None] * X[:, :k]) * theta[:k]
    r = np.sqrt(np.einsum("ij,ij->j", R, R / mass[:, None]))
    scale = np.maximum(theta[:k], lam1)
    gap = np.maximum(theta[-1] - theta[:k], 1e-300)
    return r * r / (gap * scale), r / scale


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

    Returns
    -------
    FastSpectrum

    Raises
    ------
    NotConverged
        When the residual test fails after ``max_steps`` steps, or a
        factorisation fails.
    """
    tol = _TOL if tol is None else tol
    max_steps = _MAX_STEPS if max_steps is None else max_steps
    coarse_min = _COARSE_MIN if coarse_min is None else coarse_min
    L = sp.csr_matrix(L, dtype=np.float64)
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
        return FastSpectrum(theta[:k].copy(), np.ascontiguousarray(X[:, :k]), 0.0, 0, (n,))
    # shift: far enough below 0 that the zero eigenvalues do not swamp the filter
    scale = float(theta[min(pc - 1, k - 1)])
    sigma = -max(scale, 1e-12) / 100.0
    rng = np.random.default_rng(seed)
    steps = 0
    est = np.inf
    for lev in range(len(prolong) - 1, -1, -1):
        X = prolong[lev] @ X
        Ll, Ml = levels[lev]
        nl = Ll.shape[0]
        finest = lev == 0
        want = min(nl - 1, p + (_N_RANDOM if finest else 0))
        if X.shape[1] < want:  # a coarse level with fewer unknowns than p; the safeguard
            X = np.hstack([X, rng.standard_normal((nl, want - X.shape[1]))])
        lumped = np.asarray(Ml.sum(axis=1)).ravel()
        try:
            fac = _cholesky(Ll - sigma * Ml)
        except (RuntimeError, ValueError) as exc:
            raise NotConverged(f"factorisation of level {lev}: {exc}") from None
        locked = 0
        for step in range(max_steps if finest else _MAX_STEPS_COARSE):
            # damp everything above the Ritz value half way between k and p (Weyl's law,
            # λ_j ∝ j on a surface, where fewer Ritz values are known)
            j = (k + p) // 2
            cut = float(theta[j]) if theta.shape[0] > j else float(theta[-1]) * j / theta.shape[0]
            # pairs that passed the test with a margin are kept as they are (locked)
            Y = X.copy()
            Y[:, locked:] = _filter(fac, Ml, X[:, locked:], cut, sigma, _DEGREE)
            theta, X = _rayleigh_ritz(Ll, Ml, Y)
            if X.shape[1] < want:  # dependent columns were dropped: fresh random ones
                X = np.hstack([X, rng.standard_normal((nl, want - X.shape[1]))])
            if finest:
                steps += 1
            if theta.shape[0] < k:
                continue
            # the first non-zero Ritz value scales the test of the zero eigenvalues
            first = min(int(np.searchsorted(theta, 1e-8 * theta[k - 1], "right")), len(theta) - 1)
            lam1 = max(float(theta[first]), 1e-300)
            ests, rels = _error_estimate(Ll, lumped, theta[:p], X[:, :p], k, lam1)
            est, rel = float(ests.max()), float(rels.max())
            X, theta = X[:, :p], theta[:p]
            bad = (ests > _LOCK * tol) | (rels > _LOCK * _TOL_RESIDUAL)
            locked = int(np.argmax(bad)) if bad.any() else k
            if _DEBUG:
                print(
                    f"level {lev} n={nl} step {step} est {est:.2e} rel {rel:.2e} locked {locked}",
                    flush=True,
                )
            loose = 1.0 if finest else _COARSE_LOOSE  # coarse levels only prepare a start
            if est <= loose * tol and rel <= loose * _TOL_RESIDUAL:
                break
        else:
            if finest:
                break
            continue
        if finest:
            global last_result
            last_result = FastSpectrum(
                theta[:k].copy(),
                np.ascontiguousarray(X[:, :k]),
                est,
                steps,
                tuple(lv[0].shape[0] for lv in levels),
            )
            return last_result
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
