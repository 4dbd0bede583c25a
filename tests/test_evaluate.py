import os
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from hkmatch import evaluate as ev
from hkmatch.shape import InputError, Shape
from scipy.sparse.csgraph import dijkstra

DATA = Path(
    os.environ.get("HKMATCH_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)
needs_data = pytest.mark.skipif(
    not (DATA / "scape").is_dir(), reason=f"benchmark data not at {DATA}"
)


def sphere(subdivisions=3, scale=(1.0, 1.0, 1.0)):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return Shape(np.asarray(m.vertices) * np.asarray(scale), np.asarray(m.faces), name="sphere")


def oracle_distances(V, F, a, b):
    """Full scipy Dijkstra from every needed source, on a graph built independently."""
    m = trimesh.Trimesh(V, F, process=False)
    e = m.edges_unique
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    n = len(V)
    G = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    src, inv = np.unique(a, return_inverse=True)
    D = dijkstra(G, directed=False, indices=src)
    return D[inv.reshape(-1), b]


def mirror_map(shape):
    """Vertex id of the mirror image (x -> -x) of every vertex of a symmetric mesh."""
    from scipy.spatial import cKDTree

    W = shape.V * np.array([-1.0, 1.0, 1.0])
    d, idx = cKDTree(shape.V).query(W)
    assert d.max() < 1e-9, "the test mesh must be exactly mirror symmetric"
    return idx.astype(np.int64)


# -- geodesic_error ------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["scipy", "default"])
def test_geodesic_error_matches_dijkstra_oracle(backend, monkeypatch):
    s = sphere(3, scale=(1.5, 1.0, 0.7))
    if backend == "scipy":
        monkeypatch.setattr(ev, "_core_pair_geodesic", lambda: None)
    rng = np.random.default_rng(0)
    a = rng.integers(0, s.n_vertices, 400)
    b = rng.integers(0, s.n_vertices, 400)
    b[:50] = a[:50]  # some exact hits
    got = ev.geodesic_error(s, a, b)
    want = oracle_distances(s.V, s.F, a, b) / np.sqrt(s.area)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    # (V, F) input gives the same
    np.testing.assert_allclose(ev.geodesic_error((s.V, s.F), a, b), got)


def test_scipy_fallback_equals_core_when_available():
    fast = ev._core_pair_geodesic()
    if fast is None:
        pytest.skip("hkmatch._core.pair_geodesic not built")
    s = sphere(3)
    rng = np.random.default_rng(1)
    a = rng.integers(0, s.n_vertices, 300)
    b = rng.integers(0, s.n_vertices, 300)
    np.testing.assert_allclose(
        ev.pair_geodesic(s, a, b), ev._pair_geodesic_scipy(s, a, b), rtol=1e-10
    )


def test_a_shape_keeps_its_edge_graph_and_pickles_without_it():
    import pickle

    from hkmatch import _core

    s = sphere(3)
    rng = np.random.default_rng(2)
    a = rng.integers(0, s.n_vertices, 200)
    b = rng.integers(0, s.n_vertices, 200)
    want = _core.pair_geodesic(s.V, s.F, a, b)  # the one-call oracle, graph built for it
    np.testing.assert_array_equal(ev.pair_geodesic(s, a, b), want)
    kept = s._derived["core_edge_graph"]
    np.testing.assert_array_equal(ev.pair_geodesic(s, b, a), _core.pair_geodesic(s.V, s.F, b, a))
    assert s._derived["core_edge_graph"] is kept  # built once per shape
    s.laplacian()
    copy = pickle.loads(pickle.dumps(s))
    assert "core_edge_graph" not in copy._derived  # a core object: rebuilt when asked for
    assert "lap" in copy._derived  # the rest of the derived data travels
    np.testing.assert_array_equal(ev.pair_geodesic(copy, a, b), want)


def test_identity_is_zero_and_unmatched_is_inf():
    s = sphere(2)
    ids = np.arange(s.n_vertices)
    assert np.all(ev.geodesic_error(s, ids, ids) == 0)
    pred = ids.copy()
    pred[3] = -1
    e = ev.geodesic_error(s, pred, ids)
    assert np.isinf(e[3]) and np.count_nonzero(np.isinf(e)) == 1


def test_scale_invariance():
    s = sphere(3, scale=(1.2, 1.0, 0.8))
    big = Shape(s.V * 3.7, s.F)
    rng = np.random.default_rng(2)
    a, b = rng.integers(0, s.n_vertices, (2, 200))
    np.testing.assert_allclose(ev.geodesic_error(big, a, b), ev.geodesic_error(s, a, b), rtol=1e-9)


def test_disconnected_components_are_inf():
    s = sphere(1)
    V = np.vstack([s.V, s.V + 5.0])
    F = np.vstack([s.F, s.F + s.n_vertices])
    e = ev.geodesic_error((V, F), [0, 1], [s.n_vertices, 2])
    assert np.isinf(e[0]) and np.isfinite(e[1])


@pytest.mark.parametrize(
    "pred, truth, word",
    [
        ([0, 1, 9999], [0, 1, 2], "`predicted`"),
        ([0, 1, -2], [0, 1, 2], "`predicted`"),
        ([0, 1, 2], [0, -1, 2], "`truth`"),
        ([0, 1, 2], [0, 1, 642], "`truth`"),
        ([0, 1], [0, 1, 2], "same length"),
        ([0.5, 1, 2], [0, 1, 2], "`predicted`"),
        ([[0, 1]], [0, 1], "`predicted`"),
    ],
)
def test_bad_ids_raise_input_error_naming_the_argument(pred, truth, word):
    s = sphere(3)
    with pytest.raises(InputError, match=word):
        ev.geodesic_error(s, pred, truth)


# -- farthest point sampling -----------------------------------------------------------
def test_fps_is_deterministic_unique_and_spread():
    s = sphere(3, scale=(2.0, 1.0, 1.0))
    p1 = ev.farthest_point_sampling(s, 40)
    p2 = ev.farthest_point_sampling(s, 40)
    assert p1.dtype == np.int64 and p1[0] == 0
    np.testing.assert_array_equal(p1, p2)
    assert np.unique(p1).size == 40
    D = oracle_distances(
        s.V, s.F, np.repeat(p1, s.n_vertices), np.tile(np.arange(s.n_vertices), 40)
    )
    D = D.reshape(40, s.n_vertices)
    covering = D.min(axis=0).max()  # farthest vertex from the samples
    sep = D[:, p1][~np.eye(40, dtype=bool)].min()  # closest two samples
    assert sep >= covering - 1e-12  # the defining property of farthest-point sampling
    # a different seed gives a different, equally valid sample
    assert ev.farthest_point_sampling(s, 40, seed_vertex=5)[0] == 5


def test_fps_candidates_and_errors():
    s = sphere(2)
    cand = np.arange(10, 60)
    p = ev.farthest_point_sampling(s, 20, seed_vertex=0, candidates=cand)
    assert set(p.tolist()) <= set(cand.tolist()) and p[0] == 10
    with pytest.raises(InputError, match="`n`"):
        ev.farthest_point_sampling(s, 51, candidates=cand)
    with pytest.raises(InputError, match="`seed_vertex`"):
        ev.farthest_point_sampling(s, 5, seed_vertex=10**6)
    with pytest.raises(InputError, match="`candidates`"):
        ev.farthest_point_sampling(s, 5, candidates=[10**6])


# -- score -----------------------------------------------------------------------------
def test_score_identity_and_fields():
    s = sphere(3)
    ids = np.arange(s.n_vertices)
    sc = ev.score(s, s, ids, ids, n_samples=100)
    assert sc.n_points == 100 and sc.mean == 0 and sc.median == 0
    assert sc.frac_below == {0.05: 1.0, 0.1: 1.0, 0.25: 1.0}
    assert sc.sym_mean is None and not sc.flipped
    np.testing.assert_array_equal(sc.points, ev.farthest_point_sampling(s, 100))
    assert ev.score(s, s, ids, ids, points="all").n_points == s.n_vertices
    np.testing.assert_array_equal(sc.curve([0.0, 0.1]), [1.0, 1.0])


def test_mirrored_map_is_flagged_flipped_and_not_forgiven():
    s = sphere(3, scale=(1.0, 1.6, 0.8))  # ellipsoid, mirror plane x = 0
    mirror = mirror_map(s)
    ids = np.arange(s.n_vertices)
    flipped = ev.score(s, s, mirror, ids, sym_truth=mirror)
    assert flipped.flipped
    assert flipped.mean > 0.1 and flipped.sym_mean == 0  # mean stays the direct error
    good = ev.score(s, s, ids, ids, sym_truth=mirror)
    assert not good.flipped and good.mean == 0 and good.sym_mean > 0.1
    # mirrored truth known at a few feature points only
    feats = np.array([0, 5, 17, 100, 300])
    part = ev.score(s, s, mirror, ids, sym_truth=(feats, mirror[feats]))
    assert part.flipped and part.sym_points.tolist() == feats.tolist()


def test_score_sparse_truth_uses_its_points():
    s = sphere(3)
    src = np.array([4, 8, 15, 16, 23, 42])
    rng = np.random.default_rng(3)
    tgt = rng.integers(0, s.n_vertices, src.size)
    f = np.zeros(s.n_vertices, dtype=np.int64)
    f[src] = tgt
    sc = ev.score(s, s, f, (src, tgt))
    assert sc.n_points == 6 and sc.mean == 0
    sc2 = ev.score(s, s, f, (src, tgt), points=[8, 42])
    assert sc2.points.tolist() == [8, 42]
    with pytest.raises(InputError, match="`points`"):
        ev.score(s, s, f, (src, tgt), points=[9])
    # many known points: FPS among them
    big = np.arange(0, s.n_vertices, 2)
    sc3 = ev.score(s, s, np.arange(s.n_vertices), (big, big), n_samples=50)
    assert sc3.n_points == 50 and set(sc3.points.tolist()) <= set(big.tolist())


def test_score_unmatched_points_are_counted():
    s = sphere(2)
    f = np.arange(s.n_vertices)
    f[:10] = -1
    sc = ev.score(s, s, f, np.arange(s.n_vertices), points="all")
    assert sc.n_unmatched == 10 and sc.mean == 0
    assert sc.frac_below[0.25] == pytest.approx(1 - 10 / s.n_vertices)


def test_score_bad_input():
    s = sphere(2)
    ids = np.arange(s.n_vertices)
    with pytest.raises(InputError, match="`map`"):
        ev.score(s, s, ids[:-1], ids)
    with pytest.raises(InputError, match="`map`"):
        ev.score(s, s, ids + 1, ids)
    with pytest.raises(InputError, match="`truth`"):
        ev.score(s, s, ids, ids[:5])
    with pytest.raises(InputError, match="`points`"):
        ev.score(s, s, ids, ids, points="some")


# -- real data ---------------------------------------------------------------------------
@pytest.mark.data
@needs_data
def test_real_mesh_oracle_and_speed():
    t = Shape.load(DATA / "scape" / "meshes" / "mesh037.off")
    rng = np.random.default_rng(4)
    a = rng.integers(0, t.n_vertices, 300)
    b = rng.integers(0, t.n_vertices, 300)
    got = ev.geodesic_error(t, a, b)
    np.testing.assert_allclose(got, oracle_distances(t.V, t.F, a, b) / np.sqrt(t.area), rtol=1e-10)
    # a realistic map (truth + a few edges of noise) on 1024 FPS points (speed: benchmarks)
    s = Shape.load(DATA / "scape" / "meshes" / "mesh000.off")
    A = t.adjacency()
    f = np.array([A.indices[A.indptr[i]] for i in range(t.n_vertices)])
    sc = ev.score(s, t, f, np.arange(s.n_vertices))
    assert sc.n_points == 1024 and 0 < sc.mean < 0.05
