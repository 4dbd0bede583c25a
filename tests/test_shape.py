"""Shapes: input, validation, Laplacian, spectrum, disk cache, heat kernel, features."""

from __future__ import annotations

import math

import hkmatch
import numpy as np
import pytest
import scipy.linalg
import trimesh
from conftest import bumpy_sphere, icosphere, quiet_shape
from hkmatch import InputError, Shape, ShapeWarning
from hkmatch.laplacian import cotangent_laplacian, face_areas, face_normals, mass_matrix
from hkmatch.shape import Spectrum


@pytest.fixture(scope="module")
def sphere3() -> Shape:
    V, F = icosphere(3)
    return Shape(V, F, name="sphere3")


def _export(V, F, path):
    trimesh.Trimesh(V, F, process=False).export(str(path))
    return path


def _wavy(n_subdiv=2, seed=0):
    """A slightly irregular sphere (no repeated eigenvalues to worry about)."""
    V, F = icosphere(n_subdiv)
    rng = np.random.default_rng(seed)
    return V * (1 + 0.05 * rng.standard_normal(len(V)))[:, None], F


# -- input -------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".off", ".ply", ".obj"])
def test_load_keeps_file_vertex_ids(tmp_path, suffix):
    V, F = _wavy()
    # a duplicate, coincident vertex that trimesh's default processing would merge:
    # vertex n is a copy of vertex F[0, 0] and takes its place in face 0
    n = len(V)
    _orig_first = int(F[0, 0])
    V = np.vstack([V, V[F[0, 0]]])
    F = F.copy()
    F[0, 0] = n
    assert len(trimesh.Trimesh(V, F).vertices) == n  # (process=True merges it)
    path = _export(V, F, tmp_path / f"mesh{suffix}")
    with pytest.warns(ShapeWarning, match=r"1 vertices coincide with a vertex of lower id"):
        s = Shape.load(path)
    assert s.n_vertices == n + 1
    # ... and is welded for the computation only: it maps like the vertex it copies
    assert s.representative[n] == _orig_first and s.referenced[n]
    np.testing.assert_allclose(s.V, V, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(s.F, F)
    assert s.V.dtype == np.float64 and s.F.dtype == np.int64
    assert s.name == "mesh" and s.path == path
    # the path is accepted wherever a shape is
    with pytest.warns(ShapeWarning, match=r"coincide"):
        assert hkmatch.as_shape(str(path)).n_vertices == n + 1


def test_load_stl_rebuilds_shared_vertices(tmp_path):
    # STL stores a triangle soup: a loader must weld the coincident corners back into
    # shared vertices, otherwise every triangle is its own connected component
    V, F = _wavy()
    path = _export(V, F, tmp_path / "mesh.stl")
    s = Shape.load(path)
    assert s.n_vertices == len(V)
    assert s.n_faces == len(F)
    assert np.unique(s.components()).size == 1
    # same geometry: every loaded triangle is one of the written triangles
    key = lambda VV, FF: {tuple(np.round(VV[f], 5).ravel()) for f in FF}  # noqa: E731
    assert key(s.V, s.F) == key(V, F)


def test_from_trimesh_and_arrays_agree():
    V, F = _wavy()
    a = Shape(V, F)
    b = Shape.from_trimesh(trimesh.Trimesh(V, F, process=False))
    c = hkmatch.as_shape((V.tolist(), F.tolist()))
    d = hkmatch.as_shape(trimesh.Trimesh(V, F, process=False))
    for s in (b, c, d):
        np.testing.assert_array_equal(s.V, a.V)
        np.testing.assert_array_equal(s.F, a.F)
    assert hkmatch.as_shape(a) is a
    assert a.area == pytest.approx(float(face_areas(V, F).sum()))
    np.testing.assert_allclose(face_areas(a.V_normalized, a.F).sum(), 1.0)


def test_face_areas_and_normals_equal_the_cross_product_bit_for_bit():
    # the per-coordinate fast path against the textbook formula (its oracle), on
    # random triangles at several scales, with degenerate and repeated-vertex ones
    rng = np.random.default_rng(3)
    V = rng.normal(size=(500, 3)) * 10.0 ** rng.integers(-6, 6, size=(500, 1))
    F = rng.integers(0, 500, size=(3000, 3))
    F[:10, 1] = F[:10, 0]  # two corners the same: area 0
    V[F[10:20, 2]] = 0.5 * (V[F[10:20, 0]] + V[F[10:20, 1]])  # collinear
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    oracle = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    got = face_areas(V, F)
    np.testing.assert_array_equal(got, oracle)
    assert got.dtype == np.float64 and got.shape == (3000,)
    assert np.all(got[:10] == 0.0) and np.all(got[10:20] < 1e-9 * got.max())
    assert face_areas(V, F[:0]).shape == (0,)
    np.testing.assert_array_equal(face_areas(V, F.astype(np.int32)), oracle)
    # the normals they come from: np.cross of the two edges, bit for bit
    np.testing.assert_array_equal(face_normals(V, F), np.cross(e1, e2))
    assert face_normals(V, F[:0]).shape == (0, 3)


def test_vertex_normals_equal_the_corner_sums_bit_for_bit():
    # the bincount fast path against np.add.at corner by corner (its oracle), on a
    # bumpy sphere with its ids out of order and four vertices that take no part
    V, F = bumpy_sphere([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [0.3, 0.2], subdivisions=2)
    rng = np.random.default_rng(4)
    perm = rng.permutation(len(V))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(V))
    V, F = V[perm], inv[F]
    V = np.vstack([V, [[5.0, 5.0, 5.0]], V[F[:3, 0]]])  # unreferenced (three coincident)
    s = quiet_shape(V, F)
    Vs, Fo = s.V, s.oriented_faces()
    fn = np.cross(Vs[Fo[:, 1]] - Vs[Fo[:, 0]], Vs[Fo[:, 2]] - Vs[Fo[:, 0]])
    vn = np.zeros_like(Vs)
    for c in range(3):
        np.add.at(vn, Fo[:, c], fn)
    vn = vn[s.representative]
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    want = vn / np.where(norm > 0, norm, 1.0)
    got = s.vertex_normals()
    np.testing.assert_array_equal(got, want)
    assert np.all(got[len(perm) :] == 0.0)  # take no part
    np.testing.assert_allclose(np.linalg.norm(got[: len(perm)], axis=1), 1.0)


# -- bad input ---------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates(bad):
    V, F = icosphere(1)
    V[5, 1] = bad
    with pytest.raises(InputError, match=r"`V` has non-finite coordinates.*vertex 5"):
        Shape(V, F)


def test_face_id_out_of_range():
    V, F = icosphere(1)
    F[3, 1] = len(V)
    with pytest.raises(InputError, match=rf"`F` refers to vertex {len(V)}.*only {len(V)} vertices"):
        Shape(V, F)


def test_face_id_negative():
    V, F = icosphere(1)
    F[3, 1] = -1
    with pytest.raises(InputError, match=r"`F` has a negative vertex id \(-1\)"):
        Shape(V, F)


def test_non_triangular_faces_array():
    V, F = icosphere(1)
    with pytest.raises(InputError, match=r"`F` must have shape \(m, 3\).*triangles.*\(80, 4\)"):
        Shape(V, np.c_[F, F[:, 0]])


def test_non_triangular_faces_off_file(tmp_path):
    path = tmp_path / "quad.off"
    path.write_text("OFF\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 0 1\n4 0 1 2 3\n3 1 4 2\n")
    with pytest.raises(InputError, match=r"quad\.off.*triang"):
        Shape.load(path)


def test_empty_mesh():
    with pytest.raises(InputError, match=r"the mesh is empty \(0 vertices, 0 faces\)"):
        Shape(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    V, _ = icosphere(1)
    with pytest.raises(InputError, match=r"empty"):
        Shape(V, np.zeros((0, 3), dtype=np.int64))


def test_empty_mesh_file(tmp_path):
    path = tmp_path / "empty.off"
    path.write_text("OFF\n0 0 0\n")
    with pytest.raises(InputError, match=r"empty\.off.*the mesh is empty"):
        Shape.load(path)


def test_bad_file_content_names_the_file(tmp_path):
    # a message about a file's content names the file, not only its stem
    path = tmp_path / "holey.off"
    path.write_text("OFF\n3 1 0\n0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(InputError, match=r"holey\.off.*non-finite coordinates"):
        Shape.load(path)
    path = tmp_path / "range.off"
    path.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(InputError, match=r"range\.off"):
        Shape.load(path)


def test_missing_path(tmp_path):
    path = tmp_path / "nope.off"
    with pytest.raises(InputError, match=r"nope\.off: no such file"):
        Shape.load(path)
    with pytest.raises(InputError, match=r"nope\.off: no such file"):
        hkmatch.match(path, icosphere(1), k=10)


def test_directory_is_not_a_mesh(tmp_path):
    d = tmp_path / "dir.off"
    d.mkdir()
    with pytest.raises(InputError, match=r"dir\.off: is a directory"):
        Shape.load(d)


def test_garbage_file_is_not_a_mesh(tmp_path):
    path = tmp_path / "x.off"
    path.write_text("this is not\na mesh at all\n")
    with pytest.raises(InputError, match=r"x\.off: cannot be read as a mesh"):
        Shape.load(path)


def test_unsupported_suffix(tmp_path):
    path = tmp_path / "x.txt"
    path.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(InputError, match=r"x\.txt: unsupported mesh format '\.txt'"):
        Shape.load(path)


def test_not_a_shape_object():
    with pytest.raises(InputError, match=r"`target` must be a path, a trimesh\.Trimesh"):
        hkmatch.as_shape(42, "target")


def test_k_too_large(sphere3):
    n = sphere3.n_vertices
    with pytest.raises(InputError, match=rf"`k`={n} is too large.*{n}"):
        sphere3.spectrum(n)
    with pytest.raises(InputError, match=r"`k` must be at least 2"):
        sphere3.spectrum(1)
    with pytest.raises(InputError, match=r"`k` must be an integer"):
        sphere3.spectrum(10.0)
    with pytest.raises(InputError, match=r"`k`=.* is too large"):
        hkmatch.match(sphere3, sphere3, k=n + 5)


def _degenerate_variants():
    V, F = icosphere(2)
    a, b = int(F[0, 0]), int(F[0, 1])
    n = len(V)
    return {
        # a triangle with a repeated vertex id
        "repeated-id": (V, np.vstack([F, [[a, a, b]]])),
        # a sliver: the edge midpoint as third corner (all three corners collinear)
        "collinear": (np.vstack([V, (V[a] + V[b]) / 2]), np.vstack([F, [[a, n, b]]])),
        # a coincident duplicate vertex (common at texture seams) in a flat triangle
        "coincident": (np.vstack([V, V[a]]), np.vstack([F, [[a, n, b]]])),
    }


@pytest.mark.parametrize("variant", ["repeated-id", "collinear", "coincident"])
def test_zero_area_triangles(variant):
    V, F = _degenerate_variants()[variant]
    clean = Shape(*icosphere(2)).spectrum(10)
    if variant == "repeated-id":
        s = Shape(V, F)
    else:  # the extra vertex is used only by the flat triangle: it carries no mass
        unused = r"1 vertices are referenced by no triangle of non-zero"
        with pytest.warns(ShapeWarning, match=unused):
            s = Shape(V, F)
        assert not s.referenced[-1] and s.referenced[:-1].all()
    with pytest.warns(ShapeWarning, match=r"1 zero-area triangles"):
        L, M = s.laplacian()
    assert np.all(np.isfinite(L.data)) and np.all(np.isfinite(M.diagonal()))
    spec = s.spectrum(10)
    assert np.all(np.isfinite(spec.evals)) and np.all(np.isfinite(spec.evecs))
    # the mesh is still one connected surface with the sphere's spectrum
    assert spec.n_zero == 1
    np.testing.assert_allclose(spec.evals[1:6], clean.evals[1:6], rtol=1e-3)
    h = hkmatch.hks(s, hkmatch.default_times(spec, 4), spec)
    assert np.all(np.isfinite(h))


def test_unreferenced_vertices_warn_and_map_to_minus_one(figure_pair, figure_target):
    V, F = figure_pair.source
    n = len(V)
    extra = V[:3] + 10.0
    with pytest.warns(ShapeWarning, match=r"3 vertices are referenced by no triangle"):
        s = Shape(np.vstack([V, extra]), F, name="src")
    m = hkmatch.match(s, figure_target, k=30)
    assert m.map.shape == (n + 3,)
    np.testing.assert_array_equal(m.map[n:], -1)
    assert np.all(np.isinf(m.distance[n:]))
    assert np.all(m.map[:n] >= 0)
    err = hkmatch.geodesic_error(figure_target, m.map[:n], figure_pair.truth)
    assert float(np.mean(err)) < 0.05
    # unreferenced eigenvector rows are zero
    np.testing.assert_array_equal(s.spectrum(30).evecs[n:], 0.0)
    # a landmark on an unreferenced vertex is refused
    with pytest.raises(InputError, match=rf"source vertex {n}, which no triangle references"):
        hkmatch.match(s, figure_target, k=30, landmarks=[(n, 0)])


def test_unreferenced_target_vertices_are_never_chosen(figure_source, figure_pair):
    Vt, Ft = figure_pair.target
    with pytest.warns(ShapeWarning, match=r"2 vertices are referenced by no triangle"):
        t = Shape(np.vstack([Vt, Vt[:2]]), Ft)
    m = hkmatch.match(figure_source, t, k=30)
    assert np.all((m.map >= 0) & (m.map < len(Vt)))


def test_several_components_warn_and_match():
    V, F = icosphere(3)
    V2 = np.vstack([V, 0.5 * V + [3.0, 0.0, 0.0]])
    F2 = np.vstack([F, F + len(V)])
    s = Shape(V2, F2, name="two")
    with pytest.warns(ShapeWarning, match=r"2 connected components"):
        spec = s.spectrum(20)
    assert spec.n_zero == 2
    np.testing.assert_allclose(spec.evals[:2], 0.0, atol=1e-8)
    assert spec.first_nonzero > 1.0
    m = hkmatch.match(s, s, k=20)
    assert m.map.shape == (len(V2),) and np.all(m.map >= 0)
    # heat does not cross components: the map keeps each component on itself
    comp = s.components()
    assert np.mean(comp[m.map] == comp) > 0.99


def test_landmark_ids_out_of_range(sphere3):
    n = sphere3.n_vertices
    with pytest.raises(
        InputError, match=rf"`landmarks \(target ids\)` contains vertex id {n}, outside \[0, {n}\)"
    ):
        hkmatch.match(sphere3, sphere3, k=10, landmarks=[(0, n)])
    with pytest.raises(InputError, match=r"`landmarks \(source ids\)` contains vertex id -1"):
        hkmatch.match(sphere3, sphere3, k=10, landmarks=[(-1, 0)])
    with pytest.raises(InputError, match=r"`landmarks` must be a non-empty list"):
        hkmatch.match(sphere3, sphere3, k=10, landmarks=[(0, 1, 2)])


# -- Laplacian -----------------------------------------------------------------------
def test_laplacian_symmetric_rows_zero_psd():
    s = Shape(*_wavy(2))
    L, M = s.laplacian()
    A = L.toarray()
    np.testing.assert_allclose(A, A.T, atol=1e-12)
    np.testing.assert_allclose(A.sum(axis=1), 0.0, atol=1e-10)
    assert np.linalg.eigvalsh(A).min() > -1e-9
    assert np.all(M.diagonal() > 0)
    np.testing.assert_allclose(M.diagonal().sum(), 1.0)  # area-normalised


def test_cotangent_weights_on_flat_grid():
    # unit squares split along one diagonal: right isosceles triangles (90°, 45°, 45°),
    # so axis edges weigh (cot 45° + cot 45°)/2 = 1, diagonals (cot 90° + cot 90°)/2 = 0:
    # the five-point stencil at interior vertices
    nx = ny = 5
    xs, ys = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    V = np.c_[xs.ravel(), ys.ravel(), np.zeros(nx * ny)]
    idx = np.arange(nx * ny).reshape(nx, ny)
    F = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            F += [(a, b, c), (a, c, d)]
    F = np.array(F)
    L, n_bad = cotangent_laplacian(V, F)
    assert n_bad == 0
    A = L.toarray()
    c = idx[2, 2]
    assert A[c, c] == pytest.approx(4.0)
    for nb in (idx[1, 2], idx[3, 2], idx[2, 1], idx[2, 3]):
        assert A[c, nb] == pytest.approx(-1.0)
    for diag in (idx[1, 1], idx[3, 3], idx[1, 3], idx[3, 1]):
        assert A[c, diag] == pytest.approx(0.0, abs=1e-12)
    # a boundary edge has one triangle: weight cot 45° / 2 = 1/2
    assert A[idx[0, 2], idx[0, 3]] == pytest.approx(-0.5)
    # cotangent weights are scale invariant; mass scales with area
    L2, _ = cotangent_laplacian(3.0 * V, F)
    np.testing.assert_allclose(L2.toarray(), A, atol=1e-12)
    M = mass_matrix(V, F)
    assert M.diagonal().sum() == pytest.approx((nx - 1) * (ny - 1))
    assert M.diagonal()[c] == pytest.approx(6 * 0.5 / 3)  # six incident triangles of area 1/2


def test_cotangent_weights_equilateral():
    h = math.sqrt(3) / 2
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, h, 0], [0.5, -h, 0]], dtype=float)
    F = np.array([[0, 1, 2], [0, 3, 1]])
    A = cotangent_laplacian(V, F)[0].toarray()
    cot60 = 1 / math.sqrt(3)
    assert A[0, 1] == pytest.approx(-cot60)  # interior edge: (cot 60 + cot 60) / 2
    assert A[0, 2] == pytest.approx(-cot60 / 2)  # boundary edge


def test_mass_sums_to_area():
    V, F = _wavy(2)
    M = mass_matrix(V, F)
    assert M.diagonal().sum() == pytest.approx(face_areas(V, F).sum())


def test_spectrum_m_orthonormal_and_eigenpairs(sphere3):
    spec = sphere3.spectrum(30)
    L, M = sphere3.laplacian()
    Phi = spec.evecs
    np.testing.assert_allclose(Phi.T @ (M @ Phi), np.eye(30), atol=1e-8)
    np.testing.assert_allclose(L @ Phi, (M @ Phi) * spec.evals, atol=1e-6 * spec.evals[-1])
    assert np.all(np.diff(spec.evals) >= 0) and spec.evals[0] == pytest.approx(0, abs=1e-8)
    assert spec.n_zero == 1 and spec.k == 30


def test_unit_area_sphere_eigenvalues():
    # radius r with 4π r² = 1: λ_l = l(l+1)/r² = 4π l(l+1), multiplicity 2l+1
    s = Shape(*icosphere(4))  # 2562 vertices: the sparse shift-invert path
    ev = s.spectrum(10).evals
    lam1 = ev[1:4]
    assert np.ptp(lam1) / lam1.mean() < 0.02
    np.testing.assert_allclose(lam1, 8 * np.pi, rtol=0.05)
    np.testing.assert_allclose(ev[4:9], 24 * np.pi, rtol=0.05)
    assert ev[9] > 1.5 * ev[8]  # l = 3 starts there


def test_spectrum_memory_cache_and_smaller_k(sphere3):
    a = sphere3.spectrum(20)
    assert sphere3.spectrum(20) is a
    b = sphere3.spectrum(10)
    np.testing.assert_array_equal(b.evals, a.evals[:10])
    np.testing.assert_array_equal(b.evecs, a.evecs[:, :10])


# -- disk cache ----------------------------------------------------------------------
def _forbid_compute(monkeypatch):
    def boom(self, k, *args, **kwargs):
        raise AssertionError("the spectrum was recomputed")

    monkeypatch.setattr(Shape, "_compute_spectrum", boom)


def test_disk_cache_is_read_back(tmp_path, monkeypatch):
    V, F = _wavy(2)
    first = Shape(V, F, cache_dir=tmp_path).spectrum(12)
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*"))
    _forbid_compute(monkeypatch)
    second = Shape(V.copy(), F.copy(), cache_dir=tmp_path).spectrum(12)
    np.testing.assert_array_equal(second.evals, first.evals)
    np.testing.assert_array_equal(second.evecs, first.evecs)
    assert second.n_zero == first.n_zero
    # another k or other vertices is another key
    with pytest.raises(AssertionError, match="recomputed"):
        Shape(V, F, cache_dir=tmp_path).spectrum(11)
    with pytest.raises(AssertionError, match="recomputed"):
        Shape(V * 1.0001, F, cache_dir=tmp_path).spectrum(12)


def test_disk_cache_argument_of_spectrum(tmp_path, monkeypatch):
    V, F = _wavy(2)
    Shape(V, F).spectrum(12, cache_dir=tmp_path)
    _forbid_compute(monkeypatch)
    Shape(V, F).spectrum(12, cache_dir=tmp_path)


def test_corrupt_cache_is_ignored_and_rewritten(tmp_path):
    V, F = _wavy(2)
    good = Shape(V, F, cache_dir=tmp_path).spectrum(12)
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(b"not an npz file")
    with pytest.warns(ShapeWarning, match=r"ignoring unreadable spectrum cache file .*recomputing"):
        again = Shape(V, F, cache_dir=tmp_path).spectrum(12)
    np.testing.assert_allclose(again.evals, good.evals)
    # rewritten: a third shape reads it without a warning
    third = Shape(V, F, cache_dir=tmp_path).spectrum(12)
    np.testing.assert_allclose(third.evals, good.evals)
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*"))


def test_cache_with_wrong_shape_is_ignored(tmp_path):
    V, F = _wavy(2)
    Shape(V, F, cache_dir=tmp_path).spectrum(12)
    (path,) = tmp_path.glob("*.npz")
    np.savez(path, evals=np.zeros(12), evecs=np.zeros((5, 12)), n_zero=np.int64(1))
    with pytest.warns(ShapeWarning, match=r"ignoring unreadable spectrum cache"):
        spec = Shape(V, F, cache_dir=tmp_path).spectrum(12)
    assert spec.evecs.shape == (len(V), 12)


def test_cache_env_var(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("HKMATCH_CACHE", str(cache))
    V, F = _wavy(2)
    Shape(V, F).spectrum(12)
    assert len(list(cache.glob("spectrum-*.npz"))) == 1
    _forbid_compute(monkeypatch)
    Shape(V, F).spectrum(12)
    monkeypatch.delenv("HKMATCH_CACHE")
    with pytest.raises(AssertionError, match="recomputed"):
        Shape(V, F).spectrum(12)


def test_cache_write_is_atomic(tmp_path, monkeypatch):
    # a failure while writing leaves neither the target file nor a temporary one
    import hkmatch.shape as shape_mod

    def failing_savez(fh, **arrays):
        fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(shape_mod.np, "savez", failing_savez)
    V, F = _wavy(2)
    with pytest.raises(OSError, match="disk full"):
        Shape(V, F, cache_dir=tmp_path).spectrum(12)
    assert list(tmp_path.iterdir()) == []


# -- heat -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    """A 42-vertex irregular sphere and its full dense generalised eigendecomposition."""
    s = Shape(*_wavy(1))
    L, M = s.laplacian()
    evals, evecs = scipy.linalg.eigh(L.toarray(), M.toarray())
    full = Spectrum(np.clip(evals, 0, None), np.ascontiguousarray(evecs), 1)
    return s, full, L.toarray(), M.diagonal()


def test_heat_kernel_equals_matrix_exponential(tiny):
    s, full, L, m = tiny
    n = s.n_vertices
    times = np.array([1e-3, 1e-2, 0.1])
    K = hkmatch.heat_kernel(s, np.arange(n), np.arange(n), times, full)
    for j, t in enumerate(times):
        ref = scipy.linalg.expm(-t * (L / m[:, None])) / m[None, :]
        np.testing.assert_allclose(K[j], ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())
    # the library's own truncated spectrum (k = n - 1) agrees once the dropped top
    # eigenpair is damped
    spec = s.spectrum(n - 1)
    np.testing.assert_allclose(spec.evals, full.evals[: n - 1], rtol=1e-8, atol=1e-8)
    t = np.array([30.0 / full.evals[-1], 60.0 / full.evals[-1]])
    Kk = hkmatch.heat_kernel(s, np.arange(n), np.arange(n), t, n - 1)
    Kf = hkmatch.heat_kernel(s, np.arange(n), np.arange(n), t, full)
    np.testing.assert_allclose(Kk, Kf, atol=1e-9 * np.abs(Kf).max())


def test_hks_heat_kernel_map_and_heat_kernel_agree(tiny):
    s, full, _, _ = tiny
    n = s.n_vertices
    times = np.geomspace(1e-3, 0.1, 5)
    K = hkmatch.heat_kernel(s, np.arange(n), np.arange(n), times, full)  # (T, n, n)
    H = hkmatch.hks(s, times, full)
    assert H.shape == (n, 5)
    np.testing.assert_allclose(H, np.einsum("tii->it", K), rtol=1e-10, atol=1e-12)
    lms = [3, 17]
    Phi = hkmatch.heat_kernel_map(s, lms, times, full)
    assert Phi.shape == (n, 10)
    for b, p in enumerate(lms):
        np.testing.assert_allclose(
            Phi[:, 5 * b : 5 * b + 5], (K[:, p, :] * times[:, None]).T, rtol=1e-9, atol=1e-12
        )
    Phi_h = hkmatch.heat_kernel_map(s, lms, times, full, hks=True, threads=1)
    assert Phi_h.shape == (n, 15)
    np.testing.assert_allclose(Phi_h[:, :10], Phi, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Phi_h[:, 10:], H * times[None, :], rtol=1e-9, atol=1e-12)
    # heat is symmetric and conserved: Σ_y k_t(x, y) m_y = 1
    np.testing.assert_allclose(K, np.transpose(K, (0, 2, 1)), atol=1e-10)


def test_heat_kernel_map_accepts_a_fortran_ordered_spectrum(tiny):
    # Spectrum is public; scipy's eigh returns Fortran-ordered eigenvectors
    s, full, _, _ = tiny
    f_spec = Spectrum(full.evals, np.asfortranarray(full.evecs), 1)
    times = [0.01, 0.1]
    np.testing.assert_allclose(
        hkmatch.heat_kernel_map(s, [3], times, f_spec),
        hkmatch.heat_kernel_map(s, [3], times, full),
        rtol=1e-12,
    )


def test_heat_kernel_conserves_heat(tiny):
    s, full, _, m = tiny
    n = s.n_vertices
    K = hkmatch.heat_kernel(s, np.arange(n), np.arange(n), [0.01, 0.1], full)
    np.testing.assert_allclose(K @ m, 1.0, rtol=1e-8)


def test_heat_bad_arguments(tiny):
    s, full, _, _ = tiny
    n = s.n_vertices
    with pytest.raises(InputError, match=r"`landmarks` contains vertex id"):
        hkmatch.heat_kernel_map(s, [n], [0.1], full)
    with pytest.raises(InputError, match=r"`landmarks` contains vertex id -2"):
        hkmatch.heat_kernel_map(s, [-2], [0.1], full)
    with pytest.raises(InputError, match=r"`times` must be"):
        hkmatch.hks(s, [0.1, -1.0], full)
    with pytest.raises(InputError, match=r"`times` must be"):
        hkmatch.hks(s, [np.nan], full)
    with pytest.raises(InputError, match=r"`x` contains vertex id"):
        hkmatch.heat_kernel(s, [n + 1], [0], [0.1], full)


def test_default_times_formula(sphere3):
    spec = sphere3.spectrum(30)
    t = hkmatch.default_times(spec, 7)
    ln10 = math.log(10)
    expected = np.geomspace(4 * ln10 / spec.evals[-1], 4 * ln10 / spec.evals[1], 7)
    np.testing.assert_allclose(t, expected, rtol=1e-12)
    assert t[0] == pytest.approx(4 * ln10 / spec.evals[29])
    assert t[-1] == pytest.approx(4 * ln10 / spec.evals[1])
    assert hkmatch.default_times(spec).shape == (16,)
    with pytest.raises(InputError, match=r"`n_times` must be a positive integer"):
        hkmatch.default_times(spec, 0)


def test_features_are_bump_tips():
    dirs = np.array([[1, 0, 0], [0, 1, 0.2], [-0.3, -0.5, 0.8], [0, -0.6, -0.8]], dtype=float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    V, F = bumpy_sphere(dirs, [0.5, 0.4, 0.35, 0.3], width=0.25)
    s = Shape(V, F)
    f = hkmatch.features(s, k=40)
    assert f.dtype == np.int64
    assert len(f) == 4
    U = V[f] / np.linalg.norm(V[f], axis=1, keepdims=True)
    cos = U @ dirs.T  # (features, bumps)
    # each bump has exactly one feature, within 6° of its axis
    assert sorted(np.argmax(cos, axis=1).tolist()) == [0, 1, 2, 3]
    assert np.all(cos.max(axis=1) > math.cos(math.radians(6)))
    # strongest first; max_features keeps a prefix
    h = hkmatch.hks(s, [hkmatch.features.__globals__["feature_time"](s.spectrum(40))], 40)[:, 0]
    assert np.all(np.diff(h[f]) <= 0)
    np.testing.assert_array_equal(hkmatch.features(s, k=40, max_features=2), f[:2])
    # kept per shape and spectrum: the same ids as a fresh shape's, and a caller's copy
    f[:] = -1
    again = hkmatch.features(s, k=40)
    fresh = hkmatch.features(Shape(V, F), k=40)
    np.testing.assert_array_equal(again, fresh)
    assert again.min() >= 0
    # another time is another detection, not the kept one
    t_small = 0.2 * hkmatch.features.__globals__["feature_time"](s.spectrum(40))
    np.testing.assert_array_equal(
        hkmatch.features(s, k=40, time=t_small), hkmatch.features(Shape(V, F), k=40, time=t_small)
    )


def test_features_skip_unreferenced_vertices():
    V, F = bumpy_sphere([[1, 0, 0]], [0.5])
    s = quiet_shape(np.vstack([V, [[5.0, 5.0, 5.0]]]), F)
    f = hkmatch.features(s, k=20)
    assert len(V) not in f.tolist()
