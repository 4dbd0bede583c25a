"""ZoomOut refinement: fixed point at the identity, denoising, bad input, -1 entries."""

from __future__ import annotations

import hkmatch
import numpy as np
import pytest
from conftest import K_FIGURE, folded_map
from hkmatch import refine
from hkmatch.refine import refine_map


def _noisy(shape: hkmatch.Shape, truth: np.ndarray, steps: int, seed: int = 0) -> np.ndarray:
    """``truth`` moved by a random walk of ``steps`` edges on the target's edge graph."""
    rng = np.random.default_rng(seed)
    A = shape.adjacency()
    out = truth.copy()
    for _ in range(steps):
        deg = np.diff(A.indptr)[out]
        out = A.indices[A.indptr[out] + (rng.random(out.size) * deg).astype(np.int64)]
    return out


def _mean_error(target, m, truth, pts) -> float:
    return float(hkmatch.geodesic_error(target, m[pts], truth[pts]).mean())


def test_identity_is_a_fixed_point(figure_source):
    ident = np.arange(figure_source.n_vertices, dtype=np.int64)
    out = refine_map(figure_source, figure_source, ident, k=K_FIGURE)
    assert out.dtype == np.int64 and out.shape == ident.shape
    np.testing.assert_array_equal(out, ident)


def test_noisy_identity_improves(figure_pair, figure_source, figure_target):
    truth = figure_pair.truth
    pts = hkmatch.evaluate.farthest_point_sampling(figure_source, 256)
    noisy = _noisy(figure_target, truth, steps=6)
    before = _mean_error(figure_target, noisy, truth, pts)
    out = refine_map(figure_source, figure_target, noisy, k=K_FIGURE)
    after = _mean_error(figure_target, out, truth, pts)
    assert before > 0.03
    assert after < 0.5 * before
    # the true map stays (almost) the true map
    kept = refine_map(figure_source, figure_target, truth, k=K_FIGURE)
    assert _mean_error(figure_target, kept, truth, pts) < 0.01


def test_subsampled_iterations(figure_pair, figure_source, figure_target):
    truth = figure_pair.truth
    pts = hkmatch.evaluate.farthest_point_sampling(figure_source, 256)
    noisy = _noisy(figure_target, truth, steps=6)
    before = _mean_error(figure_target, noisy, truth, pts)
    out = refine_map(figure_source, figure_target, noisy, k=K_FIGURE, max_vertices=600)
    assert _mean_error(figure_target, out, truth, pts) < 0.5 * before


def test_unmatched_entries_stay_unmatched(figure_pair, figure_source, figure_target):
    m = figure_pair.truth.copy()
    m[::7] = -1
    out = refine_map(figure_source, figure_target, m, k=K_FIGURE)
    np.testing.assert_array_equal(out[::7], -1)
    assert np.all(out[m >= 0] >= 0)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"initial": np.zeros(5, dtype=np.int64)}, ["`initial`", "shape"]),
        ({"initial": "abc"}, ["`initial`"]),
        ({"initial": None, "fill": 1.5}, ["`initial`", "integer"]),
        ({"initial": None, "fill": -2}, ["`initial`", "-2"]),
        ({"initial": None, "fill": 10**9}, ["`initial`", "outside"]),
        ({"k": 1}, ["`k`"]),
        ({"k": 10**6}, ["`k`", "referenced"]),
        ({"k0": 0}, ["`k0`"]),
        ({"k0": 60, "k": 50}, ["`k0`"]),
        ({"step": 0}, ["`step`"]),
        ({"step": 2.5}, ["`step`", "integer"]),
        ({"max_vertices": 3}, ["`max_vertices`"]),
    ],
)
def test_bad_input_names_the_argument(figure_source, figure_target, kwargs, words):
    kwargs = dict(kwargs)
    fill = kwargs.pop("fill", 0)
    initial = kwargs.pop("initial", None)
    if initial is None:
        initial = np.full(figure_source.n_vertices, fill)
    kwargs.setdefault("k", K_FIGURE)
    with pytest.raises(hkmatch.InputError) as err:
        refine_map(figure_source, figure_target, initial, **kwargs)
    for w in words:
        assert w in str(err.value)


def test_shapes_must_be_shapes(figure_source):
    ident = np.arange(figure_source.n_vertices)
    with pytest.raises(hkmatch.InputError, match="`target`"):
        refine_map(figure_source, "mesh.off", ident)
    with pytest.raises(hkmatch.InputError, match="`source`"):
        refine_map(None, figure_source, ident)


def _bidirectional_oracle(S, T, T0, k, k0, step, orthogonal_last=True):
    """Bidirectional ZoomOut written out densely: both maps by brute-force nearest rows."""
    ps, pt = S.spectrum(k).evecs, T.spectrum(k).evecs
    ms, mt = S.laplacian()[1].diagonal(), T.laplacian()[1].diagonal()

    def nearest(q, d):
        d2 = (q**2).sum(1)[:, None] - 2 * q @ d.T + (d**2).sum(1)[None, :]
        return np.argmin(d2, axis=1)

    fwd, back = T0.copy(), None
    sizes = list(range(k0, k, step)) + [k]
    for it, ki in enumerate(sizes):
        C = ps[:, :ki].T @ (ms[:, None] * pt[fwd, :ki])
        if back is not None:
            C = 0.5 * (C + (pt[:, :ki].T @ (mt[:, None] * ps[back, :ki])).T)
        if it == 0 or (orthogonal_last and it == len(sizes) - 1):
            # the polar factor: the nearest orthogonal matrix
            U, _, Vt = np.linalg.svd(C)
            C = U @ Vt
        fwd = nearest(ps[:, :ki] @ C, pt[:, :ki])
        back = nearest(pt[:, :ki] @ C.T, ps[:, :ki])
    return fwd


@pytest.mark.parametrize("orthogonal_last", [True, False])
def test_bidirectional_matches_its_dense_oracle(
    figure_pair, figure_source, figure_target, orthogonal_last
):
    noisy = _noisy(figure_target, figure_pair.truth, steps=6)
    out = refine_map(
        figure_source,
        figure_target,
        noisy,
        k=K_FIGURE,
        k0=8,
        step=4,
        orthogonal_last=orthogonal_last,
    )
    ref = _bidirectional_oracle(
        figure_source, figure_target, noisy, K_FIGURE, 8, 4, orthogonal_last=orthogonal_last
    )
    # float32 products in the fast search may break exact ties differently
    assert np.mean(out == ref) > 0.999


@pytest.mark.parametrize("orthogonal_last", [True, False])
def test_last_projection_matches_the_oracle_where_it_matters(
    figure_pair, figure_source, figure_target, orthogonal_last
):
    # the target stretched along one axis: not an isometry, so its last C is not
    # orthogonal and the projection changes the map (the pair above is exact either way)
    stretched = hkmatch.Shape(figure_target.V * np.array([1.0, 1.0, 1.4]), figure_target.F)
    noisy = _noisy(stretched, figure_pair.truth, steps=6)
    out = refine_map(
        figure_source, stretched, noisy, k=K_FIGURE, k0=8, step=4, orthogonal_last=orthogonal_last
    )
    ref, other = (
        _bidirectional_oracle(figure_source, stretched, noisy, K_FIGURE, 8, 4, orthogonal_last=o)
        for o in (orthogonal_last, not orthogonal_last)
    )
    assert np.mean(out == ref) > 0.999
    assert np.mean(other != ref) > 0.01


def test_grouped_searches_change_no_map(figure_pair, figure_source, figure_target, monkeypatch):
    # the exact pruned search (from GROUPED_FROM rows on) against the blocked one
    noisy = _noisy(figure_target, figure_pair.truth, steps=6)
    maps = []
    for start in (10**9, 500):
        monkeypatch.setattr(refine, "GROUPED_FROM", start)
        maps.append(refine_map(figure_source, figure_target, noisy, k=K_FIGURE))
        maps.append(refine_map(figure_source, figure_target, noisy, k=K_FIGURE, max_vertices=800))
    np.testing.assert_array_equal(maps[0], maps[2])
    np.testing.assert_array_equal(maps[1], maps[3])


def test_bidirectional_is_at_least_as_good_on_noisy_maps(figure_pair, figure_source, figure_target):
    """Noisy true maps, 10 of them: plain ZoomOut at k = 50 leaves a limb turned over
    in 7 (measured 0.015-0.023), the bidirectional one none (0.0004 in all)."""
    truth = figure_pair.truth
    pts = hkmatch.evaluate.farthest_point_sampling(figure_source, 256)
    plain, both = [], []
    for seed in range(5):
        for steps in (6, 10):
            noisy = _noisy(figure_target, truth, steps=steps, seed=seed)
            a = refine_map(figure_source, figure_target, noisy, k=K_FIGURE, bidirectional=False)
            b = refine_map(figure_source, figure_target, noisy, k=K_FIGURE)
            plain.append(_mean_error(figure_target, a, truth, pts))
            both.append(_mean_error(figure_target, b, truth, pts))
    assert max(both) < 0.002
    assert np.mean(both) < 0.5 * np.mean(plain)


def test_fit_is_the_weighted_least_squares_map():
    """_fit against lstsq on the sqrt-mass-weighted rows, and the quadrature on all vertices."""
    from hkmatch.refine import _fit

    rng = np.random.default_rng(5)
    A = rng.standard_normal((300, 12))
    w = rng.random(300) + 0.1
    for ki in (3, 12):
        B = rng.standard_normal((300, ki))
        sw = np.sqrt(w)[:, None]
        want = np.linalg.lstsq(sw * A[:, :ki], sw * B, rcond=None)[0]
        np.testing.assert_allclose(_fit(A[:, :ki], B, w, True), want, atol=1e-10)
        np.testing.assert_allclose(_fit(A[:, :ki], B, w, False), A[:, :ki].T @ (w[:, None] * B))


def test_one_factor_fits_every_prefix_as_lstsq_does(figure_source):
    """_LeastSquares (one Cholesky factor at k) against lstsq at every kᵢ, cached per shape."""
    from hkmatch.refine import _LeastSquares

    phi = figure_source.spectrum(K_FIGURE).evecs
    ids = np.arange(0, figure_source.n_vertices, 3)
    w = figure_source.laplacian()[1].diagonal()[ids]
    lsq = _LeastSquares.of(figure_source, phi, ids, K_FIGURE)
    assert lsq is not None and _LeastSquares.of(figure_source, phi, ids, K_FIGURE) is lsq
    rng = np.random.default_rng(2)
    sw = np.sqrt(w)[:, None]
    for ki in (2, 17, K_FIGURE):
        B = rng.standard_normal((ids.size, ki))
        want = np.linalg.lstsq(sw * phi[ids, :ki], sw * B, rcond=None)[0]
        np.testing.assert_allclose(lsq.fit(B), want, atol=1e-9)
    # fewer rows than columns: no factor, the iterations solve as _fit does
    assert _LeastSquares.of(figure_source, phi, ids[:10], K_FIGURE) is None


def test_untrusted_initial_images_are_never_read(figure_pair, figure_source, figure_target):
    """Only the trusted images inform the first map; the others may be anything."""
    truth = figure_pair.truth
    # the untrusted half folded onto the trusted one: every image there is wrong, and
    # consistently so (random images would average out of the first fit anyway)
    folded, trusted = folded_map(figure_source.V, truth, 0)
    scrambled = truth.copy()
    scrambled[~trusted] = np.random.default_rng(3).integers(
        0, figure_target.n_vertices, int((~trusted).sum())
    )
    pts = hkmatch.evaluate.farthest_point_sampling(figure_source, 256)
    for mv in (None, 600):
        kw = dict(k=K_FIGURE, max_vertices=mv)
        a = refine_map(figure_source, figure_target, folded, trusted=trusted, **kw)
        b = refine_map(figure_source, figure_target, scrambled, trusted=trusted, **kw)
        np.testing.assert_array_equal(a, b)
        # measured: 0.044 / 0.065 trusting half, 0.74 / 0.49 reading the fold
        assert _mean_error(figure_target, a, truth, pts) < 0.1
        plain = refine_map(figure_source, figure_target, folded, **kw)
        assert _mean_error(figure_target, plain, truth, pts) > 0.3


def test_trusting_every_vertex_is_plain_zoomout(figure_pair, figure_source, figure_target):
    noisy = _noisy(figure_target, figure_pair.truth, steps=6)
    everyone = np.ones(figure_source.n_vertices, dtype=bool)
    np.testing.assert_array_equal(
        refine_map(figure_source, figure_target, noisy, k=K_FIGURE, trusted=everyone),
        refine_map(figure_source, figure_target, noisy, k=K_FIGURE),
    )


@pytest.mark.parametrize(
    "trusted, words",
    [
        (np.ones(5, dtype=bool), r"`trusted` must be a boolean array of shape"),
        ("all", r"`trusted` must be a boolean array"),
    ],
)
def test_trusted_must_be_a_mask(figure_source, figure_target, trusted, words):
    ident = np.arange(figure_source.n_vertices)
    with pytest.raises(hkmatch.InputError, match=words):
        refine_map(figure_source, figure_target, ident, k=K_FIGURE, trusted=trusted)


def test_subsampled_iterations_polish_their_images_on_the_whole_surface(
    figure_pair, figure_source, figure_target, monkeypatch
):
    """Each iteration's exact search among the samples is followed by a descent on the
    whole edge graph, which starts at the samples' nearest and ends at least as close."""
    noisy = _noisy(figure_target, figure_pair.truth, steps=6)
    calls = []
    real = refine._descend

    def spy(query, data, nbr, start):
        got = real(query, data, nbr, start)
        calls.append((query, data, nbr, start, got))
        return got

    monkeypatch.setattr(refine, "_descend", spy)
    k, k0, step, mv = K_FIGURE, 10, 8, 600
    kw = dict(k=k, k0=k0, step=step, max_vertices=mv, local=False)  # every iteration searches
    out = refine_map(figure_source, figure_target, noisy, **kw)
    n_it = len(range(k0, k, step))  # iterations before the last
    assert len(calls) == 2 * n_it + 1  # forward and back in each, then the last step
    sample_t = refine._subsample(figure_target.V, np.arange(figure_target.n_vertices), mv)
    sample_s = refine._subsample(figure_source.V, np.arange(figure_source.n_vertices), mv)
    moved = 0
    # the two directions of an iteration run side by side: tell them by their graph
    forward = [c[2] is refine._neighbours(figure_target) for c in calls[:-1]]
    assert sum(forward) == n_it and calls[-1][2] is refine._neighbours(figure_target)
    seen = {True: 0, False: 0}
    for fwd, (query, data, _, start, got) in zip(forward, calls[:-1]):
        ki = query.shape[1]
        assert ki == k0 + step * seen[fwd] and data.shape[1] == k  # a prefix, read in place
        seen[fwd] += 1
        assert np.isin(start, sample_t if fwd else sample_s).all()
        d_start = np.linalg.norm(data[start, :ki] - query, axis=1)
        d_got = np.linalg.norm(data[got, :ki] - query, axis=1)
        assert np.all(d_got <= d_start)
        moved += int(np.count_nonzero(d_got < d_start))
    assert moved > 0  # the whole surface has closer vertices than the samples
    # without the polish (the pool's coarse refinements) only the last step descends
    calls.clear()
    plain = refine_map(figure_source, figure_target, noisy, polish=False, **kw)
    assert len(calls) == 1 and not np.array_equal(plain, out)
    # and the refined map is as good as the one refined on every vertex (measured 0.018 / 0.022)
    truth = figure_pair.truth
    pts = hkmatch.evaluate.farthest_point_sampling(figure_source, 256)
    full = refine_map(figure_source, figure_target, noisy, k=k, k0=k0, step=step)
    assert (
        _mean_error(figure_target, out, truth, pts)
        < _mean_error(figure_target, full, truth, pts) + 0.002
    )


def test_local_iterations_descend_from_the_previous_images(
    figure_pair, figure_source, figure_target, monkeypatch
):
    """From LOCAL_FROM of k on, two of every EXACT_EVERY polished iterations start each
    descent from the images the previous iteration found instead of searching among
    the samples; the map is as good as the one searched in every iteration (the oracle)."""
    noisy = _noisy(figure_target, figure_pair.truth, steps=6)
    k, k0, step, mv = K_FIGURE, 10, 2, 600
    kw = dict(k=k, k0=k0, step=step, max_vertices=mv)
    searched = refine_map(figure_source, figure_target, noisy, local=False, **kw)
    calls = []
    real = refine._descend

    def spy(query, data, nbr, start):
        got = real(query, data, nbr, start)
        calls.append((nbr is refine._neighbours(figure_target), query.shape[1], start, got))
        return got

    monkeypatch.setattr(refine, "_descend", spy)
    searches = []
    real_nearest = refine._Rows.nearest

    def count(self, query, ki):
        searches.append(ki)
        return real_nearest(self, query, ki)

    monkeypatch.setattr(refine._Rows, "nearest", count)
    out = refine_map(figure_source, figure_target, noisy, **kw)
    sizes = list(range(k0, k, step))
    first = next(i for i, ki in enumerate(sizes) if ki >= refine.LOCAL_FROM * k)
    near = [i > first and (i - first) % refine.EXACT_EVERY != 0 for i in range(len(sizes))]
    assert sum(near) > len(sizes) // 3  # the test exercises the local iterations
    # one search per direction and exact iteration (and the last step's samples)
    assert sorted(searches) == sorted([ki for ki, n in zip(sizes, near) if not n] * 2 + [k])
    sample_t = refine._subsample(figure_target.V, np.arange(figure_target.n_vertices), mv)
    fwd = [c for c in calls[:-1] if c[0]]
    assert [c[1] for c in fwd] == sizes
    for i, (_, _, start, _) in enumerate(fwd):
        if near[i]:  # from the previous iteration's (polished) images
            np.testing.assert_array_equal(start, fwd[i - 1][3])
        else:  # from the exact search among the target's samples
            assert np.isin(start, sample_t).all()
    assert not np.array_equal(out, searched)
    truth = figure_pair.truth
    pts = hkmatch.evaluate.farthest_point_sampling(figure_source, 256)
    err = _mean_error(figure_target, out, truth, pts)
    assert err < _mean_error(figure_target, searched, truth, pts) + 0.002
    assert err < 0.5 * _mean_error(figure_target, noisy, truth, pts)
    # without the polish, or on every vertex, there is no descent to start from
    for extra in (dict(polish=False), dict(max_vertices=None)):
        args = {**kw, **extra}
        np.testing.assert_array_equal(
            refine_map(figure_source, figure_target, noisy, **args),
            refine_map(figure_source, figure_target, noisy, local=False, **args),
        )


def _random_term(sign: int, d: int = 3, k: int = 6, seed: int = 0) -> refine.OrientationTerm:
    rng = np.random.default_rng(seed)
    return refine.OrientationTerm(
        rng.standard_normal((d, k, k)), rng.standard_normal((d, k, k)), sign
    )


def _oriented_dense(C: np.ndarray, term: refine.OrientationTerm) -> np.ndarray:
    """``OrientationTerm.apply`` by a dense ``k² x k²`` solve (the oracle)."""
    ki = C.shape[0]
    Os, Ot = term.source[:, :ki, :ki], term.target[:, :ki, :ki]
    eye = np.eye(ki)
    # row-major vec: vec(X A) = (I ⊗ Aᵀ) vec(X), vec(A X) = (A ⊗ I) vec(X)
    H = np.zeros((ki * ki, ki * ki))
    for os_, ot in zip(Os, Ot):
        R = np.kron(eye, ot.T) - term.sign * np.kron(os_, eye)
        H += R.T @ R
    x = np.linalg.solve(np.eye(ki * ki) + refine._orientation_mu(Os) * H, C.ravel())
    return x.reshape(ki, ki)


@pytest.mark.parametrize("sign", [1, -1])
def test_orientation_term_matches_its_dense_oracle(sign):
    term = _random_term(sign)
    C = np.random.default_rng(1).standard_normal((5, 5))  # a leading 5 x 5 block of K = 6
    fast = term.apply(C)
    np.testing.assert_allclose(fast, _oriented_dense(C, term), rtol=0, atol=1e-5)
    # and it is the minimiser: lower objective than the fit it started from
    Os, Ot = term.source[:, :5, :5], term.target[:, :5, :5]
    mu = refine._orientation_mu(Os)

    def objective(X):
        return float(
            np.sum((X - C) ** 2)
            + mu * sum(np.sum((X @ t - sign * s @ X) ** 2) for s, t in zip(Os, Ot))
        )

    assert objective(fast) < objective(C)
    assert not np.allclose(fast, C)


def test_orientation_term_keeps_a_map_that_commutes():
    """The identity commutes with a shape's own operators (sign +1): nothing moves; the
    same operators with sign -1 (a mirror is wanted) pull it away."""
    ops = np.random.default_rng(2).standard_normal((4, 7, 7))
    keep = refine.OrientationTerm(ops, ops.copy(), 1)
    np.testing.assert_allclose(keep.apply(np.eye(7)), np.eye(7), atol=1e-12)
    flip = refine.OrientationTerm(ops, ops.copy(), -1)
    assert np.abs(flip.apply(np.eye(7)) - np.eye(7)).max() > 1e-3


def test_orientation_term_bad_input(figure_source, figure_target):
    with pytest.raises(hkmatch.InputError, match=r"two \(d, K, K\) arrays of one shape"):
        refine.OrientationTerm(np.zeros((2, 4, 4)), np.zeros((2, 5, 5)), 1)
    with pytest.raises(hkmatch.InputError, match="sign must be \\+1 or -1, got 0"):
        refine.OrientationTerm(np.zeros((2, 4, 4)), np.zeros((2, 4, 4)), 0)
    ident = np.arange(figure_source.n_vertices)
    with pytest.raises(hkmatch.InputError, match="`orientation` must be an hkmatch.refine"):
        refine_map(figure_source, figure_target, ident, k=K_FIGURE, orientation=(1, 2, 3))


def test_orientation_aware_refinement_turns_a_folded_half_back(
    figure_pair, figure_source, figure_target
):
    """A true map with one half folded over: plain ZoomOut keeps a turned-over region
    (measured: orientation 0.76, error 0.024), orientation-aware it is gone (1.00,
    0.003); the true map stays the true map either way."""
    from hkmatch.choice import OrientationTest, orientation_term
    from hkmatch.propagation import Problem

    src, tgt, truth = figure_source, figure_target, figure_pair.truth
    initial, _ = folded_map(src.V, truth, 1)
    term = orientation_term(Problem(src, tgt, K_FIGURE, 16, None), 1)
    assert term is not None and term.k == K_FIGURE // 2 and term.sign == 1
    orient = OrientationTest(src, tgt)
    pts = hkmatch.evaluate.farthest_point_sampling(src, 256)
    kw = dict(k=K_FIGURE, max_vertices=1000, polish=False)
    plain = refine_map(src, tgt, initial, **kw)
    turned = refine_map(src, tgt, initial, orientation=term, **kw)
    assert orient.score(plain[orient.query]) < 0.9
    assert _mean_error(tgt, plain, truth, pts) > 0.015
    assert orient.score(turned[orient.query]) > 0.99
    assert _mean_error(tgt, turned, truth, pts) < 0.005
    kept = refine_map(src, tgt, truth, orientation=term, **kw)
    assert _mean_error(tgt, kept, truth, pts) < 0.005


@pytest.mark.parametrize("max_vertices", [None, 800])
def test_points_refine_just_their_matched_vertices(
    figure_pair, figure_source, figure_target, max_vertices
):
    # unordered, repeated, and some of them unmatched (-1): the last step maps the
    # sorted distinct matched points (np.intersect1d, the oracle), each as the whole
    # map does; every other vertex keeps its initial image
    noisy = _noisy(figure_target, figure_pair.truth, steps=6)
    noisy[:20] = -1
    n = figure_source.n_vertices
    full = refine_map(figure_source, figure_target, noisy, k=K_FIGURE, max_vertices=max_vertices)
    pts = np.random.default_rng(1).integers(0, n, 300)
    pts = np.concatenate([pts, pts[:50], np.arange(10)])
    some = refine_map(
        figure_source, figure_target, noisy, k=K_FIGURE, max_vertices=max_vertices, points=pts
    )
    want = np.intersect1d(np.flatnonzero(figure_source.referenced & (noisy >= 0)), pts)
    assert 250 < want.size < 300
    np.testing.assert_array_equal(some[want], full[want])
    rest = np.setdiff1d(np.arange(n), want)
    np.testing.assert_array_equal(some[rest], noisy[rest])
    assert np.any(some[want] != noisy[want])


def test_samples_are_cached_per_shape_and_candidate_set(figure_source, monkeypatch):
    # the cached sample against the sampling it caches (its oracle)
    s = hkmatch.Shape(figure_source.V, figure_source.F)
    every = np.flatnonzero(s.referenced)
    a = refine._sample(s, every, 500)
    np.testing.assert_array_equal(a, refine._subsample(s.V, every, 500))
    assert refine._sample(s, every.copy(), 500) is a  # the same set: read once
    assert not a.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        a[0] = 0
    half = every[::2]
    b = refine._sample(s, half, 500)
    np.testing.assert_array_equal(b, refine._subsample(s.V, half, 500))
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(refine._sample(s, every, 400), refine._subsample(s.V, every, 400))
    assert refine._sample(s, half, 10**6) is half  # all of them: nothing to sample
    # the Z-order of a candidate set is computed once for every size sampled from it
    s2 = hkmatch.Shape(figure_source.V, figure_source.F)
    calls = []
    real_order = refine._z_order

    def counting(V, c):
        calls.append(c.size)
        return real_order(V, c)

    for m in (300, 200, 301):
        monkeypatch.setattr(refine, "_z_order", counting)
        got = refine._sample(s2, every, m)
        monkeypatch.setattr(refine, "_z_order", real_order)  # the oracle computes afresh
        np.testing.assert_array_equal(got, refine._subsample(s2.V, every, m))
    assert calls == [every.size]
    # at most SAMPLES_KEPT per shape, the oldest dropped first
    monkeypatch.setattr(refine, "SAMPLES_KEPT", 2)
    c = refine._sample(s, every[1:], 500)
    assert len(s._derived["samples"]) == 2
    assert refine._sample(s, every[1:], 500) is c
    assert refine._sample(s, every, 500) is not a
