import numpy as np
import pytest
import trimesh
from hkmatch import datasets
from hkmatch.datasets import ShapePair, articulated_figure, articulated_pair
from hkmatch.shape import Shape
from scipy.spatial import cKDTree

N = 3000


@pytest.fixture(scope="module")
def pair() -> ShapePair:
    return articulated_pair(N, seed=0)


def _edges(F):
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def _oriented_faces(F):
    """Faces as a set of tuples, each rotated (orientation kept) to start at its min id."""
    F = np.asarray(F)
    roll = np.argmin(F, axis=1)
    cols = (np.arange(3)[None, :] + roll[:, None]) % 3
    return set(map(tuple, np.take_along_axis(F, cols, axis=1).tolist()))


def _similarity(A, B):
    """Scale s, rotation R, shift t minimising |s A R^T + t - B| (Umeyama)."""
    ma, mb = A.mean(0), B.mean(0)
    A0, B0 = A - ma, B - mb
    U, S, Vt = np.linalg.svd(B0.T @ A0)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum(A0**2)
    return s, R, mb - s * ma @ R.T


def test_types_and_shapes(pair):
    n = len(pair.source_V)
    assert pair.source_V.dtype == np.float64 and pair.source_V.shape == (n, 3)
    assert pair.target_V.dtype == np.float64 and pair.target_V.shape == (n, 3)
    assert pair.source_F.dtype == np.int64 and pair.target_F.dtype == np.int64
    assert pair.truth.dtype == np.int64 and pair.truth.shape == (n,)
    assert pair.source[0] is pair.source_V and pair.source[1] is pair.source_F
    assert pair.target[0] is pair.target_V and pair.target[1] is pair.target_F
    assert isinstance(pair.name, str) and pair.name
    with pytest.raises(AttributeError):
        pair.name = "x"  # frozen


def test_deterministic_and_seed_dependent():
    a = articulated_pair(1000, seed=3)
    b = articulated_pair(1000, seed=3)
    for field in ("source_V", "source_F", "target_V", "target_F", "truth"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    V1, F1 = articulated_figure(1000, pose=1, seed=3)
    V1b, F1b = articulated_figure(1000, pose=1, seed=3)
    np.testing.assert_array_equal(V1, V1b)
    np.testing.assert_array_equal(F1, F1b)
    c = articulated_pair(1000, seed=4)
    assert not np.array_equal(a.truth, c.truth)
    V4, _ = articulated_figure(1000, seed=4)
    V3, _ = articulated_figure(1000, seed=3)
    assert V3.shape != V4.shape or not np.allclose(V3, V4)


@pytest.mark.parametrize("n", [200, 1000, 3000, 20000])
def test_vertex_count(n):
    V, F = articulated_figure(n)
    assert abs(len(V) - n) <= 0.1 * n
    assert len(F) == 2 * len(V) - 4


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("pose", [0, 1, 2, 0.5])
def test_closed_oriented_genus0(seed, pose):
    V, F = articulated_figure(2000, pose=pose, seed=seed)
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight
    assert m.is_winding_consistent
    assert m.volume > 0  # outward orientation
    assert len(V) - len(_edges(F)) + len(F) == 2  # Euler characteristic
    assert len(np.unique(F)) == len(V)  # no unreferenced vertex
    # manifold vertices: one connected fan per vertex <=> every vertex has as many
    # distinct neighbours as incident faces on a closed surface
    deg = np.bincount(_edges(F).ravel(), minlength=len(V))
    inc = np.bincount(F.ravel(), minlength=len(V))
    np.testing.assert_array_equal(deg, inc)


def test_triangle_quality():
    V, F = articulated_figure(5000, seed=1)
    t = V[F]
    a = np.linalg.norm(t[:, 1] - t[:, 2], axis=1)
    b = np.linalg.norm(t[:, 0] - t[:, 2], axis=1)
    c = np.linalg.norm(t[:, 0] - t[:, 1], axis=1)
    s = (a + b + c) / 2
    area = np.sqrt(np.clip(s * (s - a) * (s - b) * (s - c), 0, None))
    aspect = np.maximum(np.maximum(a, b), c) / (2 * np.sqrt(3) * area / s)  # 1 = equilateral
    assert np.median(aspect) < 1.3
    assert aspect.max() < 3.0


def test_truth_is_the_correspondence(pair):
    n = len(pair.source_V)
    assert np.array_equal(np.sort(pair.truth), np.arange(n))
    assert np.mean(pair.truth == np.arange(n)) < 0.01  # really permuted
    V1, F1 = articulated_figure(N, pose=1, seed=0)
    np.testing.assert_array_equal(F1, pair.source_F)  # poses share the numbering
    W = pair.target_V[pair.truth]
    s, R, t = _similarity(V1, W)
    assert s == pytest.approx(1.7, rel=1e-9)
    assert not np.allclose(R, np.eye(3), atol=1e-3)  # a real rotation
    np.testing.assert_allclose(s * V1 @ R.T + t, W, atol=1e-9)
    assert _oriented_faces(pair.truth[pair.source_F]) == _oriented_faces(pair.target_F)
    # the target mesh is itself fine
    m = trimesh.Trimesh(pair.target_V, pair.target_F, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0


def test_unpermuted():
    p = articulated_pair(500, seed=1, permute=False)
    np.testing.assert_array_equal(p.truth, np.arange(len(p.source_V)))
    np.testing.assert_array_equal(p.source_F, p.target_F)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_near_isometric(seed):
    p = articulated_pair(N, seed=seed)
    e = _edges(p.source_F)
    src = Shape(*p.source)
    tgt = Shape(*p.target)
    l0 = np.linalg.norm(np.diff(p.source_V[e], axis=1)[:, 0], axis=1) / np.sqrt(src.area)
    te = p.truth[e]
    l1 = np.linalg.norm(np.diff(p.target_V[te], axis=1)[:, 0], axis=1) / np.sqrt(tgt.area)
    r = np.abs(l1 / l0 - 1)
    assert np.median(r) < 0.02
    assert r.max() < 0.1
    # the pose really changed: the shapes differ by more than a similarity
    V0 = p.source_V
    W = p.target_V[p.truth]
    s, R, t = _similarity(V0, W)
    resid = np.sqrt(np.mean(np.sum((s * V0 @ R.T + t - W) ** 2, axis=1))) / np.sqrt(tgt.area)
    assert resid > 0.05


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_repeated_eigenvalues(seed):
    for pose in (0, 1):
        V, F = articulated_figure(N, pose=pose, seed=seed)
        ev = Shape(V, F).spectrum(12).evals
        assert ev[0] < 1e-8 < ev[1]
        gaps = np.diff(ev[1:12]) / ev[2:12]
        assert gaps.min() > 0.01, gaps


def _best_mirror_residual(V):
    """Smallest RMS distance (relative to the size) between V and any rigid motion of
    its mirror image, by ICP from the 4 proper PCA alignments."""
    X = V - V.mean(0)
    size = np.sqrt(np.mean(np.sum(X**2, axis=1)))
    Y = X * np.array([-1.0, 1.0, 1.0])  # a mirror image
    _, _, ax = np.linalg.svd(X, full_matrices=False)
    _, _, ay = np.linalg.svd(Y, full_matrices=False)
    tree = cKDTree(X)
    best = np.inf
    for signs in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]):
        R = ax.T @ np.diag(signs) @ ay
        if np.linalg.det(R) < 0:
            R = ax.T @ np.diag(signs) @ np.diag([1, 1, -1]) @ ay
        Z = Y @ R.T
        for _ in range(40):
            _, idx = tree.query(Z)
            _, Rk, _ = _similarity(Z, X[idx])  # keep the rotation only: rigid ICP
            Z = Z @ Rk.T + (X[idx].mean(0) - Z.mean(0) @ Rk.T)
        d, _ = tree.query(Z)
        best = min(best, float(np.sqrt(np.mean(d**2))) / size)
    return best


def test_not_mirror_symmetric():
    V, F = articulated_figure(2000, seed=0)
    res = _best_mirror_residual(V)
    # the check itself sees a symmetric shape: a straight ellipsoid, any mirror plane
    ell = trimesh.creation.icosphere(3).vertices * np.array([3.0, 1.0, 0.6])
    assert _best_mirror_residual(ell) < 0.01
    assert res > 0.03, res


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_vertices": 199}, "n_vertices"),
        ({"n_vertices": 2_000_001}, "n_vertices"),
        ({"n_vertices": 3000.0}, "n_vertices"),
        ({"n_vertices": True}, "n_vertices"),
        ({"n_vertices": "3000"}, "n_vertices"),
        ({"seed": 1.5}, "seed"),
        ({"seed": -1}, "seed"),
        ({"seed": None}, "seed"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        articulated_pair(**kwargs)
    with pytest.raises(ValueError, match=match):
        articulated_figure(**kwargs)


def test_bad_value_is_named():
    with pytest.raises(ValueError, match=r"n_vertices.*199"):
        articulated_figure(199)


@pytest.mark.parametrize("pose", [-1, float("nan"), float("inf"), "1", None, True])
def test_bad_pose(pose):
    with pytest.raises(ValueError, match="pose"):
        articulated_figure(500, pose=pose)


def test_bad_permute():
    with pytest.raises(ValueError, match="permute"):
        articulated_pair(500, permute=1)


def test_fractional_pose_interpolates():
    V0, _ = articulated_figure(800, pose=0)
    V1, _ = articulated_figure(800, pose=1)
    Vh, _ = articulated_figure(800, pose=0.5)
    V1b, _ = articulated_figure(800, pose=1.0)
    np.testing.assert_array_equal(V1, V1b)
    assert not np.allclose(Vh, V0) and not np.allclose(Vh, V1)


def test_public_names():
    assert set(datasets.__all__) == {"ShapePair", "articulated_figure", "articulated_pair"}
