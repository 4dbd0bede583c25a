"""The fast eigensolver against the exact shift-invert solve (the oracle).

On every kind of mesh it must either meet the tolerances (eigenvalues within
1e-3 relative, heat kernel map within 1e-3 of its maximum) or detect that it did
not and fall back to the exact solve with a ShapeWarning.  The meshes are small
(1-3k vertices) with ``coarse_min`` lowered so that the multilevel path runs.
"""

from __future__ import annotations

import warnings

import hkmatch
import numpy as np
import pytest
import trimesh
from hkmatch import _eigen
from hkmatch.shape import ShapeWarning

K = 30
TOL = 1e-3


@pytest.fixture(autouse=True)
def _small_levels(monkeypatch):
    # test meshes are a few thousand vertices: let the hierarchy have two levels
    monkeypatch.setattr(_eigen, "_COARSE_MIN", 200)
    monkeypatch.setattr(hkmatch.shape, "_FAST_MIN", 500)


def _grid(nx: int, ny: int, jitter: float = 0.0, seed: int = 0):
    x, y = np.meshgrid(np.linspace(0, 1.5, nx), np.linspace(0, 1, ny))
    rng = np.random.default_rng(seed)
    V = np.c_[x.ravel(), y.ravel(), 0.1 * np.sin(3 * x.ravel()) * np.cos(2 * y.ravel())]
    V[:, :2] += jitter * rng.standard_normal((V.shape[0], 2)) / nx
    ids = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
    F = np.r_[np.c_[a.ravel(), b.ravel(), d.ravel()], np.c_[a.ravel(), d.ravel(), c.ravel()]]
    return V, F


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=4)  # 2562 vertices, eigenvalues 3, 5, 7, ... fold
    return np.asarray(m.vertices), np.asarray(m.faces)


def _two_components():
    m1 = trimesh.creation.icosphere(subdivisions=4)
    m2 = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    V = np.r_[np.asarray(m1.vertices), np.asarray(m2.vertices) + [3.0, 0, 0]]
    F = np.r_[np.asarray(m1.faces), np.asarray(m2.faces) + len(m1.vertices)]
    return V, F


def _needles():
    # a grid whose every 7th vertex is pushed almost onto a neighbouring edge
    V, F = _grid(50, 40)
    h = 1.5 / 49
    V[::7, 0] += 0.49 * h
    return V, F


MESHES = {
    "sphere (repeated eigenvalues)": _sphere,
    "open grid (boundary)": lambda: _grid(60, 40, jitter=0.1),
    "two components": _two_components,
    "near-degenerate triangles": _needles,
}


def _check(shape: hkmatch.Shape) -> tuple[hkmatch.Spectrum, hkmatch.Spectrum, list]:
    exact = shape.spectrum(K, solver="exact")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fast = shape.spectrum(K, solver="fast")
    rel = np.abs(fast.evals - exact.evals)[exact.n_zero :] / exact.evals[exact.n_zero :]
    assert rel.max() <= TOL, rel.max()
    assert np.abs(fast.evals[: exact.n_zero]).max() <= 1e-8 * exact.evals[-1]
    assert fast.n_zero == exact.n_zero
    pts = np.random.default_rng(0).choice(np.flatnonzero(shape.referenced), 4, replace=False)
    dev = _eigen.heat_kernel_deviation((exact.evals, exact.evecs), (fast.evals, fast.evecs), pts)
    assert dev <= TOL, dev
    # M-orthonormal
    mass = shape.laplacian()[1].diagonal()
    gram = fast.evecs.T @ (mass[:, None] * fast.evecs)
    np.testing.assert_allclose(gram, np.eye(K), atol=1e-8)
    return exact, fast, [w for w in caught if issubclass(w.category, ShapeWarning)]


@pytest.mark.parametrize("kind", list(MESHES))
def test_fast_meets_tolerances_or_falls_back(kind):
    V, F = MESHES[kind]()
    shape = hkmatch.Shape(V, F, min_component_area=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShapeWarning)  # components, boundaries: expected
        shape.laplacian()
        exact, fast, caught = _check(shape)
    fallback = [w for w in caught if "falling back" in str(w.message)]
    if fallback:  # the exact solve ran: identical to the oracle
        np.testing.assert_array_equal(fast.evals, exact.evals)
    else:  # the fast path ran and passed its own residual test
        assert not np.array_equal(fast.evals, exact.evals)


@pytest.mark.parametrize("kind", list(MESHES))
def test_fast_path_converges_on_its_own(kind):
    """The multilevel path itself (no fallback) reaches the tolerance on these meshes."""
    V, F = MESHES[kind]()
    shape = hkmatch.Shape(V, F, min_component_area=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShapeWarning)
        L, M = shape.laplacian()
    act = np.flatnonzero(shape._active)
    res = _eigen.fast_eigensolve(L[act][:, act], M.diagonal()[act], K)
    assert len(res.levels) >= 2, res.levels  # the hierarchy was used
    assert res.error_estimate <= 2e-4
    assert res.evals.shape == (K,) and res.evecs.shape == (len(act), K)


def test_fast_path_returns_vectors_in_the_callers_numbering():
    """The solver works in its own (bandwidth-reducing) order; the caller's numbering,
    here a random one, only moves the rows of the result."""
    V, F = _grid(60, 40, jitter=0.1)
    L, M = hkmatch.Shape(V, F).laplacian()
    m = M.diagonal()
    perm = np.random.default_rng(5).permutation(L.shape[0])
    a = _eigen.fast_eigensolve(L, m, K)
    b = _eigen.fast_eigensolve(L[perm][:, perm], m[perm], K)
    np.testing.assert_allclose(b.evals[1:], a.evals[1:], rtol=TOL)
    pts = np.array([3, 700, 1500])
    dev = _eigen.heat_kernel_deviation((a.evals, a.evecs[perm]), (b.evals, b.evecs), pts)
    assert dev <= TOL, dev
    # an eigenvector of the permuted problem, in its numbering
    r = L[perm][:, perm] @ b.evecs[:, 5] - b.evals[5] * m[perm] * b.evecs[:, 5]
    assert np.linalg.norm(r) <= 1e-2 * b.evals[5] * np.linalg.norm(m[perm] * b.evecs[:, 5])


def test_repeated_eigenvalues_of_the_sphere_are_resolved():
    shape = hkmatch.Shape(*_sphere())
    exact, fast, _ = _check(shape)
    # l = 1, 2, 3 multiplicities 3, 5, 7 follow the constant
    lam = fast.evals
    for lo, hi in ((1, 4), (4, 9), (9, 16)):
        assert np.ptp(lam[lo:hi]) / lam[lo] < 5e-3
    assert lam[4] / lam[3] > 2.5


def test_fallback_warns_and_returns_the_exact_spectrum(monkeypatch):
    V, F = _grid(60, 40)
    shape = hkmatch.Shape(V, F)
    exact = shape.spectrum(K, solver="exact")
    monkeypatch.setattr(_eigen, "_TOL", 1e-30)  # unreachable: the residual test must fail
    with pytest.warns(ShapeWarning, match="fast eigensolver did not reach its tolerance"):
        fast = shape.spectrum(K, solver="fast")
    np.testing.assert_array_equal(fast.evals, exact.evals)


def test_not_converged_is_raised_by_the_residual_test():
    V, F = _grid(60, 40)
    shape = hkmatch.Shape(V, F)
    L, M = shape.laplacian()
    with pytest.raises(
        _eigen.NotConverged, match=r"estimated eigenvalue error is .* \(tolerance 1e-30\)"
    ):
        _eigen.fast_eigensolve(L, M.diagonal(), K, tol=1e-30, max_steps=1)


def test_cache_keeps_solvers_apart(tmp_path):
    V, F = _grid(60, 40)
    a = hkmatch.Shape(V, F, cache_dir=tmp_path)
    exact = a.spectrum(K, solver="exact")
    fast = a.spectrum(K, solver="fast")
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 2, files
    b = hkmatch.Shape(V, F, cache_dir=tmp_path)  # a fresh shape reads each from its own file
    np.testing.assert_array_equal(b.spectrum(K, solver="exact").evals, exact.evals)
    np.testing.assert_array_equal(b.spectrum(K, solver="fast").evals, fast.evals)
    assert not np.array_equal(exact.evals, fast.evals)


def test_solver_is_validated():
    V, F = _grid(20, 20)
    with pytest.raises(hkmatch.InputError, match="`solver` must be one of 'auto', 'fast', 'exact'"):
        hkmatch.Shape(V, F).spectrum(10, solver="lanczos")
    with pytest.raises(hkmatch.InputError, match="`eigensolver` must be one of"):
        hkmatch.Shape(V, F, eigensolver="magic")


def test_auto_uses_exact_on_small_meshes(monkeypatch):
    V, F = _grid(20, 20)
    monkeypatch.setattr(hkmatch.shape, "_FAST_MIN", 10_000)
    assert hkmatch.Shape(V, F)._resolve_solver(None) == "exact"
    monkeypatch.setenv("HKMATCH_EIGENSOLVER", "fast")
    assert hkmatch.Shape(V, F)._resolve_solver(None) == "fast"
    assert hkmatch.Shape(V, F, eigensolver="exact")._resolve_solver(None) == "exact"


# -- the Rust core's sparse Cholesky and block products (fast paths; scipy is the oracle)
def _spd(n: int = 400, seed: int = 0):
    import scipy.sparse as sp

    V, F = _grid(20, n // 20, jitter=0.2, seed=seed)
    L, M = hkmatch.Shape(V, F).laplacian()
    return sp.csc_matrix(L + 0.05 * M), M.diagonal().copy()


def _factor(A, ordering="auto"):
    from hkmatch import _core

    return _core.Cholesky(
        A.indptr.astype(np.int64), A.indices.astype(np.int64), A.data, ordering=ordering
    )


@pytest.mark.parametrize("ordering", ["amd", "nested-dissection"])
def test_cholesky_block_solve_matches_scipy_for_any_thread_count(ordering):
    import scipy.sparse.linalg as spla

    A, _ = _spd()
    f = _factor(A, ordering)
    B = np.asfortranarray(np.random.default_rng(0).standard_normal((A.shape[0], 97)))
    want = spla.spsolve(A, B)
    got = {}
    for threads in (1, 3):
        X = B.copy(order="F")
        f.solve_in_place(X.T, threads=threads)
        got[threads] = X
        np.testing.assert_allclose(X, want, rtol=0, atol=1e-10 * np.abs(want).max())
    assert got[1].tobytes() == got[3].tobytes()
    assert f.n == A.shape[0] and f.factor_len >= A.nnz // 2


def test_nested_dissection_reduces_fill_like_minimum_degree():
    import scipy.sparse as sp

    # on a 100 x 100 grid the natural (banded) order stores about 100 values per
    # unknown; both fill-reducing orders store a small fraction of that
    V, F = _grid(100, 100, jitter=0.2)
    L, M = hkmatch.Shape(V, F).laplacian()
    A = sp.csc_matrix(L + 0.05 * M)
    fill = {o: _factor(A, o).factor_len for o in ("amd", "nested-dissection")}
    assert fill["nested-dissection"] < 1.15 * fill["amd"], fill
    assert fill["amd"] < 30 * A.shape[0], fill
    # below 30,000 unknowns "auto" is minimum degree
    assert _factor(A).factor_len == fill["amd"]


def test_symmetric_gram_is_the_full_product():
    rng = np.random.default_rng(3)
    Y = np.asfortranarray(rng.standard_normal((500, 45)))
    S = rng.standard_normal((500, 500))
    Z = np.asfortranarray((S + S.T) @ Y)
    want = Y.T @ Z
    for threads in (1, 2):
        got = _eigen._sym_gram(Y, Z, threads)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
        np.testing.assert_array_equal(got, got.T)


def test_fused_filter_step_and_sparse_product_match_numpy():
    import scipy.sparse.linalg as spla
    from hkmatch import _core

    A, mass = _spd(seed=1)
    f = _factor(A)
    rng = np.random.default_rng(1)
    Y1 = np.asfortranarray(rng.standard_normal((A.shape[0], 45)))
    Y0 = np.asfortranarray(rng.standard_normal((A.shape[0], 45)))
    out = np.empty_like(Y1, order="F")
    f.filter_step(mass, Y1.T, Y0.T, out.T, 2.5, -2.0, -1.0)
    want = 2.5 * spla.spsolve(A, mass[:, None] * Y1) - 2.0 * Y1 - Y0
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-10 * np.abs(want).max())
    f.filter_step(mass, Y1.T, None, out.T, 1.0, -1.0, 0.0)
    np.testing.assert_allclose(out, spla.spsolve(A, mass[:, None] * Y1) - Y1, atol=1e-10)
    # the sparse product of the Rayleigh-Ritz step
    C = A.tocsr()
    P = np.empty_like(Y1, order="F")
    _core.csr_matmul(
        C.indptr.astype(np.int64), C.indices.astype(np.int64), C.data, C.shape[1], Y1.T, P.T
    )
    np.testing.assert_allclose(P, C @ Y1, rtol=0, atol=1e-12 * np.abs(C @ Y1).max())
    np.testing.assert_array_equal(_eigen._spmm(C, Y1), P)


def test_cholesky_rejects_bad_input_with_messages():
    import scipy.sparse as sp

    A, _ = _spd()
    with pytest.raises(ValueError, match="not positive definite"):
        _factor(sp.csc_matrix(A - 10.0 * sp.identity(A.shape[0])))
    with pytest.raises(ValueError, match="strictly increasing"):
        from hkmatch import _core

        idx = A.indices.astype(np.int64).copy()
        idx[[0, 1]] = idx[[1, 0]]
        _core.Cholesky(A.indptr.astype(np.int64), idx, A.data)
    bad = A.copy()
    bad.data[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        _factor(bad)
    with pytest.raises(ValueError, match="`ordering` must be"):
        _factor(A, "metis")
    f = _factor(A)
    with pytest.raises(ValueError, match=rf"shape \(r, {A.shape[0]}\)"):
        f.solve_in_place(np.zeros((A.shape[0], 3)))  # not transposed
    with pytest.raises(ValueError, match="writeable C-contiguous"):
        f.solve_in_place(np.zeros((3, A.shape[0]), order="F"))
    with pytest.raises(ValueError, match="threads"):
        f.solve_in_place(np.zeros((3, A.shape[0])), threads=0)


def test_fast_solver_leaves_numpys_huge_page_setting_as_it_was():
    try:
        from numpy._core import multiarray as ma
    except ImportError:  # numpy < 2
        from numpy.core import multiarray as ma
    before = ma._get_madvise_hugepage()
    seen = []
    real = _eigen._rayleigh_ritz

    def spy(*args):
        seen.append(ma._get_madvise_hugepage())
        return real(*args)

    V, F = _grid(50, 40)
    L, M = hkmatch.Shape(V, F).laplacian()
    _eigen._rayleigh_ritz, saved = spy, _eigen._rayleigh_ritz
    try:
        _eigen.fast_eigensolve(L, M.diagonal(), K)
    finally:
        _eigen._rayleigh_ritz = saved
    assert seen and not any(seen)
    assert ma._get_madvise_hugepage() == before
