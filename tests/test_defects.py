"""Defective but usable meshes: each defect has a documented behaviour, a warning where
something was changed, and a match that stays as good as on the clean mesh.

The defective sources are built from the articulated test figure (``defect_meshes.py``);
the target is always a permuted copy of the clean figure, so the truth is exact.
"""

from __future__ import annotations

import warnings

import hkmatch
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from conftest import K_FIGURE, icosphere, permuted_copy, quiet_shape
from defect_meshes import (
    bowtie,
    duplicate_faces,
    duplicated_random,
    duplicated_seam,
    flip_edges,
    flipped_winding,
    floating_tetrahedron,
    nonmanifold_fin,
)
from hkmatch import InputError, Shape, ShapeWarning
from hkmatch.shape import outward_normals
from hypothesis import given, settings
from hypothesis import strategies as st


@pytest.fixture(scope="module")
def clean(figure_pair):
    V, F = figure_pair.source
    return V, F


@pytest.fixture(scope="module")
def clean_exact(figure_match, figure_permuted):
    """Exact fraction of the automatic match of the clean figure to its permuted copy."""
    return float(np.mean(figure_match.map == figure_permuted[1]))


def _shape(V, F, *expected, **kwargs) -> Shape:
    """Shape(V, F), asserting that ShapeWarnings containing each of ``expected`` came."""
    with pytest.warns(ShapeWarning) as rec:
        s = Shape(V, F, **kwargs)
    text = " | ".join(str(w.message) for w in rec)
    for what in expected:
        assert what in text, text
    return s


def _exact(m, src, truth, n):
    """Exact fraction over the source's referenced vertices; vertex n + i copies i."""
    ref = np.flatnonzero(src.referenced)
    return float(np.mean(m.map[ref] == truth[ref % n]))


# -- coincident (duplicated) vertices --------------------------------------------------
def test_seam_duplicates_are_welded(clean, figure_source):
    V, F = clean
    n = len(V)
    V2, F2 = duplicated_seam(V, F)
    with pytest.warns(ShapeWarning) as rec:
        s = Shape(V2, F2, name="seam")
    msgs = " | ".join(str(w.message) for w in rec)
    seam = np.intersect1d(F2[F2 < n], F2[F2 >= n] - n)  # vertices used by both sides
    assert f"{len(seam)} vertices coincide with a vertex of lower id and were welded" in msgs
    unused = n - len(np.unique(F2[F2 < n])) + n - len(np.unique(F2[F2 >= n]))
    assert f"{unused} vertices are referenced by no triangle" in msgs
    assert "connected components" not in msgs  # welded back into one surface
    # file ids stay; every used copy maps through the lowest id at its position
    assert s.n_vertices == 2 * n and np.array_equal(s.F, F2)
    np.testing.assert_array_equal(s.representative[n + seam], seam)
    used = np.unique(F2)
    assert s.referenced[used].all() and s.referenced.sum() == len(used)
    # the welded surface has the clean spectrum; copies repeat their representative's row
    spec, ref = s.spectrum(20), figure_source.spectrum(20)
    np.testing.assert_allclose(spec.evals, ref.evals, rtol=1e-6, atol=1e-8)
    assert spec.n_zero == 1
    np.testing.assert_array_equal(spec.evecs[n + seam], spec.evecs[seam])
    L, M = s.laplacian()
    assert abs(L[n + seam]).sum() == 0 and np.all(M.diagonal()[n + seam] == 0)
    # the adjacency is that of the welded surface, in file ids
    A = s.adjacency()
    assert (A != A.T).nnz == 0
    i = int(seam[0])
    nb = set(s.representative[A[n + i].indices].tolist())
    assert nb == set(figure_source.adjacency()[i].indices.tolist())


@pytest.mark.parametrize("make", [duplicated_seam, duplicated_random], ids=["seam", "random"])
def test_duplicated_vertices_match_as_the_clean_mesh(clean, figure_permuted, clean_exact, make):
    V, F = clean
    n = len(V)
    target, truth = figure_permuted
    s = _shape(*make(V, F), "welded", name="dup")
    m = hkmatch.match(s, target, k=K_FIGURE)  # (0 % exact before welding)
    assert _exact(m, s, truth, n) >= clean_exact - 0.01
    np.testing.assert_array_equal(m.map[~s.referenced], -1)
    # copies of one vertex map alike
    used = np.flatnonzero(s.referenced)
    np.testing.assert_array_equal(m.map[used], m.map[s.representative[used]])


def test_duplicated_target_vertices_choose_the_lowest_id(clean, figure_source, figure_pair):
    V2, F2, truth = permuted_copy(*clean, seed=7)
    t = _shape(*duplicated_seam(V2, F2), "welded", name="dup-target")
    m = hkmatch.match(figure_source, t, k=K_FIGURE)
    assert np.all(t.referenced[m.map])  # never an unused copy
    assert np.all(t.representative[m.map] == m.map)  # never a welded copy
    same_place = np.all(t.V[m.map] == V2[truth], axis=1)
    assert np.mean(same_place) >= 0.95


def test_unreferenced_coincident_vertex_is_not_welded(clean):
    # a copy that no triangle uses stays unreferenced (mapped to -1)
    V, F = clean
    with pytest.warns(ShapeWarning, match=r"1 vertices are referenced by no triangle"):
        s = Shape(np.vstack([V, V[:1]]), F)
    assert not s.referenced[-1] and s.representative[-1] == len(V)


# -- duplicate faces -------------------------------------------------------------------
def test_duplicate_faces_are_ignored(clean, figure_source, figure_permuted, clean_exact):
    V, F = clean
    V2, F2 = duplicate_faces(V, F)
    with pytest.warns(ShapeWarning, match=rf"{len(F2) - len(F)} duplicate faces .* ignored"):
        s = Shape(V2, F2, name="dupf")
    assert s.area == pytest.approx(figure_source.area)
    L, M = s.laplacian()
    L0, M0 = figure_source.laplacian()
    assert abs(L - L0).max() < 1e-12
    np.testing.assert_allclose(M.diagonal(), M0.diagonal(), rtol=1e-12)
    m = hkmatch.match(s, figure_permuted[0], k=K_FIGURE)  # (5 % exact on a 5k cat before)
    assert _exact(m, s, figure_permuted[1], len(V)) >= clean_exact - 0.01


# -- connected components --------------------------------------------------------------
def test_floating_piece_is_left_out(clean, figure_source, figure_permuted, clean_exact):
    V, F = clean
    n = len(V)
    V2, F2 = floating_tetrahedron(V, F)
    with pytest.warns(ShapeWarning) as rec:
        s = Shape(V2, F2, name="debris")
    (msg,) = [str(w.message) for w in rec]
    assert "1 small connected components (4 vertices, 4 faces, " in msg
    assert "`min_component_area`=0.01" in msg and "mapped to -1" in msg
    assert not s.referenced[n:].any() and s.referenced[:n].all()
    assert s.area == pytest.approx(figure_source.area)  # normalised on the kept surface
    spec = s.spectrum(K_FIGURE)  # one component left: no warning
    assert spec.n_zero == 1
    np.testing.assert_array_equal(spec.evecs[n:], 0.0)
    m = hkmatch.match(s, figure_permuted[0], k=K_FIGURE)  # (0 % exact before)
    np.testing.assert_array_equal(m.map[n:], -1)
    assert np.mean(m.map[:n] == figure_permuted[1]) >= clean_exact - 0.01
    # the piece's vertices are refused as landmarks like unreferenced vertices
    with pytest.raises(InputError, match=rf"source vertex {n}, which no triangle references"):
        hkmatch.match(s, figure_permuted[0], k=K_FIGURE, landmarks=[(n, 0)])


def test_min_component_area_keeps_or_drops(clean):
    V, F = clean
    V2, F2 = floating_tetrahedron(V, F)
    s = Shape(V2, F2, min_component_area=0)  # keep everything: no change, no warning
    assert s.referenced.all()
    with pytest.warns(ShapeWarning, match=r"2 connected components"):
        assert s.spectrum(20).n_zero == 2
    # two equal spheres: both kept at any threshold below 1/2
    Vs, Fs = icosphere(2)
    both = Shape(np.vstack([Vs, Vs + 3.0]), np.vstack([Fs, Fs + len(Vs)]), min_component_area=0.4)
    assert both.referenced.all()
    # a sphere and a small one: the small one goes at 0.3 of the area, not at 0.1
    small = (np.vstack([Vs, 0.5 * Vs + 3.0]), np.vstack([Fs, Fs + len(Vs)]))
    assert Shape(*small, min_component_area=0.1).referenced.all()
    with pytest.warns(ShapeWarning, match=r"1 small connected components \(162 vertices"):
        assert Shape(*small, min_component_area=0.3).referenced.sum() == len(Vs)
    for bad in (-0.1, 1.0, "big", None):
        with pytest.raises(InputError, match=r"`min_component_area` must be a fraction"):
            Shape(Vs, Fs, min_component_area=bad)


# -- winding ---------------------------------------------------------------------------
def test_inconsistent_winding_is_fixed_for_the_normals(
    clean, figure_source, figure_permuted, clean_exact
):
    V, F = clean
    V2, F2 = flipped_winding(V, F)
    n_flipped = int(np.count_nonzero(np.any(F2 != F, axis=1)))
    s = Shape(V2, F2, name="flipped")  # nothing changes for the spectrum: no warning yet
    with pytest.warns(ShapeWarning, match=rf"{n_flipped} of {len(F)} faces were wound against"):
        N = outward_normals(s)
    assert np.array_equal(s.F, F2)  # the file's faces are kept
    assert trimesh.Trimesh(V, s.oriented_faces(), process=False).is_winding_consistent
    np.testing.assert_allclose(N, outward_normals(figure_source), atol=1e-12)
    m = hkmatch.match(s, figure_permuted[0], k=K_FIGURE)
    assert m.orientation > 0.5
    assert np.mean(m.map == figure_permuted[1]) >= clean_exact - 0.01


def test_mostly_flipped_winding_keeps_the_majority_then_points_outwards(clean, figure_source):
    V, F = clean
    V2, F2 = flipped_winding(V, F, fraction=0.8, seed=1)
    s = Shape(V2, F2)
    with pytest.warns(ShapeWarning, match=r"faces were wound against their neighbours"):
        N = outward_normals(s)
    # most faces were reversed, so the consistent winding points inwards: the signed
    # volume turns the normals outwards again
    np.testing.assert_allclose(N, outward_normals(figure_source), atol=1e-12)


def test_inward_wound_mesh_needs_no_change(clean, figure_source):
    V, F = clean
    s = Shape(V, F[:, ::-1])
    np.testing.assert_allclose(outward_normals(s), outward_normals(figure_source), atol=1e-12)


def test_orientation_is_per_component():
    # two spheres, the second wound inwards: each points outwards on its own
    Vs, Fs = icosphere(2)
    V = np.vstack([Vs, Vs + 3.0])
    s = Shape(V, np.vstack([Fs, Fs[:, ::-1] + len(Vs)]))
    N = outward_normals(s)
    centre = np.where(np.arange(len(V))[:, None] < len(Vs), 0.0, 3.0)
    assert np.all(np.einsum("ij,ij->i", N, V - centre) > 0.9)


def _moebius(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    V = []
    for w in (-0.3, 0.3):
        V.append(
            np.c_[
                (1 + w * np.cos(t / 2)) * np.cos(t),
                (1 + w * np.cos(t / 2)) * np.sin(t),
                w * np.sin(t / 2),
            ]
        )
    V = np.vstack(V)
    F = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, i + n  # the inner/outer rows swap where the strip closes
        c, d = (j, j + n) if j else (n, 0)
        F += [(a, c, b), (b, c, d)]
    return V, np.array(F)


def test_non_orientable_component_is_reported():
    V, F = _moebius()
    s = Shape(V, F, name="moebius")
    with pytest.warns(ShapeWarning, match=rf"{len(F)} faces lie on non-orientable components"):
        s.vertex_normals()


def _orient_oracle(F, areas):
    """The winding repair as first written (a lexsort of (lo, hi) half-edges, the set of
    every face from a second connected-components pass on the face graph): the oracle
    of ``shape._orient``'s labelling, with its area vote ``shape._wind``."""
    from hkmatch.shape import _wind
    from scipy.sparse import csgraph

    m = len(F)
    a = F.reshape(-1)
    b = F[:, [1, 2, 0]].reshape(-1)
    face = np.repeat(np.arange(m), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    forward = a < b
    order = np.lexsort((hi, lo))
    lo, hi, face, forward = lo[order], hi[order], face[order], forward[order]
    start = np.r_[True, (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])]
    gid = np.cumsum(start) - 1
    size = np.bincount(gid)
    first = np.flatnonzero(start)
    pair = first[size[gid[first]] == 2]
    f, g = face[pair], face[pair + 1]
    same = forward[pair] == forward[pair + 1]
    u = np.concatenate([f, f + m])
    v = np.concatenate([np.where(same, g + m, g), np.where(same, g, g + m)])
    G = sp.coo_matrix((np.ones(len(u), dtype=bool), (u, v)), shape=(2 * m, 2 * m))
    _, lab = csgraph.connected_components(G, directed=False)
    H = sp.coo_matrix((np.ones(len(f), dtype=bool), (f, g)), shape=(m, m))
    _, comp = csgraph.connected_components(H, directed=False)
    # the area vote on these labels is shared: what the oracle checks is the labelling
    return _wind(F, areas, lab, comp)


def test_winding_repair_matches_its_oracle(clean):
    """Flipped faces on several components, a Möbius strip, non-manifold fins, isolated
    faces and vertex ids stored out of order: the same faces re-wound, the same counts."""
    from hkmatch.laplacian import face_areas
    from hkmatch.shape import _orient

    V, F = clean
    rng = np.random.default_rng(5)
    Vm, Fm = _moebius()
    Vf, Ff = nonmanifold_fin(V, F)
    cases = [
        (V, F),
        flipped_winding(V, F, fraction=0.3, seed=1),
        flipped_winding(V, F, fraction=0.7, seed=2),
        (Vm, Fm),
        (Vf, Ff),
        # two copies, one inside out, plus the strip and an isolated triangle
        (
            np.vstack([V, V + 3.0, Vm + 9.0]),
            np.vstack([F, F[:, ::-1] + len(V), Fm + 2 * len(V), [[0, len(V), 2 * len(V)]]]),
        ),
    ]
    for Vc, Fc in list(cases):
        perm = rng.permutation(len(Vc))  # ids out of order
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(Vc))
        cases.append((Vc[perm], inv[Fc]))
    for Vc, Fc in cases:
        Fc = np.asarray(Fc, dtype=np.int64)
        areas = face_areas(Vc, Fc)
        got, want = _orient(Fc, areas), _orient_oracle(Fc, areas)
        np.testing.assert_array_equal(got[0], want[0])
        assert got[1:] == want[1:]
    # the repair does something on these: faces turned, a non-orientable part found
    assert _orient(cases[1][1], face_areas(*cases[1]))[1] > 0
    assert _orient(Fm, face_areas(Vm, Fm))[2] == len(Fm)
    assert _orient(F[:0], np.zeros(0))[0].shape == (0, 3)


# -- non-manifold ----------------------------------------------------------------------
@pytest.mark.parametrize("make", [nonmanifold_fin, bowtie], ids=["fin", "bowtie"])
def test_non_manifold_parts_are_used_as_they_are(clean, figure_permuted, make):
    V, F = clean
    n = len(V)
    V2, F2 = make(V, F)
    s = Shape(V2, F2)  # nothing to change: no warning
    assert s.referenced.all()
    spec = s.spectrum(K_FIGURE)
    assert np.all(np.isfinite(spec.evecs)) and spec.n_zero == 1
    L, _ = s.laplacian()
    assert abs(L - L.T).max() < 1e-12 and sp.linalg.eigsh(L, 1, which="SA")[0][0] > -1e-9
    m = hkmatch.match(s, figure_permuted[0], k=K_FIGURE)
    err = hkmatch.geodesic_error(figure_permuted[0], m.map[:n], figure_permuted[1])
    # the bowtie's apex becomes a feature; the ZoomOut refinement then turns a small
    # region around (0.0162 measured with the landmark-set search; 0.0076 before the
    # refinement): a known limitation, see the README
    assert float(np.mean(err)) < (0.02 if make is bowtie else 0.01)


def test_defects_together(clean, figure_permuted, clean_exact):
    # a seam, a floating piece, duplicate faces and flipped faces in one file
    V, F = clean
    n = len(V)
    V2, F2 = duplicated_seam(*flipped_winding(V, F))
    V3, F3 = floating_tetrahedron(V2, F2)
    F3 = np.vstack([F3, F3[:50]])
    with pytest.warns(ShapeWarning) as rec:
        s = Shape(V3, F3, name="scan")
        m = hkmatch.match(s, figure_permuted[0], k=K_FIGURE)
    text = " | ".join(str(w.message) for w in rec)
    for what in ("welded", "50 duplicate faces", "small connected components", "wound against"):
        assert what in text
    ref = np.flatnonzero(s.referenced)
    assert ref.max() < 2 * n
    assert float(np.mean(m.map[ref] == figure_permuted[1][ref % n])) >= clean_exact - 0.01
    np.testing.assert_array_equal(m.map[2 * n :], -1)


def test_quiet_shape_still_welds(clean):
    V, F = clean
    s = quiet_shape(*duplicated_seam(V, F))
    assert (s.representative != np.arange(s.n_vertices))[s.referenced].any()


# -- needle triangles: the robust Laplacian ----------------------------------------------
def test_robust_laplacian_needs_its_package(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "robust_laplacian", None)  # import fails
    s = Shape(*icosphere(2), name="needles", laplacian="robust")
    with pytest.raises(InputError, match=r"^needles: laplacian='robust' needs the optional"):
        s.laplacian()
    with pytest.raises(InputError, match=r"`laplacian` must be one of 'cotangent', 'robust'"):
        Shape(*icosphere(2), laplacian="cot")


def test_robust_laplacian_on_a_delaunay_mesh_is_the_cotangent_one():
    pytest.importorskip("robust_laplacian")
    V, F = icosphere(3)
    cot, rob = Shape(V, F), Shape(V, F, laplacian="robust")
    L0, M0 = cot.laplacian()
    L1, M1 = rob.laplacian()
    assert abs(L1 - L0).max() < 1e-3 * abs(L0).max()
    np.testing.assert_allclose(M1.diagonal().sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(rob.spectrum(10).evals, cot.spectrum(10).evals, rtol=1e-3, atol=1e-6)
    assert rob._cache_key(10) != cot._cache_key(10)


def test_robust_laplacian_stays_positive_on_needle_triangles(clean, figure_source):
    pytest.importorskip("robust_laplacian")
    V, F = clean
    F2 = flip_edges(V, F, 0.2)  # a fifth of the edges flipped: needles, obtuse angles
    cot, rob = Shape(V, F2), Shape(V, F2, laplacian="robust")
    off = lambda L: (L - sp.diags(L.diagonal())).tocsr()  # noqa: E731
    assert off(cot.laplacian()[0]).max() > 0  # negative cotangent weights
    assert off(rob.laplacian()[0]).max() <= 1e-12  # never with the robust one
    # the low spectrum hardly depends on the triangulation: both stay within about 1 %
    # of the clean mesh's here (the robust one is not closer: measured 1.1 % and 1.05 %)
    ref = figure_source.spectrum(20).evals[1:]
    for s in (cot, rob):
        assert np.abs(s.spectrum(20).evals[1:] / ref - 1).mean() < 0.03


def test_robust_laplacian_with_defects(clean):
    pytest.importorskip("robust_laplacian")
    V, F = clean
    n = len(V)
    s = _shape(*floating_tetrahedron(*duplicated_seam(V, F)), "welded", laplacian="robust")
    spec = s.spectrum(20)
    assert spec.n_zero == 1 and np.all(np.isfinite(spec.evecs))
    np.testing.assert_array_equal(spec.evecs[2 * n :], 0.0)
    copies = np.flatnonzero(s.referenced & (s.representative != np.arange(s.n_vertices)))
    np.testing.assert_array_equal(spec.evecs[copies], spec.evecs[s.representative[copies]])


def test_all_degenerate_triangles_are_refused():
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 1e-13], [3, 0, 0]], dtype=np.float64)
    with pytest.raises(InputError, match=r"^slivers: every triangle is degenerate"):
        Shape(V, [[0, 1, 2], [1, 2, 3]], name="slivers")


def test_dropped_component_counts_include_welded_copies(clean):
    V, F = clean
    n = len(V)
    V2, F2 = floating_tetrahedron(V, F)
    # the tetrahedron's first corner written twice, one face using the copy
    V3 = np.vstack([V2, V2[n]])
    F3 = F2.copy()
    assert F3[-4, 0] == n
    F3[-4, 0] = len(V2)
    s = _shape(V3, F3, "1 vertices coincide", "1 small connected components (5 vertices, 4 faces")
    assert not s.referenced[n:].any()


@settings(max_examples=80, deadline=None, database=None)
@given(
    n=st.integers(3, 25),
    m=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
    dup=st.floats(0, 0.5),
)
def test_random_soups_give_a_usable_shape_or_an_input_error(n, m, seed, dup):
    # random vertices (some coincident, on a coarse grid) and random triangles
    # (repeated ids, duplicates, any winding): never another exception, and a Shape
    # whose derived arrays are consistent
    rng = np.random.default_rng(seed)
    V = rng.integers(0, 4, (n, 3)).astype(np.float64)
    copies = rng.random(n) < dup
    V[copies] = V[rng.integers(0, n, int(copies.sum()))]
    F = rng.integers(0, n, (m, 3))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShapeWarning)
            s = Shape(V, F)
            L, M = s.laplacian()
            N = outward_normals(s)
    except InputError:
        return
    assert s.area > 0 and s.referenced.any()
    rep = s.representative
    assert np.all(rep <= np.arange(n)) and np.all(rep[rep] == rep)
    assert np.all(V[rep] == V)
    assert np.all(np.isfinite(L.data)) and abs(L - L.T).max() < 1e-9
    assert np.all(M.diagonal()[~s._active] == 0) and np.all(M.diagonal()[s._active] > 0)
    assert np.all(np.isfinite(N))
    Fo = s.oriented_faces()
    assert sorted(map(tuple, np.sort(Fo, axis=1).tolist())) == sorted(
        map(tuple, np.sort(s._faces, axis=1).tolist())
    )
    A = s.adjacency()
    assert (A != A.T).nnz == 0 and not A.diagonal().any()
    if int(s._active.sum()) > 3:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShapeWarning)
            spec = s.spectrum(2)
        assert np.all(np.isfinite(spec.evecs)) and np.all(spec.evecs[~s.referenced] == 0)
