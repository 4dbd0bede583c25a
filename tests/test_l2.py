"""The Rust L2 nearest-neighbour search and graph descent against numpy and scipy oracles."""

from __future__ import annotations

import numpy as np
import pytest
from hkmatch import _core, refine
from hkmatch.refine import _descend, _nearest, _neighbours, _Rows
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


def _grouped(x: np.ndarray, label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row order and group starts of ``x`` for ``labels``."""
    order = np.argsort(label, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(label))]).astype(np.int64)
    return order, starts


@pytest.mark.parametrize("d", [1, 3, 20, 100])
def test_grouped_search_is_the_exact_nearest_row_for_any_grouping(d):
    rng = np.random.default_rng(d)
    x = rng.standard_normal((3000, d))
    q = rng.standard_normal((400, d))
    ref_idx, ref_dist = _brute(q, x)
    for label in (_core.l2_groups(x, 150), rng.integers(0, 40, 3000), np.zeros(3000, np.int64)):
        order, starts = _grouped(x, label)
        for threads in (1, 3):
            idx, dist = _core.l2_nearest_grouped(q, x[order], starts, threads=threads)
            np.testing.assert_array_equal(order[idx], ref_idx)
            np.testing.assert_allclose(dist, ref_dist, rtol=1e-13)


def test_grouped_search_on_spectral_coordinates_and_their_prefixes(figure_source):
    # the real case: groups built once on k columns serve every prefix of them
    phi = np.ascontiguousarray(figure_source.spectrum(40).evecs[:, :40])
    rng = np.random.default_rng(0)
    q = phi[rng.choice(len(phi), 500, replace=False)] + 1e-3 * rng.standard_normal((500, 40))
    label = _core.l2_groups(phi, len(phi) // 16)
    assert label.max() + 1 == len(phi) // 16
    order, starts = _grouped(phi, label)
    for ki in (8, 21, 40):
        data = np.ascontiguousarray(phi[order, :ki])
        idx, dist = _core.l2_nearest_grouped(np.ascontiguousarray(q[:, :ki]), data, starts)
        ref_dist, ref_idx = cKDTree(phi[:, :ki]).query(q[:, :ki])
        np.testing.assert_array_equal(order[idx], ref_idx)
        np.testing.assert_allclose(dist, ref_dist, rtol=1e-10)


def test_grouped_search_ties_go_to_the_lowest_row():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((3000, 8))
    x[[900, 2100, 2999]] = x[17]
    starts = np.array([0, 1000, 2000, 3000])
    # rows reversed: the copies are rows 0, 899, 2082 and 2982, in three groups
    idx, _ = _core.l2_nearest_grouped(x[17:18] + 1e-4, x[::-1].copy(), starts)
    assert idx.tolist() == [0]
    idx, _ = _core.l2_nearest_grouped(x[17:18] + 1e-4, x, starts)
    assert idx.tolist() == [17]


def test_grouped_search_rejects_bad_input():
    x = np.zeros((5, 3))
    with pytest.raises(ValueError, match=r"`starts` must run from 0 to the number of data rows"):
        _core.l2_nearest_grouped(x, x, np.array([0, 4]))
    with pytest.raises(ValueError, match="`starts` must be non-decreasing"):
        _core.l2_nearest_grouped(x, x, np.array([0, 4, 3, 5]))
    with pytest.raises(ValueError, match=r"`starts` must be a C-contiguous int64 numpy array"):
        _core.l2_nearest_grouped(x, x, np.array([0.0, 5.0]))
    with pytest.raises(ValueError, match="`query` must be finite"):
        _core.l2_nearest_grouped(np.full((1, 3), np.nan), x, np.array([0, 5]))
    with pytest.raises(ValueError, match="`groups` must be at least 1, got 0"):
        _core.l2_groups(x, 0)


def test_rows_search_equals_the_blocked_search(figure_source, monkeypatch):
    # the refinement's searches: groups from GROUPED_FROM rows on, the same answers
    phi = figure_source.spectrum(50).evecs
    ids = np.arange(0, figure_source.n_vertices, 2)
    rng = np.random.default_rng(3)
    q = phi[rng.choice(figure_source.n_vertices, 300), :30] + 1e-3 * rng.standard_normal((300, 30))
    monkeypatch.setattr(refine, "GROUPED_FROM", ids.size)
    rows = _Rows(figure_source, phi, ids, 50)
    assert rows.ordered is not None and sorted(rows.ordered.tolist()) == ids.tolist()
    np.testing.assert_array_equal(rows.nearest(q, 30), ids[_nearest(q, phi[ids, :30])])
    # shape-only: a second search over the same rows reuses the groups
    assert _Rows(figure_source, phi, ids, 50).ordered is rows.ordered
    monkeypatch.setattr(refine, "GROUPED_FROM", ids.size + 1)
    assert _Rows(figure_source, phi, ids, 50).ordered is None
    plain = _Rows(figure_source, phi, ids, 50)
    np.testing.assert_array_equal(plain.nearest(q, 30), rows.nearest(q, 30))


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


def _descent_case(source, permuted, n, seed, cols=40):
    """Queries from the source's embedding (the identity functional map, ``cols``
    columns), the permuted copy's 40-column embedding and edge graph, random starts."""
    tgt, _ = permuted
    phi_s = source.spectrum(40).evecs
    phi_t = np.ascontiguousarray(tgt.spectrum(40).evecs)
    rng = np.random.default_rng(seed)
    q = np.ascontiguousarray(phi_s[rng.choice(len(phi_s), n, replace=False), :cols])
    return q, phi_t, _neighbours(tgt), rng.integers(0, tgt.n_vertices, n)


def test_descent_matches_numpy_on_spectral_coordinates(figure_source, figure_permuted):
    # the real case: refine's last step, on the target's edge graph, from random starts
    q, phi_t, nbr, start = _descent_case(figure_source, figure_permuted, 800, 0)
    got = _descend(q, phi_t, nbr, start)
    np.testing.assert_array_equal(got, _descend_numpy(q, phi_t, nbr, start))
    # local minima: no neighbour is closer
    d_here = np.linalg.norm(phi_t[got] - q, axis=1)
    d_nb = np.linalg.norm(phi_t[nbr[got]] - q[:, None, :], axis=2).min(axis=1)
    assert np.all(d_here <= d_nb)
    assert not np.array_equal(got, start)  # it did walk
    np.testing.assert_array_equal(got, _core.l2_descend(q, phi_t, nbr, start, threads=1))
    np.testing.assert_array_equal(got, _core.l2_descend(q, phi_t, nbr, start, threads=3))


def test_descent_reads_the_leading_columns_of_wider_data(figure_source, figure_permuted):
    # refine's iterations descend in the first k_i columns of the whole embedding
    q, phi_t, nbr, start = _descent_case(figure_source, figure_permuted, 500, 1, cols=16)
    got = _core.l2_descend(q, phi_t, nbr, start)
    np.testing.assert_array_equal(got, _descend_numpy(q, phi_t[:, :16], nbr, start))
    np.testing.assert_array_equal(got, _descend(q, phi_t, nbr, start))
    assert not np.array_equal(got, start)
    with pytest.raises(
        ValueError,
        match=r"`data` must have at least as many columns as `query` \(41\), got shape",
    ):
        _core.l2_descend(np.zeros((2, 41)), phi_t, nbr, start[:2])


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
