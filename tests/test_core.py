"""Oracle and error tests for the Rust core ``hkmatch._core``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import hkmatch
import numpy as np
import pytest
import scipy.sparse as sp
from hkmatch import _core
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree


def brute_linf(q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """All L∞ distances, (n, m)."""
    return np.abs(q[:, None, :] - x[None, :, :]).max(axis=2)


def check_against_scipy(q: np.ndarray, x: np.ndarray, idx: np.ndarray, dist: np.ndarray) -> None:
    ref_d, ref_i = cKDTree(x).query(q, p=np.inf)
    np.testing.assert_array_equal(dist, ref_d)
    full = brute_linf(q, x)
    tied = full == full.min(axis=1, keepdims=True)
    lowest = tied.argmax(axis=1)
    np.testing.assert_array_equal(idx, lowest)
    unique = tied.sum(axis=1) == 1
    np.testing.assert_array_equal(idx[unique], ref_i[unique])


@pytest.mark.parametrize("d", [1, 3, 16, 32])
def test_linf_matches_ckdtree(d: int) -> None:
    rng = np.random.default_rng(d)
    x = rng.normal(size=(1500, d))
    q = np.concatenate([rng.normal(size=(400, d)), x[:50] + 1e-3 * rng.normal(size=(50, d))])
    idx, dist = _core.linf_nearest(q, x)
    assert idx.dtype == np.int64 and dist.dtype == np.float64
    assert idx.shape == dist.shape == (len(q),)
    check_against_scipy(q, x, idx, dist)


def test_linf_duplicates_and_ties_go_to_lowest_index() -> None:
    rng = np.random.default_rng(0)
    x = rng.integers(0, 4, size=(800, 3)).astype(np.float64)
    x[500:600] = x[:100]  # exact duplicates
    q = rng.integers(-1, 5, size=(300, 3)).astype(np.float64)
    idx, dist = _core.linf_nearest(q, x)
    check_against_scipy(q, x, idx, dist)
    # A query equal to a duplicated point finds the first copy at distance 0.
    i, dd = _core.linf_nearest(np.ascontiguousarray(x[550:551]), x)
    assert dd[0] == 0.0 and i[0] == (x == x[550]).all(axis=1).argmax()


def test_linf_weights() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(900, 4))
    q = rng.normal(size=(200, 4))
    w = np.array([0.5, 1.0, 2.0, 7.0])
    idx, dist = _core.linf_nearest(q, x, w)
    full = brute_linf(q * w, x * w)
    np.testing.assert_allclose(dist, full.min(axis=1), rtol=1e-12)
    np.testing.assert_allclose(full[np.arange(len(q)), idx], full.min(axis=1), rtol=1e-12)


def test_linf_threads_identical() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(20000, 8))
    q = rng.normal(size=(3000, 8))
    a = _core.linf_nearest(q, x, threads=1)
    b = _core.linf_nearest(q, x, threads=2)
    c = _core.linf_nearest(q, x)
    for u, v in [(a, b), (a, c)]:
        np.testing.assert_array_equal(u[0], v[0])
        np.testing.assert_array_equal(u[1], v[1])


def spectrum(rng: np.random.Generator, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A random orthonormal basis and increasing eigenvalues (first ~0)."""
    evecs = np.linalg.qr(rng.normal(size=(n, k)))[0] * np.sqrt(n)
    evals = np.concatenate([[1e-12], np.sort(rng.uniform(0.5, 40.0, size=k - 1))])
    return np.ascontiguousarray(evecs), evals


def ref_hkm(
    evecs: np.ndarray, evals: np.ndarray, t: np.ndarray, lm: np.ndarray, hks: bool
) -> np.ndarray:
    decay = t[None, :] * np.exp(-np.outer(evals, t))  # (k, T)
    blocks = [evecs @ (decay * evecs[p][:, None]) for p in lm]
    if hks:
        blocks.append((evecs**2) @ decay)
    return np.hstack(blocks)


@pytest.mark.parametrize("hks", [False, True])
def test_heat_kernel_map(hks: bool) -> None:
    rng = np.random.default_rng(3)
    evecs, evals = spectrum(rng, 700, 12)
    t = np.geomspace(0.01, 1.0, 5)
    lm = np.array([0, 699, 5], dtype=np.int64)
    got = _core.heat_kernel_map(evecs, evals, t, lm, hks=hks)
    assert got.shape == (700, 3 * 5 + (5 if hks else 0))
    np.testing.assert_allclose(got, ref_hkm(evecs, evals, t, lm, hks), rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(got, _core.heat_kernel_map(evecs, evals, t, lm, hks, threads=1))


def shapes(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    es, ls = spectrum(rng, 500, 10)
    et, lt = spectrum(rng, 450, 14)
    return es, ls, et, lt


@pytest.mark.parametrize("hks", [False, True])
def test_landmark_energies(hks: bool) -> None:
    rng = np.random.default_rng(4)
    es, ls, et, lt = shapes(rng)
    kk = 10  # min(k, k2)
    t = np.geomspace(0.02, 2.0, 4)
    cands = np.array(
        [[[0, 1], [7, 9]], [[3, 1], [7, 9]], [[5, 5], [6, 6]], [[499, 449], [0, 0]]],
        dtype=np.int64,
    )
    sample = np.arange(0, 500, 3, dtype=np.int64)
    got = _core.landmark_energies(es, ls, et, lt, t, cands, sample, hks=hks)
    want = []
    for c in cands:
        ps = ref_hkm(es[:, :kk], ls[:kk], t, c[:, 0], hks)[sample]
        pt = ref_hkm(et[:, :kk], lt[:kk], t, c[:, 1], hks)
        want.append((brute_linf(ps, pt).min(axis=1) ** 2).sum())
    np.testing.assert_allclose(got, want, rtol=1e-9)
    one = _core.landmark_energies(es, ls, et, lt, t, cands, sample, hks, threads=1)
    np.testing.assert_array_equal(got, one)
    full = _core.landmark_energies(es, ls, et, lt, t, cands[:1], None, hks)
    ps = ref_hkm(es[:, :kk], ls[:kk], t, cands[0, :, 0], hks)
    pt = ref_hkm(et[:, :kk], lt[:kk], t, cands[0, :, 1], hks)
    np.testing.assert_allclose(full, [(brute_linf(ps, pt).min(axis=1) ** 2).sum()], rtol=1e-9)


@pytest.mark.parametrize("hks", [False, True])
def test_propagate(hks: bool) -> None:
    rng = np.random.default_rng(5)
    es, ls, et, lt = shapes(rng)
    t = np.geomspace(0.02, 2.0, 4)
    lm = np.array([[0, 1], [7, 9]], dtype=np.int64)
    idx, dist = _core.propagate(es, ls, et, lt, t, lm, hks=hks)
    assert idx.shape == dist.shape == (500,)
    ps = ref_hkm(es[:, :10], ls[:10], t, lm[:, 0], hks)
    pt = ref_hkm(et[:, :10], lt[:10], t, lm[:, 1], hks)
    full = brute_linf(ps, pt)
    np.testing.assert_allclose(dist, full.min(axis=1), rtol=1e-10)
    np.testing.assert_allclose(full[np.arange(500), idx], full.min(axis=1), rtol=1e-10)
    q = np.array([4, 0, 4, 499], dtype=np.int64)
    qi, qd = _core.propagate(es, ls, et, lt, t, lm, hks, q)
    np.testing.assert_array_equal(qi, idx[q])
    np.testing.assert_allclose(qd, dist[q], rtol=1e-12)


def test_pair_geodesic_matches_scipy_dijkstra() -> None:
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosphere(subdivisions=3)
    V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    F = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    # An extra isolated triangle: unreachable from the sphere.
    V = np.vstack([V, [[5, 0, 0], [6, 0, 0], [5, 1, 0]]])
    F = np.vstack([F, [[len(V) - 3, len(V) - 2, len(V) - 1]]])
    rng = np.random.default_rng(6)
    n = len(V)
    src = np.concatenate([rng.integers(0, n, 300), np.full(50, 3)]).astype(np.int64)
    tgt = np.concatenate([rng.integers(0, n, 300), rng.integers(0, n, 50)]).astype(np.int64)
    got = _core.pair_geodesic(V, F, src, tgt)
    e = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    G = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    G = G.maximum(G.T)
    ref = dijkstra(G, directed=False, indices=np.unique(src))
    row = {s: i for i, s in enumerate(np.unique(src))}
    want = np.array([ref[row[s], t] for s, t in zip(src, tgt)])
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert np.isinf(got).any()
    np.testing.assert_array_equal(got, _core.pair_geodesic(V, F, src, tgt, threads=1))
    # the kept graph: the same bits, for any thread count, and the same checks
    g = _core.EdgeGraph(V, F)
    assert g.n_vertices == n
    np.testing.assert_array_equal(g.distances(src, tgt), got)
    rev = np.ascontiguousarray(src[::-1]), np.ascontiguousarray(tgt[::-1])
    np.testing.assert_array_equal(g.distances(*rev, threads=1), got[::-1])
    with pytest.raises(ValueError, match="`targets` must have the same length as `sources`"):
        g.distances(src, tgt[:3])
    with pytest.raises(ValueError, match="`targets` contains vertex id"):
        g.distances(np.array([0]), np.array([n]))
    with pytest.raises(ValueError, match=r"`V` must have shape \(n, 3\)"):
        _core.EdgeGraph(V[:, :2].copy(), F)
    with pytest.raises(ValueError, match="`F` contains vertex id"):
        _core.EdgeGraph(V, np.array([[0, 1, n]]))


def test_errors() -> None:
    x = np.zeros((4, 3))
    with pytest.raises(ValueError, match="`query` must be a C-contiguous float64"):
        _core.linf_nearest(x.astype(np.float32), x)
    with pytest.raises(ValueError, match="`data` must be C-contiguous"):
        _core.linf_nearest(x, np.zeros((4, 6))[:, ::2])
    with pytest.raises(ValueError, match="`query` must be finite"):
        _core.linf_nearest(np.array([[0.0, np.nan, 0.0]]), x)
    with pytest.raises(ValueError, match="`data` must be finite"):
        _core.linf_nearest(x, np.array([[0.0, np.inf, 0.0]]))
    with pytest.raises(ValueError, match="`data` must have as many columns as `query`"):
        _core.linf_nearest(x, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="`data` is empty"):
        _core.linf_nearest(x, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="`query` is empty"):
        _core.linf_nearest(np.zeros((0, 3)), x)
    with pytest.raises(ValueError, match=r"`weights` must be positive and finite, but w"):
        _core.linf_nearest(x, x, np.array([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="`threads` must be None or an integer >= 1, got 0"):
        _core.linf_nearest(x, x, threads=0)
    with pytest.raises(ValueError, match="`query` must be a C-contiguous float64 numpy array"):
        _core.linf_nearest([[0.0, 0.0, 0.0]], x)  # type: ignore[arg-type]

    rng = np.random.default_rng(7)
    es, ls = spectrum(rng, 400, 6)
    t = np.array([0.1, 1.0])
    with pytest.raises(
        ValueError, match="`landmarks` contains vertex id 500 but the shape has 400 vertices"
    ):
        _core.heat_kernel_map(es, ls, t, np.array([500]))
    with pytest.raises(ValueError, match="`landmarks` must be a C-contiguous int64"):
        _core.heat_kernel_map(es, ls, t, np.array([1.0]))
    with pytest.raises(ValueError, match="`evals` must have one value per column"):
        _core.heat_kernel_map(es, ls[:3], t, np.array([1]))
    with pytest.raises(ValueError, match=r"`times` must be positive, but times\[0\]"):
        _core.heat_kernel_map(es, ls, np.array([0.0, 1.0]), np.array([1]))
    with pytest.raises(ValueError, match="`candidates` must have shape"):
        _core.landmark_energies(es, ls, es, ls, t, np.zeros((3, 1, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="`candidates` contains vertex id -1"):
        _core.landmark_energies(es, ls, es, ls, t, -np.ones((3, 1, 2), dtype=np.int64))
    with pytest.raises(ValueError, match="`sample` contains vertex id 400 but the source shape"):
        _core.landmark_energies(
            es, ls, es, ls, t, np.zeros((1, 1, 2), dtype=np.int64), np.array([400])
        )
    with pytest.raises(ValueError, match="`landmarks` must have shape"):
        _core.propagate(es, ls, es, ls, t, np.zeros((1, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="`query` contains vertex id 401"):
        _core.propagate(es, ls, es, ls, t, np.zeros((1, 2), dtype=np.int64), query=np.array([401]))
    V = np.zeros((3, 3))
    F = np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="`F` contains vertex id 3 but `V` has 3 vertices"):
        _core.pair_geodesic(V, np.array([[0, 1, 3]]), np.array([0]), np.array([1]))
    with pytest.raises(ValueError, match="`V` must have shape"):
        _core.pair_geodesic(np.zeros((3, 2)), F, np.array([0]), np.array([1]))
    with pytest.raises(ValueError, match="`targets` must have the same length as `sources`"):
        _core.pair_geodesic(V, F, np.array([0, 1]), np.array([1]))


def test_stub_matches_module(tmp_path: Path) -> None:
    pytest.importorskip("mypy")
    root = str(Path(hkmatch.__file__).resolve().parent.parent)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")])
    res = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "hkmatch._core"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
    )
    assert res.returncode == 0, res.stdout + res.stderr
