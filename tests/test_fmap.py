"""Landmark sets and the orientation-aware functional map, against independent oracles."""

from __future__ import annotations

import hkmatch
import numpy as np
import pytest
from conftest import K_FIGURE, icosphere
from hkmatch import _core, fmap, landmarks
from hkmatch.propagation import Problem as _Problem
from hkmatch.propagation import pointwise as _pointwise


@pytest.fixture(scope="module")
def small_sphere() -> hkmatch.Shape:
    V, F = icosphere(2)  # 162 vertices: dense eigensolves are exact
    V = V * np.array([1.3, 1.0, 0.8])
    return hkmatch.Shape(V, F, name="ellipsoid")


def test_biharmonic_distances_match_the_greens_function(small_sphere):
    """d(x, y)² = (e_x − e_y)ᵀ G (e_x − e_y) with G the biharmonic Green's function."""
    s = small_sphere
    n = s.n_vertices
    spec = s.spectrum(n - 1)
    ids = np.array([0, 5, 17, 40, 99, 161])
    d = landmarks.biharmonic_distances(spec, ids)
    L, M = s.laplacian()
    m = M.diagonal()
    A = (L.toarray() / np.sqrt(m)[:, None]) / np.sqrt(m)[None, :]
    Ap = np.linalg.pinv(A, hermitian=True)
    G = (Ap @ Ap) / np.sqrt(m)[:, None] / np.sqrt(m)[None, :]
    oracle = np.sqrt(
        np.maximum(np.diag(G)[ids][:, None] + np.diag(G)[ids][None, :] - 2 * G[np.ix_(ids, ids)], 0)
    )
    # the spectrum misses only the largest eigenvalue, whose 1/λ² weight is negligible
    np.testing.assert_allclose(d, oracle, rtol=5e-3, atol=1e-6)
    assert np.all(np.diag(d) == 0) and np.allclose(d, d.T)


def _face_gradient(V, tri, values):
    """Gradient in the face plane from the two edge conditions and ∇g · n = 0."""
    a, b, c = V[tri]
    n = np.cross(b - a, c - a)
    A = np.vstack([b - a, c - a, n])
    rhs = np.array([values[1] - values[0], values[2] - values[0], 0.0])
    return np.linalg.solve(A, rhs), n / np.linalg.norm(n), 0.5 * np.linalg.norm(n)


def test_orientation_operator_matches_a_per_face_computation(small_sphere):
    s = small_sphere
    spec = s.spectrum(20)
    f = spec.evecs[:, 3:5] + 0.3 * s.V_normalized[:, :2]  # two generic functions
    ops = fmap.orientation_operators(s, spec, f, 8)
    assert ops.shape == (2, 8, 8)
    V = s.V_normalized
    F, _, _ = fmap._face_frame(s)
    oracle = np.zeros((2, 8, 8))
    phi = spec.evecs[:, :8]
    for tri in F:
        for d in range(2):
            gf, n, area = _face_gradient(V, tri, f[tri, d])
            jf = np.cross(n, gf)
            for b in range(8):
                gb, _, _ = _face_gradient(V, tri, phi[tri, b])
                oracle[d, :, b] += area / 3.0 * phi[tri].sum(axis=0) * float(jf @ gb)
    np.testing.assert_allclose(ops, oracle, rtol=1e-9, atol=1e-12)


def test_orientation_operators_change_sign_on_the_mirror_image(small_sphere):
    s = small_sphere
    mirrored = hkmatch.Shape(s.V * np.array([-1.0, 1.0, 1.0]), s.F[:, ::-1], name="mirror")
    spec_a, spec_b = s.spectrum(12), mirrored.spectrum(12)
    f = s.V_normalized[:, :1] ** 2 + s.V_normalized[:, 1:2]
    # the same function and basis on both (eigenvectors are identical up to sign)
    signs = np.sign(np.sum(spec_a.evecs * spec_b.evecs, axis=0))
    np.testing.assert_allclose(spec_a.evecs, spec_b.evecs * signs, atol=1e-8)
    oa = fmap.orientation_operators(s, spec_a, f, 12)[0]
    ob = fmap.orientation_operators(mirrored, spec_b, f, 12)[0] * signs[:, None] * signs[None, :]
    assert np.linalg.norm(oa) > 1e-3
    np.testing.assert_allclose(ob, -oa, atol=1e-9 * np.linalg.norm(oa))


def test_fit_recovers_a_permuted_copy(figure_source, figure_permuted):
    tgt, truth = figure_permuted
    pb = _Problem(figure_source, tgt, K_FIGURE, 16, None)
    src_lm = np.array([2, 1019, 1160, 1989])
    lm = np.stack([src_lm, truth[src_lm]], axis=1)
    errors = {}
    for sign in (1, 0):
        C = fmap.fit(
            figure_source, tgt, pb.ss, pb.ts, lm, fmap.descriptor_times(pb.times), orientation=sign
        )
        assert C.shape == (fmap.FIT_K, fmap.FIT_K)
        np.testing.assert_allclose(np.abs(np.diag(C))[:10], 1.0, atol=0.05)
        # k = 30 is coarse: images within a few edge lengths of the truth
        errors[sign] = float(np.mean(hkmatch.geodesic_error(tgt, _pointwise(pb, C), truth)))
    # heat kernels of 4 landmarks leave parts free to turn over; the orientation term
    # pins them (measured: 0.029 without it)
    assert errors[1] < 0.01 and errors[1] < 0.5 * errors[0]


def test_descriptor_times_are_inner_samples():
    t = np.geomspace(1e-3, 1.0, 16)
    td = fmap.descriptor_times(t)
    assert len(td) == 4 and td[0] > t[0] and td[-1] < t[-1] and np.all(np.isin(td, t))
    np.testing.assert_array_equal(fmap.descriptor_times(t[:3]), t[:3])


def test_landmark_sets_contain_the_truth_first(figure_source, figure_permuted):
    tgt, truth = figure_permuted
    pb = _Problem(figure_source, tgt, K_FIGURE, 16, None)
    P = hkmatch.features(figure_source, k=pb.ss)
    Q = hkmatch.features(tgt, k=pb.ts)
    assert sorted(truth[P].tolist()) == sorted(Q.tolist())  # a copy: the same features
    pp, qq = np.meshgrid(P, Q, indexing="ij")
    pairs = np.stack([pp.ravel(), qq.ravel()], axis=1)
    e1 = pb.energies(pairs[:, None, :], None, None).reshape(len(P), len(Q))
    sets, inconsistency = landmarks.landmark_sets(
        e1, P, Q, landmarks.biharmonic_distances(pb.ss, P), landmarks.biharmonic_distances(pb.ts, Q)
    )
    m = min(landmarks.SET_SIZE, len(P))
    assert sets.shape[1:] == (m, 2) and len(sets) == len(inconsistency) >= 2
    assert np.all(np.diff(inconsistency) >= 0)
    np.testing.assert_array_equal(sets[0][:, 1], truth[sets[0][:, 0]])
    assert inconsistency[0] < 1e-6 < inconsistency[1]
    assert np.all(np.diff(sets[0][:, 0]) > 0)  # pairs in the order of their source ids
    # a self-match without the identity
    sets_s, _ = landmarks.landmark_sets(
        np.where(P[:, None] == P[None, :], np.inf, 1.0),
        P,
        P,
        landmarks.biharmonic_distances(pb.ss, P),
        landmarks.biharmonic_distances(pb.ss, P),
        exclude_identity=True,
    )
    assert not any(np.all(s[:, 0] == s[:, 1]) for s in sets_s)
    # a target with fewer features than a set has landmarks: injective sets of as many
    # as it has (it used to give no set at all)
    few = np.sort(np.argsort(e1.min(axis=0))[:3])
    sets_f, inc_f = landmarks.landmark_sets(
        e1[:, few],
        P,
        Q[few],
        landmarks.biharmonic_distances(pb.ss, P),
        landmarks.biharmonic_distances(pb.ts, Q[few]),
    )
    assert len(P) > 3 and sets_f.shape[1:] == (3, 2) and len(sets_f) >= 1
    for one in sets_f:
        assert len(set(one[:, 1].tolist())) == 3 and np.all(np.isin(one[:, 1], Q[few]))


def test_pointwise_descent_matches_the_exhaustive_search(
    figure_source, figure_permuted, monkeypatch
):
    # large pairs: exhaustive search on samples, then descent on the target's edges;
    # oracle: the exhaustive search of every vertex
    from hkmatch import propagation

    tgt, truth = figure_permuted
    pb = _Problem(figure_source, tgt, K_FIGURE, 16, None)
    k = 20
    mass = figure_source.laplacian()[1].diagonal()
    C = pb.ss.evecs[:, :k].T @ (mass[:, None] * pb.ts.evecs[truth, :k])
    C += 0.02 * np.random.default_rng(0).standard_normal(C.shape)  # not exactly on vertices
    exhaustive = _pointwise(pb, C)
    monkeypatch.setattr(propagation, "POINTWISE_DIRECT", 0)
    monkeypatch.setattr(propagation, "POINTWISE_SAMPLES", 200)
    fast = _pointwise(pb, C)
    assert np.mean(fast == exhaustive) > 0.9
    q = pb.ss.evecs[:, :k] @ C

    def residual(m: np.ndarray) -> float:
        return float(np.linalg.norm(q - pb.ts.evecs[m, :k], axis=1).mean())

    assert residual(exhaustive) <= residual(fast) < 1.02 * residual(exhaustive)
    # rows: only those are mapped, the rest hold a placeholder
    rows = np.arange(0, figure_source.n_vertices, 7)
    part = _pointwise(pb, C, rows)
    np.testing.assert_array_equal(part[rows], exhaustive[rows])


def test_wave_kernel_signature_against_its_formula(small_sphere):
    """WKS(x, e) = Σ_j φ_j(x)² g_e(λ_j) / Σ_j g_e(λ_j), evaluated one energy at a time."""
    spec = small_sphere.spectrum(40)
    before = spec.evecs.copy()
    W = fmap.wave_kernel_signature(spec)
    assert W.shape == (small_sphere.n_vertices, fmap.WKS_ENERGIES // fmap.WKS_EVERY)
    np.testing.assert_array_equal(spec.evecs, before)  # squared in a copy, not in place
    lam, phi = spec.evals[1:], spec.evecs[:, 1:]  # λ_0 = 0 is left out
    grid = np.linspace(np.log(lam[0]), np.log(lam[-1]), fmap.WKS_ENERGIES)
    sigma = fmap.WKS_SIGMA * (grid[1] - grid[0])
    for col, e in enumerate(grid[:: fmap.WKS_EVERY]):
        g = np.exp(-((e - np.log(lam)) ** 2) / (2 * sigma**2))
        np.testing.assert_allclose(W[:, col], phi**2 @ g / g.sum(), rtol=1e-12, atol=1e-14)
    # band-pass averages of φ_j²: M-weighted means are 1 / area = 1
    m = small_sphere.laplacian()[1].diagonal()
    np.testing.assert_allclose(m @ W, 1.0, rtol=1e-9)


def test_wave_kernel_signature_is_intrinsic(figure_source, figure_permuted):
    """The same on a permuted copy, vertex for vertex (up to eigenvector signs: squared)."""
    tgt, truth = figure_permuted
    a = fmap.wave_kernel_signature(figure_source.spectrum(K_FIGURE))
    b = fmap.wave_kernel_signature(tgt.spectrum(K_FIGURE))
    np.testing.assert_allclose(b[truth], a, rtol=1e-5, atol=1e-6 * float(np.abs(a).max()))


def test_descriptor_fit_recovers_a_permuted_copy(figure_source, figure_permuted):
    """The landmark-free candidate: WKS descriptors and the orientation term alone."""
    tgt, truth = figure_permuted
    pb = _Problem(figure_source, tgt, K_FIGURE, 16, None)
    ws, wt = fmap.wave_kernel_signature(pb.ss), fmap.wave_kernel_signature(pb.ts)
    C = fmap.fit_descriptors(figure_source, tgt, pb.ss, pb.ts, ws, wt, orientation=1)
    assert C.shape == (fmap.FIT_K, fmap.FIT_K)
    err = float(np.mean(hkmatch.geodesic_error(tgt, _pointwise(pb, C), truth)))
    assert err < 0.02
    # and fit() is fit_descriptors() of the landmark heat kernels
    lm = np.stack([np.array([2, 1019]), truth[[2, 1019]]], axis=1)
    t = fmap.descriptor_times(pb.times)
    Ds = fmap.landmark_descriptors(figure_source, pb.ss, lm[:, 0], t)
    Dt = fmap.landmark_descriptors(tgt, pb.ts, lm[:, 1], t)
    np.testing.assert_array_equal(
        fmap.fit(figure_source, tgt, pb.ss, pb.ts, lm, t),
        fmap.fit_descriptors(figure_source, tgt, pb.ss, pb.ts, Ds, Dt),
    )


def test_fit_sets_is_fit_of_every_set(figure_source, figure_permuted):
    """Sets sharing landmarks share their columns' work, and give fit()'s maps to rounding."""
    tgt, truth = figure_permuted
    pb = _Problem(figure_source, tgt, K_FIGURE, 16, None)
    t = fmap.descriptor_times(pb.times)
    src_lm = np.array([2, 1019, 1160, 1989])
    sets = [
        np.stack([src_lm, truth[src_lm]], axis=1),
        np.stack([src_lm, truth[src_lm[[1, 0, 2, 3]]]], axis=1),  # two target landmarks swapped
        np.stack([src_lm[:3], truth[src_lm[:3]]], axis=1),  # a subset
        np.stack([src_lm[::-1], truth[src_lm[::-1]]], axis=1),  # another column order
    ]
    for sign in (1, -1, 0):
        got = fmap.fit_sets(figure_source, tgt, pb.ss, pb.ts, sets, t, orientation=sign)
        assert len(got) == len(sets)
        for lm, C in zip(sets, got):
            want = fmap.fit(figure_source, tgt, pb.ss, pb.ts, lm, t, orientation=sign)
            np.testing.assert_allclose(C, want, rtol=0, atol=1e-9 * np.abs(want).max())
    assert fmap.fit_sets(figure_source, tgt, pb.ss, pb.ts, [], t) == []


def test_match_reports_the_descriptor_candidate(figure_source, figure_permuted, monkeypatch):
    """When every landmark fit is useless the landmark-free candidate wins, and says so."""
    from hkmatch import choice

    tgt, truth = figure_permuted

    def useless(source, target, ss, ts, sets, times, *, k=fmap.FIT_K, orientation=1):
        return [np.zeros((k, k)) for _ in sets]  # every vertex collapses onto one target vertex

    monkeypatch.setattr(choice.fmap, "fit_sets", useless)
    m = hkmatch.match(figure_source, tgt, k=K_FIGURE)
    assert m.origin == "descriptors"
    err = float(np.mean(hkmatch.geodesic_error(tgt, m.map, truth)))
    assert err < 0.01
    # its landmarks are the lowest-energy set's source points and their images
    best = m.solutions["landmarks"][0]
    np.testing.assert_array_equal(m.landmarks[:, 0], best[:, 0])
    np.testing.assert_array_equal(m.landmarks[:, 1], m.map[best[:, 0]])
    assert np.isfinite(m.energy) and np.all(np.isfinite(m.distance[m.map >= 0]))
    assert m.orientation > 0.9


def test_landmark_descriptors_are_the_scaled_heat_kernel_columns(small_sphere):
    s = small_sphere
    spec = s.spectrum(20)
    ids = np.array([0, 7, 11])
    times = np.array([0.01, 0.05, 0.2])
    D = fmap.landmark_descriptors(s, spec, ids, times)
    hk = hkmatch.heat_kernel(s, ids, np.arange(s.n_vertices), times, spec)  # (T, L, n)
    assert D.shape == (s.n_vertices, len(ids) * len(times))
    for j, t in enumerate(times):
        for i in range(len(ids)):
            np.testing.assert_allclose(D[:, j * len(ids) + i], t * hk[j, i], rtol=1e-12, atol=1e-15)
    # and the heat kernel itself against its definition
    phi, lam = spec.evecs, spec.evals
    want = np.einsum("k,ak,bk->ab", np.exp(-0.05 * lam), phi[ids], phi)
    np.testing.assert_allclose(hk[1], want, rtol=1e-12, atol=1e-15)


def test_orientation_operators_core_is_thread_independent_and_checks_input(small_sphere):
    s = small_sphere
    spec = s.spectrum(20)
    F, _, _ = fmap._face_frame(s)
    f = np.ascontiguousarray(spec.evecs[:, 3:6] + 0.3 * s.V_normalized)
    one = _core.orientation_operators(F, spec.evecs, f, 10, threads=1)
    three = _core.orientation_operators(F, spec.evecs, f, 10, threads=3)
    np.testing.assert_array_equal(one, three)
    np.testing.assert_array_equal(one, fmap.orientation_operators(s, spec, f, 10))
    with pytest.raises(ValueError, match=r"`k` must be in 1..=20"):
        _core.orientation_operators(F, spec.evecs, f, 21)
    bad = F.copy()
    bad[3, 1] = s.n_vertices
    with pytest.raises(ValueError, match=f"vertex id {s.n_vertices}"):
        _core.orientation_operators(bad, spec.evecs, f, 10)
    with pytest.raises(ValueError, match=r"`descriptors` must have one row per eigenvector row"):
        _core.orientation_operators(F, spec.evecs, f[:-1], 10)
    with pytest.raises(ValueError, match=r"`faces` must have shape \(m, 3\)"):
        _core.orientation_operators(np.ascontiguousarray(F[:, :2]), spec.evecs, f, 10)
    nan = f.copy()
    nan[7, 2] = np.nan
    with pytest.raises(ValueError, match=r"`descriptors` must be finite"):
        _core.orientation_operators(F, spec.evecs, nan, 10)


def test_solve_is_the_least_squares_minimiser_of_the_three_terms(monkeypatch):
    """The normal equations (Kronecker products) against lstsq on the stacked residuals."""
    solves = []
    rng = np.random.default_rng(3)
    k, d = 5, 4
    As, At = rng.standard_normal((k, d)), rng.standard_normal((k, d))
    ls, lt = np.sort(rng.random(k)) * 3, np.sort(rng.random(k)) * 2
    Os, Ot = rng.standard_normal((d, k, k)), rng.standard_normal((d, k, k))
    top = max(ls.max(), lt.max())
    scale = np.mean([np.linalg.norm(o) for o in Os])
    for sign in (1, -1, 0):

        def residual(C, sign=sign):
            r = [(C @ At - As).ravel()]
            r.append(
                np.sqrt(fmap.W_LAPLACIAN * d) * ((C @ np.diag(lt) - np.diag(ls) @ C) / top).ravel()
            )
            if sign:
                w = np.sqrt(fmap.W_ORIENTATION) / scale
                r += [w * (C @ o_t - sign * o_s @ C).ravel() for o_t, o_s in zip(Ot, Os)]
            return np.concatenate(r)

        # the residual is affine in C: its matrix column by column, its offset at C = 0
        b = -residual(np.zeros((k, k)))
        cols = []
        for j in range(k * k):
            E = np.zeros(k * k)
            E[j] = 1.0
            cols.append(residual(E.reshape(k, k)) + b)
        want = np.linalg.lstsq(np.stack(cols, axis=1), b, rcond=None)[0].reshape(k, k)
        got = fmap._solve(As, At, ls, lt, k, sign, (Os, Ot) if sign else None)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-8 * np.abs(want).max())
        solves.append(got)

    # a matrix Cholesky finds not positive definite goes to the general solve, same answer
    def refuse(*args, **kwargs):
        raise np.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(fmap, "cho_factor", refuse)
    for sign, want in zip((1, -1, 0), solves):
        got = fmap._solve(As, At, ls, lt, k, sign, (Os, Ot) if sign else None)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_orientation_operators_on_a_part_of_the_faces(figure_source):
    """``max_faces``: every face when there are no more (the same operators); fewer, an
    area-weighted estimate from faces spread over the surface, close to the full integral."""
    from hkmatch import fmap

    sp = figure_source.spectrum(K_FIGURE)
    w = fmap.wave_kernel_signature(sp)
    full = fmap.orientation_operators(figure_source, sp, w, 20)
    n_faces = len(fmap._face_frame(figure_source)[0])
    same = fmap.orientation_operators(figure_source, sp, w, 20, max_faces=n_faces)
    np.testing.assert_array_equal(same, full)
    part = fmap.orientation_operators(figure_source, sp, w, 20, max_faces=(3 * n_faces) // 4)
    rel = np.linalg.norm(part - full) / np.linalg.norm(full)
    assert 0 < rel < 0.1
    # the area ratio scales the estimate: without it the part's sum is ~3/4 of the whole
    assert abs(np.linalg.norm(part) / np.linalg.norm(full) - 1) < 0.1


def test_fits_integrate_their_operators_on_at_most_fit_faces(
    figure_source, figure_permuted, monkeypatch
):
    """Up to FIT_FACES faces the fits read every face; above, the operators of the faces
    spread over the surface (the same sample for every call on a shape), and the maps stay
    close to the full integral's."""
    tgt, truth = figure_permuted
    pb = _Problem(figure_source, tgt, K_FIGURE, 16, None)
    t = fmap.descriptor_times(pb.times)
    src_lm = np.array([2, 1019, 1160, 1989])
    sets = [np.stack([src_lm, truth[src_lm]], axis=1)]
    n_faces = len(fmap._face_frame(figure_source)[0])
    assert n_faces <= fmap.FIT_FACES  # the test figure: every face, as before the cap
    full = fmap.fit_sets(figure_source, tgt, pb.ss, pb.ts, sets, t)[0]
    Ds = fmap.landmark_descriptors(figure_source, pb.ss, src_lm, t)
    Dt = fmap.landmark_descriptors(tgt, pb.ts, truth[src_lm], t)
    full_w = fmap.fit_descriptors(figure_source, tgt, pb.ss, pb.ts, Ds, Dt)

    part = (3 * n_faces) // 4
    calls = []
    real = fmap.orientation_operators

    def spy(shape, spectrum, descriptors, k, max_faces=None):
        calls.append(max_faces)
        return real(shape, spectrum, descriptors, k, max_faces=max_faces)

    monkeypatch.setattr(fmap, "FIT_FACES", part)
    monkeypatch.setattr(fmap, "orientation_operators", spy)
    capped = fmap.fit_sets(figure_source, tgt, pb.ss, pb.ts, sets, t)[0]
    capped_w = fmap.fit_descriptors(figure_source, tgt, pb.ss, pb.ts, Ds, Dt)
    assert calls == [part] * 4
    for a, b in ((capped, full), (capped_w, full_w)):
        rel = np.linalg.norm(a - b) / np.linalg.norm(b)
        assert 0 < rel < 0.05
    # the oracle: the same fit with the operators of the sampled faces passed in
    kk = min(fmap.FIT_K, pb.ss.k, pb.ts.k)
    ms = figure_source.laplacian()[1].diagonal()
    mt = tgt.laplacian()[1].diagonal()
    norm = fmap._m_norms(ms, Ds)
    As = pb.ss.evecs[:, :kk].T @ (ms[:, None] * (Ds / norm))
    At = pb.ts.evecs[:, :kk].T @ (mt[:, None] * (Dt / norm))
    ops = (
        real(figure_source, pb.ss, Ds / norm, kk, max_faces=part),
        real(tgt, pb.ts, Dt / norm, kk, max_faces=part),
    )
    want = fmap._solve(As, At, pb.ss.evals, pb.ts.evals, kk, 1, ops)
    np.testing.assert_allclose(capped_w, want, rtol=0, atol=1e-12 * np.abs(want).max())
    # one face sample per shape and size, reused
    pick, scale = fmap._face_sample(figure_source, part)
    assert fmap._face_sample(figure_source, part)[0] is pick
    assert len(pick) == part and scale > 1.0
