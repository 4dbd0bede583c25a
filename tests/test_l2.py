"""The Rust L2 nearest-neighbour search and graph descent against numpy and scipy oracles."""

from __future__ import annotations

import numpy as np
import pytest
from hkmatch import _core
from hkmatch.refine import _descend, _nearest, _neighbours
from scipy.spatial import cKDTree


def _brute(q: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d2 = ((q[:, None, :] - x[None, :, :]) ** 2).sum(axis=2)
    idx = np.argmin(d2, axis=1)  # first minimum: lowest index
    return idx, np.sqrt(d2[np.arange(len(q)), idx])


@pytest.mark.parametrize("d", [1, 3, 20, 37, 100])
def test_l2_matches_brute_force(d):
    rng = np.random.default_rng(d)
    q = rng.standard_normal((300, d))
    x = rng.standard_normal((2500, d))
    idx, dist = _core.l2_nearest(q, x)
    ref_idx, ref_dist = _brute(q, x)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-12)
    assert idx.dtype == np.int64 and dist.dtype == np.float64


def test_l2_matches_the_kd_tree_on_spectral_coordinates(figure_source):
    # the real case: queries from one embedding, data from another (heat-kernel-like scales)
    spec = figure_source.spectrum(40)
    phi = np.ascontiguousarray(spec.evecs[:, 1:40])
    rng = np.random.default_rng(0)
    q = phi[rng.choice(len(phi), 500, replace=False)] + 1e-3 * rng.standard_normal((500, 39))
    idx, dist = _core.l2_nearest(q, phi)
    ref_dist, ref_idx = cKDTree(phi).query(q)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-10)
    np.testing.assert_array_equal(_nearest(q, phi), ref_idx)


def test_l2_ties_go_to_the_lowest_index_and_threads_do_not_matter():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((4000, 8))
    x[[900, 2100, 3999]] = x[17]
    idx, dist = _core.l2_nearest(x[17:18] + 1e-4, x)
    assert idx.tolist() == [17]
    q = rng.standard_normal((700, 8))
    a = _core.l2_nearest(q, x, threads=1)
    b = _core.l2_nearest(q, x, threads=3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_l2_rejects_bad_input():
    x = np.zeros((5, 3))
    with pytest.raises(ValueError, match=r"`data` must have as many columns as `query` \(3\)"):
        _core.l2_nearest(x, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="`query` must be finite, but element 4 is NaN"):
        bad = x.copy()
        bad[1, 1] = np.nan
        _core.l2_nearest(bad, x)
    with pytest.raises(ValueError, match="`threads` must be None or an integer >= 1, got 0"):
        _core.l2_nearest(x, x, threads=0)
    assert _nearest(np.zeros((0, 3)), x).shape == (0,)


def _descend_numpy(query, data, nbr, start):
    """Oracle: the descent in numpy, all queries one step at a time."""
    cur = start.copy()
    for _ in range(10_000):
        cand = nbr[cur]  # (n, w)
        diff = data[cand] - query[:, None, :]
        best = cand[np.arange(len(cur)), np.argmin(np.einsum("rwk,rwk->rw", diff, diff), axis=1)]
        if np.array_equal(best, cur):
            break
        cur = best
    return cur


def test_descent_matches_numpy_on_spectral_coordinates(figure_source, figure_permuted):
    # the real case: refine's last step, queries from the source's embedding mapped by
    # the identity functional map, on the target's edge graph, from random starts
    tgt, truth = figure_permuted
    phi_s = figure_source.spectrum(40).evecs
    phi_t = np.ascontiguousarray(tgt.spectrum(40).evecs)
    nbr = _neighbours(tgt)
    rng = np.random.default_rng(0)
    q = phi_s[rng.choice(len(phi_s), 800, replace=False)]
    start = rng.integers(0, tgt.n_vertices, 800)
    got = _descend(q, phi_t, nbr, start)
    np.testing.assert_array_equal(got, _descend_numpy(q, phi_t, nbr, start))
    # local minima: no neighbour is closer
    d_here = np.linalg.norm(phi_t[got] - q, axis=1)
    d_nb = np.linalg.norm(phi_t[nbr[got]] - q[:, None, :], axis=2).min(axis=1)
    assert np.all(d_here <= d_nb)
    assert not np.array_equal(got, start)  # it did walk
    np.testing.assert_array_equal(got, _core.l2_descend(q, phi_t, nbr, start, threads=1))
    np.testing.assert_array_equal(got, _core.l2_descend(q, phi_t, nbr, start, threads=3))


def test_descent_rejects_bad_input():
    x = np.zeros((4, 2))
    nbr = np.repeat(np.arange(4)[:, None], 2, axis=1)
    with pytest.raises(
        ValueError, match=r"`nbr` must have one row per data row \(4\), got shape \(3, 2\)"
    ):
        _core.l2_descend(x, x, nbr[:3], np.zeros(4, dtype=np.int64))
    with pytest.raises(ValueError, match="`nbr` holds id 9, outside 0..4"):
        bad = nbr.copy()
        bad[2, 1] = 9
        _core.l2_descend(x, x, bad, np.zeros(4, dtype=np.int64))
    with pytest.raises(ValueError, match="`start` holds id -2, outside 0..4"):
        _core.l2_descend(x, x, nbr, np.array([0, 1, -2, 3]))
    with pytest.raises(ValueError, match=r"`start` must be a C-contiguous int64 numpy array"):
        _core.l2_descend(x, x, nbr, np.zeros(4))
    assert _descend(np.zeros((0, 2)), x, nbr, np.zeros(0, dtype=np.int64)).shape == (0,)
