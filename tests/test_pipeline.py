"""The matching pipeline end to end: permuted copies, invariances, threads, landmarks, symmetry."""

from __future__ import annotations

import hkmatch
import numpy as np
import pytest
from conftest import K_FIGURE, bumpy_sphere, icosphere, permuted_copy, random_rotation
from hkmatch import InputError, Match, Shape
from scipy.spatial import cKDTree


def test_permuted_copy_is_recovered(figure_match, figure_permuted):
    _, truth = figure_permuted
    assert np.mean(figure_match.map == truth) >= 0.99
    assert figure_match.orientation > 0.5


def test_match_fields(figure_match, figure_source, figure_permuted):
    m = figure_match
    n = figure_source.n_vertices
    assert isinstance(m, Match)
    assert m.map.shape == (n,) and m.map.dtype == np.int64
    assert m.map.min() >= 0 and m.map.max() < figure_permuted[0].n_vertices
    assert m.distance.shape == (n,) and m.distance.dtype == np.float64
    assert np.all(np.isfinite(m.distance)) and np.all(m.distance >= 0)
    assert m.landmarks.dtype == np.int64 and m.landmarks.ndim == 2 and m.landmarks.shape[1] == 2
    assert 1 <= len(m.landmarks) <= hkmatch.landmarks.SET_SIZE
    assert isinstance(m.energy, float) and np.isfinite(m.energy) and m.energy >= 0
    c = m.candidates
    assert c.dtype.names == ("p", "q", "energy")
    assert c["p"].dtype == np.int64 and c["q"].dtype == np.int64
    assert len(c) > 1 and np.all(np.diff(c["energy"]) >= 0)
    assert np.isfinite(m.runner_up_ratio) and m.runner_up_ratio > 0
    assert -1.0 <= m.orientation <= 1.0
    assert m.times.shape == (16,) and np.all(np.diff(m.times) > 0)
    np.testing.assert_allclose(m.times, hkmatch.default_times(figure_source.spectrum(K_FIGURE), 16))
    for stage in ("spectrum", "features", "landmark search", "propagation", "total"):
        assert stage in m.timings and m.timings[stage] >= 0
    assert m.params["k"] == K_FIGURE and m.params["landmarks_given"] is False
    with pytest.raises(AttributeError):
        m.energy = 0.0  # frozen
    assert "Match(n_source=" in repr(m)


def test_similarity_of_target_changes_nothing(figure_match, figure_source, figure_permuted):
    tgt, _ = figure_permuted
    R = random_rotation(3)
    moved = Shape(2.5 * tgt.V @ R.T + np.array([1.0, -4.0, 0.5]), tgt.F)
    m = hkmatch.match(figure_source, moved, k=K_FIGURE)
    np.testing.assert_array_equal(m.landmarks, figure_match.landmarks)
    np.testing.assert_array_equal(m.map, figure_match.map)


def test_threads_do_not_change_the_result(figure_match, figure_source, figure_permuted):
    tgt, _ = figure_permuted
    m1 = hkmatch.match(figure_source, tgt, k=K_FIGURE, threads=1)
    m2 = hkmatch.match(figure_source, tgt, k=K_FIGURE, threads=2)
    np.testing.assert_array_equal(m1.map, m2.map)
    np.testing.assert_array_equal(m1.map, figure_match.map)
    np.testing.assert_array_equal(m1.distance, m2.distance)
    np.testing.assert_array_equal(m1.candidates, m2.candidates)
    assert m1.energy == m2.energy


def test_given_landmarks(figure_source, figure_permuted):
    tgt, truth = figure_permuted
    p = 123
    m = hkmatch.match(figure_source, tgt, k=K_FIGURE, landmarks=[(p, int(truth[p]))])
    np.testing.assert_array_equal(m.landmarks, [[p, truth[p]]])
    assert m.landmarks.dtype == np.int64
    assert m.map[p] == truth[p]
    assert len(m.candidates) == 0 and m.candidates.dtype.names == ("p", "q", "energy")
    assert np.isnan(m.runner_up_ratio)
    assert m.params["landmarks_given"] is True
    assert np.isfinite(m.energy)
    # a single flat pair is accepted as well, and two pairs work
    m1 = hkmatch.match(figure_source, tgt, k=K_FIGURE, landmarks=(p, int(truth[p])))
    np.testing.assert_array_equal(m1.map, m.map)
    p2 = 1500
    m2 = hkmatch.match(figure_source, tgt, k=K_FIGURE, landmarks=[(p, truth[p]), (p2, truth[p2])])
    np.testing.assert_array_equal(m2.landmarks, [[p, truth[p]], [p2, truth[p2]]])
    assert np.mean(m2.map == truth) >= 0.99


def test_bad_options(figure_source, figure_permuted):
    tgt, _ = figure_permuted
    with pytest.raises(InputError, match=r"`threads` must be an integer >= 1"):
        hkmatch.match(figure_source, tgt, k=K_FIGURE, threads=0)
    with pytest.raises(InputError, match=r"`n_times` must be an integer >= 1"):
        hkmatch.match(figure_source, tgt, k=K_FIGURE, n_times=0)
    with pytest.raises(InputError, match=r"`times` must be"):
        hkmatch.match(figure_source, tgt, k=K_FIGURE, times=[0.1, -1.0])
    with pytest.raises(InputError, match=r"`source` must be a path"):
        hkmatch.match(None, tgt)
    with pytest.raises(InputError, match=r"unknown option 'n_rescore'; the options are .*n_pool"):
        hkmatch.match(figure_source, tgt, n_rescore=3)
    with pytest.raises(InputError, match=r"`options` must be an hkmatch.MatchOptions, got dict"):
        hkmatch.match(figure_source, tgt, options={"k": K_FIGURE})
    with pytest.raises(InputError, match=r"`n_pool` must be an integer >= 1, got 0"):
        hkmatch.MatchOptions(n_pool=0)


def test_options_object_and_overrides(figure_match, figure_source, figure_permuted):
    tgt, _ = figure_permuted
    opts = hkmatch.MatchOptions(k=K_FIGURE, refine=False)
    # keywords override the object's fields; the object itself is unchanged
    m = hkmatch.match(figure_source, tgt, options=opts, refine=True)
    np.testing.assert_array_equal(m.map, figure_match.map)
    assert m.params == figure_match.params and opts.refine is False
    m0 = hkmatch.match(figure_source, tgt, options=opts)
    assert m0.params["refine"] is False and m0.params["k"] == K_FIGURE


def test_demo_pair_geodesic_error(figure_pair, figure_source, figure_target):
    m = hkmatch.match(figure_source, figure_target, k=K_FIGURE)
    err = hkmatch.geodesic_error(figure_target, m.map, figure_pair.truth)
    assert err.shape == (figure_source.n_vertices,)
    assert float(np.mean(err)) < 0.05
    assert np.mean(err <= 0.05) > 0.8
    assert m.orientation > 0


def test_symmetry_is_the_mirror(mirror_shape):
    m = hkmatch.symmetry(mirror_shape, k=30)
    V = mirror_shape.V
    n = len(V)
    ident = np.arange(n)
    assert np.mean(m.map == ident) < 0.2  # not the identity
    reflected = V * np.array([-1.0, 1.0, 1.0])
    _, mirror = cKDTree(V).query(reflected)
    assert np.mean(m.map == mirror) >= 0.8
    close = np.linalg.norm(V[m.map] - reflected, axis=1) < 0.02 * np.sqrt(mirror_shape.area)
    assert np.mean(close) >= 0.8
    assert m.orientation < 0
    assert all(p != q for p, q in m.landmarks.tolist())
    with pytest.raises(InputError, match=r"`landmarks` cannot be given to symmetry"):
        hkmatch.symmetry(mirror_shape, k=30, landmarks=[(0, 1)])


def test_flip_is_resolved_on_a_mirror_symmetric_shape(mirror_shape):
    """On a mirror-symmetric shape the mirror map ties on energy; orientation decides.

    The target is a slightly stretched, permuted copy, for which the mirror solution
    happens to have the (marginally) lower energy: energy alone picks the flip.  On a
    fresh copy of the fixture: that margin is of the order of the rounding, and a
    spectrum another test cached at a larger k (its first 30 pairs from another solve)
    can tip it.
    """
    V = mirror_shape.V
    source = hkmatch.Shape(V, mirror_shape.F, name="mirror")
    V2, F2, truth = permuted_copy(V * np.array([1.04, 1.0, 0.97]), mirror_shape.F, seed=3)
    target = hkmatch.Shape(V2, F2, name="mirror-stretched")
    _, mirror = cKDTree(V).query(V * np.array([-1.0, 1.0, 1.0]))
    m0 = hkmatch.match(source, target, k=30, resolve_flips=False)
    assert np.mean(m0.map == truth[mirror]) >= 0.95  # energy alone: the mirror image
    assert m0.orientation < -0.5
    m = hkmatch.match(source, target, k=30)
    assert np.mean(m.map == truth) >= 0.95
    assert m.orientation > 0.5
    # the mirror twin's landmarks were in the pool, with the same energy; fitted with
    # the orientation term, its map is forced to preserve orientation and so
    # distorts the heat kernel: the choice is not ambiguous
    scored = m.solutions[np.isfinite(m.solutions["orientation"])]
    assert len(scored) >= 2
    assert np.all(scored["orientation"] > 0)
    assert m.energy == pytest.approx(m0.energy, rel=1e-6)
    assert m.runner_up_ratio > 1.5


def test_rotational_symmetry_is_reported_as_ambiguous():
    """A shape with a half-turn symmetry has two orientation-preserving solutions."""
    d = [[1, 0, 0.6], [-1, 0, 0.6], [0, 1, -0.6], [0, -1, -0.6], [0.5, 0.5, 0], [-0.5, -0.5, 0]]
    V, F = bumpy_sphere(d, [0.5, 0.5, 0.3, 0.3, 0.4, 0.4], subdivisions=4, axes=(1.0, 0.8, 0.7))
    src = hkmatch.Shape(V, F, name="half-turn")
    V2, F2, truth = permuted_copy(V, F, seed=5)
    m = hkmatch.match(src, hkmatch.Shape(V2, F2), k=30)
    turned = V * np.array([-1.0, -1.0, 1.0])  # the half turn about z maps the shape to itself
    _, rot = cKDTree(V).query(turned)
    exact = np.mean(m.map == truth)
    exact_rot = np.mean(m.map == truth[rot])
    assert max(exact, exact_rot) >= 0.9
    assert m.orientation > 0.5
    assert 1.0 <= m.runner_up_ratio < 1.2


def test_refinement_can_be_switched_off(figure_source, figure_permuted):
    target, truth = figure_permuted
    m = hkmatch.match(figure_source, target, k=K_FIGURE, refine=False)
    assert m.params["refine"] is False
    assert "refinement" not in m.timings
    assert np.mean(m.map == truth) >= 0.99


@pytest.mark.data
def test_permuted_real_mesh_is_recovered(data_dir):
    path = data_dir / "tosca_r" / "meshes" / "cat0.off"
    if not path.exists():
        pytest.skip(f"{path} absent")
    src = Shape.load(path)
    V2, F2, truth = permuted_copy(src.V, src.F, seed=11)
    m = hkmatch.match(src, Shape(V2, F2), k=K_FIGURE)
    assert np.mean(m.map == truth) >= 0.99


@pytest.mark.data
@pytest.mark.parametrize("pair", ["mesh023:mesh071", "mesh033:mesh064"])
def test_turned_over_region_is_repaired_on_real_pairs(data_dir, pair):
    """SCAPE pairs whose right landmark set's map had a region turned over, below the
    orientation bar, so that a part swap won (0.225 and 0.355).  mesh023 -> mesh071:
    one side of the upper body (orientation 0.33), one repair; mesh033 -> mesh064:
    about half the cells (0.17), two repairs.  Measured after: 0.042 and 0.046."""
    from hkmatch.evaluate import score

    meshes = data_dir / "scape" / "meshes"
    a, b = pair.split(":")
    if not (meshes / f"{a}.off").exists():
        pytest.skip("SCAPE meshes absent")
    src, tgt = Shape.load(meshes / f"{a}.off"), Shape.load(meshes / f"{b}.off")
    m = hkmatch.match(src, tgt)
    truth = np.arange(src.n_vertices)  # SCAPE: one connectivity, the same ids
    assert score(src, tgt, m.map, truth).mean < 0.06
    assert m.orientation > 0.8


@pytest.mark.data
def test_final_refinement_that_loses_the_orientation_is_run_again(data_dir):
    """tosca_r cat4 -> cat6: the winner's coarse map scores 0.73, its final refinement
    0.21 (error 0.128); run again from the cells the coarse map keeps oriented, 0.096."""
    from hkmatch.evaluate import score
    from hkmatch.groundtruth import load_benchmark

    if not (data_dir / "tosca_r" / "pairs.tsv").exists():
        pytest.skip("tosca_r absent")
    bm = load_benchmark(data_dir / "tosca_r")
    src, tgt = Shape.load(bm.mesh_path("cat4")), Shape.load(bm.mesh_path("cat6"))
    gt = bm.ground_truth("cat4", "cat6", n_source=src.n_vertices, n_target=tgt.n_vertices)
    m = hkmatch.match(src, tgt)
    assert score(src, tgt, m.map, gt).mean < 0.11


def test_final_refinement_schedule(monkeypatch, figure_source, figure_target):
    """The final refinement zooms in from k // 5 in steps of k // 50 (half the pool's
    step), up to refine_k when it is given, below the vertex count of both shapes."""
    import hkmatch.matching as mm

    opts = hkmatch.MatchOptions()
    assert opts.refine_schedule(figure_source, figure_target) == (100, 20, 2)
    assert opts.k_refine == 100
    big = hkmatch.MatchOptions(refine_k=150)
    assert big.refine_schedule(figure_source, figure_target) == (150, 20, 2)
    small = hkmatch.Shape(*icosphere(1))  # 42 vertices
    assert hkmatch.MatchOptions(k=30, refine_k=80).refine_schedule(small, small) == (41, 6, 1)
    # the pipeline passes exactly that schedule to the final refinement
    seen = []
    real = mm.refine_map

    def spy(*a, **kw):
        seen.append((kw.get("k"), kw.get("k0"), kw.get("step")))
        return real(*a, **kw)

    monkeypatch.setattr(mm, "refine_map", spy)
    hkmatch.match(figure_source, figure_target, k=K_FIGURE)
    assert seen and seen[0] == (K_FIGURE, K_FIGURE // 5, 1)


def test_refine_k_takes_one_eigensolve_per_shape(figure_pair):
    """With refine_k > k the spectrum stage solves for refine_k pairs once per shape;
    the search's k pairs are its leading columns, and params record refine_k."""
    src = hkmatch.Shape(*figure_pair.source)
    tgt = hkmatch.Shape(*figure_pair.target)
    m = hkmatch.match(src, tgt, k=30, refine_k=45)
    assert m.params["refine_k"] == 45 and m.params["k"] == 30
    for sh in (src, tgt):
        ks = {k for k, _ in sh._spectra}
        assert max(ks) == 45 and 30 in ks
        solver = next(s for k, s in sh._spectra if k == 45)
        np.testing.assert_array_equal(
            sh._spectra[(30, solver)].evecs, sh._spectra[(45, solver)].evecs[:, :30]
        )
    err = hkmatch.geodesic_error(tgt, m.map, figure_pair.truth)
    assert float(np.mean(err)) < 0.05
    # without refinement no larger spectrum is computed
    src2 = hkmatch.Shape(*figure_pair.source)
    hkmatch.match(src2, tgt, k=30, refine_k=45, refine=False)
    assert {k for k, _ in src2._spectra} == {30}


def test_refine_k_is_checked():
    with pytest.raises(InputError, match=r"`refine_k` \(50\) must not be smaller than `k` \(100\)"):
        hkmatch.MatchOptions(refine_k=50)
    with pytest.raises(InputError, match=r"`refine_k` must be an integer >= 2, got 1.5"):
        hkmatch.MatchOptions(refine_k=1.5)
    assert hkmatch.MatchOptions(refine_k=100).k_refine == 100
