"""The flip and part-swap choice: its curvature descriptor, its scale and its integral."""

from __future__ import annotations

import hkmatch
import numpy as np
import pytest
import scipy.sparse.linalg as spla
import trimesh
from conftest import bumpy_sphere, folded_map, icosphere, mirror_ids
from hkmatch import Shape
from hkmatch.choice import (
    CURVATURE_TIME,
    CurvatureTest,
    OrientationTest,
    curvature_time,
    mean_curvature,
)
from hkmatch.shape import outward_normals


def test_sphere_curvature_is_one_over_the_radius():
    # area 1: r = 1 / sqrt(4 pi), H = 1 / r, smoothed or not, with outward normals
    V, F = icosphere(4)
    S = Shape(V * 7.0, F)  # the scale of the input does not matter
    want = np.sqrt(4 * np.pi)
    for t, worst in ((0.0, 0.2), (1e-3, 0.03), (1e-2, 0.005)):
        H = mean_curvature(S, t)
        assert abs(np.median(H) / want - 1) < 0.01, t
        # the 12 valence-5 vertices are 14 % off unsmoothed; diffusion evens them out
        assert np.max(np.abs(H / want - 1)) < worst, t
    # flipping every face does not change the sign: normals are outward either way
    H_flipped = mean_curvature(Shape(V * 7.0, F[:, ::-1]), 0.0)
    assert np.median(H_flipped) > 0


def test_smoothing_is_the_implicit_heat_step():
    # oracle: a direct sparse solve of (M + t L) H_t = M H
    V, F = bumpy_sphere([[1, 0, 0], [0, 1, 0], [0, 0, -1]], [0.4, -0.2, 0.3])
    S = Shape(V, F)
    L, M = S.laplacian()
    m = M.diagonal()
    H0 = 0.5 * np.einsum("ij,ij->i", (L @ S.V_normalized) / m[:, None], outward_normals(S))
    t = 2e-3
    want = spla.splu((M + t * L).tocsc()).solve(m * H0)
    got = mean_curvature(S, t)
    np.testing.assert_allclose(mean_curvature(S, 0.0), H0, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(got - want)) < 1e-10 * np.max(np.abs(want))
    # smoothing shrinks the spread of the bumps
    assert np.std(got) < 0.8 * np.std(H0)


def test_smoothing_does_not_depend_on_the_vertex_order():
    # the solve is factored in its own (reverse Cuthill-McKee) order: a shuffled copy of
    # the mesh gets the same smoothed curvature at every vertex
    V, F = bumpy_sphere([[1, 0, 0], [0, 1, 0], [0, 0, -1]], [0.4, -0.2, 0.3])
    perm = np.random.default_rng(3).permutation(len(V))  # vertex i becomes perm[i]
    V2 = np.empty_like(V)
    V2[perm] = V
    want = mean_curvature(Shape(V, F), 2e-3)
    got = mean_curvature(Shape(V2, perm[F]), 2e-3)[perm]
    assert np.max(np.abs(got - want)) < 1e-12 * np.max(np.abs(want))
    assert np.std(want) > 0.05 * np.max(np.abs(want))  # not flat: the bumps are there


def test_curvature_smoothing_falls_back_to_conjugate_gradients(monkeypatch):
    from hkmatch import _core

    V, F = bumpy_sphere([[1, 0, 0], [0, 1, 0], [0, 0, -1]], [0.4, -0.2, 0.3])
    direct = mean_curvature(Shape(V, F), 2e-3)

    class Broken:
        def __init__(self, *args):
            raise ValueError("`matrix` is not positive definite")

    monkeypatch.setattr(_core, "Cholesky", Broken)
    fallback = mean_curvature(Shape(V, F), 2e-3)
    assert np.max(np.abs(fallback - direct)) < 1e-4 * np.max(np.abs(direct))
    assert not np.array_equal(fallback, direct)  # the other path did run


def test_curvature_scale_does_not_depend_on_the_resolution():
    # the diffusion time is intrinsic (area-normalised): a mesh and its 4x subdivision
    # agree at the original vertices once smoothed; unsmoothed, the flat midpoints of
    # the subdivision take no curvature and the original vertices all of it
    V, F = bumpy_sphere([[1, 1, 0], [0, -1, 1]], [0.5, 0.3], width=0.5)
    S = Shape(V, F)
    V4, F4 = trimesh.remesh.subdivide(V, F)
    S4 = Shape(V4, F4)
    t = curvature_time(S.spectrum(40))
    assert t == CURVATURE_TIME / S.spectrum(40).evals[-1]
    n = len(V)
    a, b = mean_curvature(S, t), mean_curvature(S4, t)[:n]

    def rel(x: np.ndarray, y: np.ndarray) -> float:
        return float(np.mean(np.abs(x - y)) / np.mean(np.abs(x - x.mean())))

    assert rel(a, b) < 0.25
    assert rel(mean_curvature(S, 0.0), mean_curvature(S4, 0.0)[:n]) > 1.0


def _by_direction(src: Shape, tgt: Shape) -> np.ndarray:
    """Map every vertex of one bumpy sphere to the target vertex in the nearest direction."""
    from scipy.spatial import cKDTree

    def unit(V: np.ndarray) -> np.ndarray:
        P = V - V.mean(axis=0)
        return P / np.linalg.norm(P, axis=1, keepdims=True)

    return cKDTree(unit(tgt.V)).query(unit(src.V))[1].astype(np.int64)


def test_curvature_error_is_the_area_integral():
    # oracle: the lumped-area weighted integral over every vertex, in numpy
    S = Shape(*bumpy_sphere([[1, 0, 0], [0, 1, 0]], [0.5, 0.3], subdivisions=4, width=0.5))
    T = Shape(*bumpy_sphere([[1, 0, 0], [0, 0, 1]], [0.4, 0.3], subdivisions=4, width=0.5))
    sp_s = S.spectrum(40)
    image = _by_direction(S, T)
    # each shape smoothed for the time of its own spectrum
    hs = mean_curvature(S, curvature_time(sp_s))
    ht = mean_curvature(T, curvature_time(T.spectrum(40)))
    assert curvature_time(sp_s) != curvature_time(T.spectrum(40))
    m = S.laplacian()[1].diagonal()
    w = m / m.sum()
    want = float(w @ np.abs(hs - ht[image]) / (w @ np.abs(hs - w @ hs)))
    exact = CurvatureTest(S, T, (sp_s, T.spectrum(40)))
    assert exact.points.size == S.n_vertices  # fewer vertices than CURVATURE_SAMPLES
    assert abs(exact.score(image) - want) < 1e-12 * want
    assert want > 0.1  # the bumps differ: a real error, not round-off
    # a quarter of the vertices, spread over the surface, estimate the same integral
    quarter = CurvatureTest(S, T, (sp_s, T.spectrum(40)), n_samples=S.n_vertices // 4)
    assert quarter.points.size == S.n_vertices // 4
    assert abs(quarter.score(image) / want - 1) < 0.05
    # the right map of a shape onto itself has no error
    assert CurvatureTest(S, S, (sp_s, sp_s)).score(np.arange(S.n_vertices)) < 1e-12


def test_curvature_error_does_not_depend_on_the_resolution():
    # the same map between the same two surfaces, at 1x and at 4x the vertices
    Vs, Fs = bumpy_sphere([[1, 0, 0], [0, 1, 0]], [0.5, 0.3], width=0.5)
    Vt, Ft = bumpy_sphere([[1, 0, 0], [0, 0, 1]], [0.4, 0.3], width=0.5)
    errors = []
    for sub in (False, True):
        if sub:
            (Vs, Fs), (Vt, Ft) = trimesh.remesh.subdivide(Vs, Fs), trimesh.remesh.subdivide(Vt, Ft)
        S, T = Shape(Vs, Fs), Shape(Vt, Ft)
        errors.append(
            CurvatureTest(S, T, (S.spectrum(40), T.spectrum(40))).score(_by_direction(S, T))
        )
    # measured: 1.4 % apart
    assert abs(errors[1] / errors[0] - 1) < 0.05, errors


def _tube(
    bent: bool, n_s: int = 160, n_t: int = 24, r: float = 0.1, gap: float = 0.002, leg: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """A capped tube bent into a U whose legs nearly touch (``gap`` apart), or straight.

    Same vertices and faces either way: vertex ``i`` of one is vertex ``i`` of the other.
    """
    R = r + gap / 2  # bend radius of the centreline
    s = np.linspace(0.0, 2 * leg + np.pi * R, n_s)
    c = np.stack([np.zeros(n_s), s, np.zeros(n_s)], axis=1)
    tng = np.tile([0.0, 1.0, 0.0], (n_s, 1))
    if bent:
        for i, si in enumerate(s):
            a = float(np.clip((si - leg) / R, 0.0, np.pi))  # angle along the bend
            if si <= leg:
                c[i] = (-R, si, 0)
            elif a < np.pi:
                c[i], tng[i] = (-R * np.cos(a), leg + R * np.sin(a), 0), (np.sin(a), np.cos(a), 0)
            else:
                c[i], tng[i] = (R, leg - (si - leg - np.pi * R), 0), (0, -1, 0)
    z = np.array([0.0, 0.0, 1.0])
    th = np.linspace(0, 2 * np.pi, n_t, endpoint=False)
    rings = []
    for i in range(n_s):
        u = np.cross(tng[i], z)
        u /= np.linalg.norm(u)
        rings.append(c[i] + r * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * z))
    V = np.vstack(rings + [c[:1], c[-1:]])
    i, j = np.meshgrid(np.arange(n_s - 1), np.arange(n_t), indexing="ij")
    a, b = (i * n_t + j).ravel(), (i * n_t + (j + 1) % n_t).ravel()
    F = [np.stack([a, b, b + n_t], 1), np.stack([a, b + n_t, a + n_t], 1)]
    p0, p1, last = len(V) - 2, len(V) - 1, (n_s - 1) * n_t
    jj = np.arange(n_t)
    F += [np.stack([np.full(n_t, p0), (jj + 1) % n_t, jj], 1)]
    F += [np.stack([np.full(n_t, p1), last + jj, last + (jj + 1) % n_t], 1)]
    return V, np.concatenate(F)


def test_orientation_test_reads_cells_along_the_surface():
    # the legs of the U nearly touch: cells and triples taken through space mix the
    # two legs (measured: identity map 0.84); along the surface they do not
    bent, straight = Shape(*_tube(True)), Shape(*_tube(False))
    V, F = _tube(False)
    mirrored = Shape(V * np.array([1.0, 1.0, -1.0]), F)
    test = OrientationTest(bent, straight)
    assert test.score(test.query) > 0.98
    assert OrientationTest(bent, mirrored).score(test.query) < -0.98
    # the source side is the source's: kept for its next test, the same as a fresh
    # shape's, read-only; the target side is the new target's
    again = OrientationTest(bent, mirrored)
    assert again.query is test.query and again.src_sign is test.src_sign
    assert not again.query.flags.writeable
    fresh = OrientationTest(Shape(*_tube(True)), mirrored)
    for name in OrientationTest._SOURCE_SIDE:
        np.testing.assert_array_equal(getattr(fresh, name), getattr(test, name))
    assert again.score(test.query) == fresh.score(test.query) < -0.98
    np.testing.assert_array_equal(again.Vt, mirrored.V_normalized)
    # every cell's vertices are connected along the surface: no cell spans both legs
    legs = np.sign(bent.V[test.query, 0])
    upper = bent.V[test.query, 1] < 0.9  # below the bend
    for c in np.unique(test.cell):
        side = legs[(test.cell == c) & upper]
        assert side.size == 0 or abs(side.sum()) == side.size


def test_cell_scores_find_the_region_a_map_turns_over(mirror_shape):
    """Identity on one side of a plane, the mirror x -> -x on the other."""
    from scipy.spatial import cKDTree

    V = mirror_shape.V
    ident = np.arange(len(V))
    _, mirror = cKDTree(V).query(V * np.array([-1.0, 1.0, 1.0]))
    region = V[:, 1] > 0.2 * np.abs(V[:, 1]).max()
    test = OrientationTest(mirror_shape, mirror_shape)
    assert test.labels.shape == (len(V),)
    np.testing.assert_array_equal(test.labels[test.query], test.cell)
    np.testing.assert_allclose(test.cell_scores(test.query), 1.0)
    np.testing.assert_allclose(test.cell_scores(mirror[test.query]), -1.0, atol=0.05)
    half = np.where(region, mirror, ident)
    cs = test.cell_scores(half[test.query])[test.labels]
    # measured: 6.6 % of the turned-over region and 94 % of the rest score above 0
    assert np.mean(cs[region] > 0) < 0.15
    assert np.mean(cs[~region] > 0) > 0.85
    np.testing.assert_array_equal(test.oriented(half), cs > 0)
    np.testing.assert_array_equal(test.oriented(half, -1), cs < 0)
    # the whole-map score is the triples' weighted mean, which the cells split up
    assert -0.5 < test.score(half[test.query]) < 0.5


def _folded_pool(src, tgt, truth):
    """A true map with one half folded over, as the pool sees it: ``(initial, problem,
    orientation test, curvature test, the vertices read, error of a map, its coarse
    refinement)``."""
    from conftest import K_FIGURE
    from hkmatch import geodesic_error
    from hkmatch.choice import _coarse
    from hkmatch.evaluate import farthest_point_sampling
    from hkmatch.propagation import Problem

    initial, _ = folded_map(src.V, truth, 1)
    pb = Problem(src, tgt, K_FIGURE, 16, None)
    orient = OrientationTest(src, tgt)
    curv = CurvatureTest(src, tgt, (pb.ss, pb.ts))
    need = np.union1d(orient.query, curv.points)
    pts = farthest_point_sampling(src, 256)

    def err(m):
        return float(geodesic_error(tgt, m[pts], truth[pts]).mean())

    # as the pool refines (on its samples only)
    return initial, pb, orient, curv, need, err, _coarse(pb, initial, need)[0]


def test_repair_maps_a_turned_over_region_from_the_rest(figure_pair, figure_source, figure_target):
    """A true map with one half folded over (mirrored) onto the other; refined plainly,
    a turned-over region stays (measured: orientation 0.76, error 0.024); refined
    from the cells that keep the orientation, it is gone (1.00, 0.002)."""
    from hkmatch.choice import Candidate, _repair

    src, tgt, truth = figure_source, figure_target, figure_pair.truth
    initial, pb, orient, curv, need, err, plain = _folded_pool(src, tgt, truth)
    c = Candidate(0, np.eye(2), plain)
    c.orientation = c.first_orientation = orient.score(plain[orient.query])
    c.curvature_error = curv.score(plain)
    assert c.orientation < 0.9 and err(plain) > 0.015
    assert _repair(pb, c, initial, orient, curv, need, 1) is True
    assert c.trusted is not None and 0.3 < c.trusted.mean() < 0.95
    assert c.orientation > 0.95 and c.first_orientation < 0.9
    assert err(c.refined) < 0.005
    assert c.curvature_error == pytest.approx(curv.score(c.refined))
    # a map that already keeps the orientation everywhere is left alone
    ok = Candidate(1, np.eye(2), truth.copy())
    ok.orientation = orient.score(truth[orient.query])
    assert _repair(pb, ok, truth, orient, curv, need, 1) is False
    assert ok.trusted is None
    np.testing.assert_array_equal(ok.refined, truth)


def test_a_repair_cannot_raise_the_bar(monkeypatch):
    """The orientation bar comes from the unrepaired pool (measured on SCAPE mesh059 ->
    mesh052: a repaired part swap raised the best score from 0.19 to 0.22 and, with
    the bar at 0.7 of that, pushed the right map, at 0.14, out of the choice)."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    n = 40
    orient = SimpleNamespace(query=np.arange(n))
    rng = np.random.default_rng(0)
    V = rng.standard_normal((n, 3))
    pb = SimpleNamespace(tgt=SimpleNamespace(V_normalized=V))

    def cand(index, first, now, curvature, image):
        c = ch.Candidate(index, np.eye(2), image)
        c.first_orientation, c.orientation, c.curvature_error = first, now, curvature
        return c

    right = cand(0, 0.14, 0.14, 0.38, np.arange(n))
    repaired = cand(1, 0.10, 0.22, 0.49, np.roll(np.arange(n), 7))
    other = cand(2, 0.19, 0.19, 0.65, np.roll(np.arange(n), 19))
    monkeypatch.setattr(ch, "evaluate_pool", lambda *a, **k: [right, repaired, other])
    monkeypatch.setattr(ch, "orientation_term", lambda *a, **k: None)
    energies = np.array([1.0, 2.0, 3.0])
    got = ch.choose(
        pb, None, energies, [0, 1, 2], orient, resolve_flips=True, exclude_identity=False
    )
    assert got.best is right
    # were the bar set from the repaired scores, the right map would be out
    for c in (right, repaired, other):
        c.first_orientation = c.orientation
    got = ch.choose(
        pb, None, energies, [0, 1, 2], orient, resolve_flips=True, exclude_identity=False
    )
    assert got.best is repaired


def test_second_chances_rebuild_a_mixed_map_but_leave_a_mirror(monkeypatch):
    """The repairs go to every candidate between ``-ORIENTATION_BAR`` and
    ``ORIENTATION_BAR`` of the pool's best score: the trusted-cell rounds while they
    help, then the orientation term.  One below 0 goes on only while its first round
    takes it above 0 (else it is a mirror image with a region right: no more rounds,
    no term), and one at or below ``-ORIENTATION_BAR`` of the best gets nothing."""
    import hkmatch.choice as ch

    def cand(index, score):
        c = ch.Candidate(index, np.eye(2), np.arange(4))
        c.orientation = c.first_orientation = score
        return c

    scores = (0.9, 0.3, -0.1, -0.2, -0.5, -0.7, -0.5)
    cands = [cand(i, v) for i, v in enumerate(scores)]
    rounds: dict[int, int] = {}
    repaired, reoriented = [], []

    def repair(pb, c, initial, orient, curv, need, sign):
        repaired.append(c.index)
        if rounds.get(c.index, 0) > 0:
            rounds[c.index] -= 1
            c.orientation += sign * 0.3
            return True
        return False

    monkeypatch.setattr(ch, "_repair", repair)
    monkeypatch.setattr(ch, "_reorient", lambda pb, c, *a: reoriented.append(c.index))
    monkeypatch.setattr(ch, "orientation_term", lambda *a, **k: "term")
    # 1 below the bar (0.63) is raised once; 2 is rebuilt in two rounds across 0; 3 no
    # round moves; 4 and 6 are raised but stay below 0; 5 is a mirror image (-0.63)
    rounds.update({1: 1, 2: 2, 3: 0, 4: 3, 6: 1})
    ch._second_chances(None, cands, [None] * len(cands), None, None, None, 1)
    assert repaired == [1, 1, 2, 2, 2, 3, 4, 6]
    assert reoriented == [1, 2]
    assert cands[2].orientation == pytest.approx(0.5)
    assert cands[4].orientation == pytest.approx(-0.2) and cands[5].orientation == -0.7
    # a self-map's reversing sign: the scores count with the sign
    for c, v in zip(cands, scores):
        c.orientation = -v
    rounds.clear()
    rounds.update({2: 2})
    repaired.clear()
    reoriented.clear()
    ch._second_chances(None, cands, [None] * len(cands), None, None, None, -1)
    assert repaired == [1, 2, 2, 2, 3, 4, 6] and reoriented == [1, 2]
    assert cands[2].orientation == pytest.approx(-0.5)


def _choose_from(monkeypatch, pb, orient, pool, energies):
    """``choice.choose`` on the candidates ``pool`` as step 6's evaluated pool (orientation
    preserving, not a self-map), the landmark sets' ``energies`` given."""
    import hkmatch.choice as ch

    energies = np.asarray(energies, dtype=float)
    monkeypatch.setattr(ch, "evaluate_pool", lambda *a, **k: pool)
    monkeypatch.setattr(ch, "orientation_term", lambda *a, **k: None)
    return ch.choose(
        pb,
        None,
        energies,
        list(range(len(energies))),
        orient,
        resolve_flips=True,
        exclude_identity=False,
    )


def test_only_a_repaired_candidate_below_the_bar_is_left_for_the_rescue(monkeypatch):
    """``Choice.excluded``: below the bar, but raised by a repair (a right map with a
    region still turned over); not one no repair moved, nor a reversing one."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    n = 40
    orient = SimpleNamespace(query=np.arange(n))
    V = np.random.default_rng(0).standard_normal((n, 3))
    pb = SimpleNamespace(tgt=SimpleNamespace(V_normalized=V))

    def cand(index, first, now, curvature):
        c = ch.Candidate(index, np.eye(2), np.roll(np.arange(n), 5 * index))
        c.first_orientation, c.orientation, c.curvature_error = first, now, curvature
        return c

    right = cand(0, 0.9, 0.9, 0.3)
    raised = cand(1, 0.1, 0.5, 0.6)  # bar 0.63
    unmoved = cand(2, 0.4, 0.4, 0.7)
    reversed_ = cand(3, -0.5, -0.5, 0.8)
    pool = [right, raised, unmoved, reversed_]
    monkeypatch.setattr(ch, "evaluate_pool", lambda *a, **k: pool)
    monkeypatch.setattr(ch, "orientation_term", lambda *a, **k: None)
    energies = np.array([1.0, 2.0, 3.0, 4.0])
    got = ch.choose(
        pb, None, energies, [0, 1, 2, 3], orient, resolve_flips=True, exclude_identity=False
    )
    assert got.best is right and got.bar == pytest.approx(0.63)
    assert got.excluded == [raised]
    got = ch.choose(
        pb, None, energies, [0, 1, 2, 3], orient, resolve_flips=False, exclude_identity=False
    )
    assert got.excluded == []


def test_the_candidates_the_distortion_overruled_are_kept_best_curvature_first(monkeypatch):
    """``Choice.overruled``: every candidate let in with a lower curvature error than the
    winner's, in order of curvature error; none when the curvature chose."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    n = 40
    orient = SimpleNamespace(query=np.arange(n))
    V = np.random.default_rng(0).standard_normal((n, 3))
    pb = SimpleNamespace(tgt=SimpleNamespace(V_normalized=V))

    def cand(index, curvature, distortion):
        image = np.arange(n)
        image[:8] = np.roll(image[:8], index)  # each a different swapped part
        c = ch.Candidate(index, np.eye(2), image)
        c.first_orientation = c.orientation = 0.9
        c.curvature_error, c._d = curvature, distortion
        return c

    def measure(pb_, orient_, cands):
        for c in cands:
            c.distortion = c._d

    monkeypatch.setattr(ch, "_measure_distortions", measure)
    monkeypatch.setattr(ch, "orientation_term", lambda *a, **k: None)
    for dists, best, overruled in (
        ((0.05, 0.04, 0.03, 0.01), 2, [0, 1]),  # the third-best curvature keeps the distances
        ((0.01, 0.03, 0.04, 0.02), 0, []),  # the curvature's own choice
    ):
        pool = [cand(i, cu, d) for i, (cu, d) in enumerate(zip((0.300, 0.304, 0.306, 0.5), dists))]
        monkeypatch.setattr(ch, "evaluate_pool", lambda *a, pool=pool, **k: pool)
        got = ch.choose(
            pb, None, np.ones(4), [0, 1, 2, 3], orient, resolve_flips=True, exclude_identity=False
        )
        assert got.best is pool[best]
        assert [c.index for c in got.overruled] == overruled


def test_a_descriptor_winner_leaves_the_best_landmark_candidate_as_its_rival(monkeypatch):
    """``Choice.rival``: when the landmark-free candidate wins, the landmark candidate
    above the bar with the lowest curvature error (not one below the bar, nor a
    reversing one); empty when a landmark set wins."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    n = 40
    orient = SimpleNamespace(query=np.arange(n))
    V = np.random.default_rng(0).standard_normal((n, 3))
    pb = SimpleNamespace(tgt=SimpleNamespace(V_normalized=V))

    def cand(index, first, curvature):
        c = ch.Candidate(index, np.eye(2), np.roll(np.arange(n), 5 * index + 5))
        c.first_orientation = c.orientation = first
        c.curvature_error = curvature
        return c

    for desc_curvature, rival in ((0.30, [1]), (0.60, [])):
        desc = cand(-1, 0.9, desc_curvature)
        pool = [
            cand(0, 0.5, 0.36),  # below the bar (0.63): not a rival
            cand(1, 0.9, 0.45),
            cand(2, 0.8, 0.50),
            cand(3, -0.9, 0.31),  # reversing
            desc,
        ]
        got = _choose_from(monkeypatch, pb, orient, pool, np.ones(4))
        assert (got.best is desc) is (desc_curvature == 0.30)
        assert [c.index for c in got.rival] == rival


def test_the_distortion_does_not_judge_a_map_that_differs_on_most_of_the_body(monkeypatch):
    """A front/back-turned body keeps the distances: a candidate whose map differs from
    the curvature's choice on more than ``SWAPPED_PART`` of the points takes part
    neither in a near-tie nor in a contested call, however low its distortion."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    n = 40
    orient = SimpleNamespace(query=np.arange(n))
    V = np.random.default_rng(0).standard_normal((n, 3)) * 10  # points far apart
    pb = SimpleNamespace(tgt=SimpleNamespace(V_normalized=V))
    turned = np.roll(np.arange(n), 5)  # every image elsewhere
    part = np.arange(n)
    part[:8] = np.roll(part[:8], 1)  # a fifth of them
    measured = []

    def measure(pb_, orient_, cands):
        measured.extend(c.index for c in cands)
        for c in cands:
            c.distortion = c._d

    def run(*cands, energies):
        pool = []
        for index, (image, curvature, distortion) in enumerate(cands):
            c = ch.Candidate(index, np.eye(2), image)
            c.first_orientation = c.orientation = 0.9
            c.curvature_error, c._d = curvature, distortion
            pool.append(c)
        monkeypatch.setattr(ch, "evaluate_pool", lambda *a, **k: pool)
        measured.clear()
        got = ch.choose(
            pb,
            None,
            np.asarray(energies, dtype=float),
            list(range(len(pool))),
            orient,
            resolve_flips=True,
            exclude_identity=False,
        )
        return got, pool

    monkeypatch.setattr(ch, "_measure_distortions", measure)
    monkeypatch.setattr(ch, "orientation_term", lambda *a, **k: None)
    right = np.arange(n)
    assert not ch._swapped_part(
        pb, orient, ch.Candidate(0, None, turned), ch.Candidate(1, None, right)
    )
    assert ch._swapped_part(pb, orient, ch.Candidate(0, None, part), ch.Candidate(1, None, right))
    # a near-tie: the turned body is left out, the swapped part is judged
    got, pool = run(
        (right, 0.297, 0.05), (turned, 0.300, 0.01), (part, 0.301, 0.03), energies=[1, 1, 1]
    )
    assert got.best is pool[2] and sorted(measured) == [0, 2]
    got, pool = run((right, 0.297, 0.05), (turned, 0.300, 0.01), energies=[1, 1])
    assert got.best is pool[0] and measured == [] and got.overruled == []
    # contested (4 % behind, lower energy and distortion): only a swapped part
    got, pool = run((right, 0.288, 0.05), (turned, 0.300, 0.01), energies=[1.0, 0.9])
    assert got.best is pool[0] and measured == []
    got, pool = run((right, 0.288, 0.05), (part, 0.300, 0.01), energies=[1.0, 0.9])
    assert got.best is pool[1] and sorted(measured) == [0, 1]


def test_geodesic_distortion_against_dijkstra(figure_source, figure_permuted):
    """Oracle: scipy's Dijkstra on the edge graph, every pair of the points."""
    from hkmatch.choice import geodesic_distortion
    from hkmatch.evaluate import _edge_graph
    from scipy.sparse.csgraph import dijkstra

    S, (T, truth) = figure_source, figure_permuted
    pts = np.arange(0, S.n_vertices, 97)
    # a permuted copy mapped exactly keeps every distance
    assert geodesic_distortion(S, T, truth, pts) == pytest.approx(0.0, abs=1e-12)
    folded, _ = folded_map(S.V, truth, 1)

    ds = dijkstra(_edge_graph(S), indices=pts)[:, pts] / np.sqrt(S.area)
    dt = dijkstra(_edge_graph(T), indices=folded[pts])[:, folded[pts]] / np.sqrt(T.area)
    want = float(np.mean(np.abs(ds - dt)))
    assert want > 0.01  # folding half of the figure over moves its distances
    assert geodesic_distortion(S, T, folded, pts) == pytest.approx(want, rel=1e-9)


def test_a_near_tie_is_decided_by_the_geodesic_distortion(
    monkeypatch, figure_source, figure_permuted
):
    """Two oriented candidates within NEAR_TIE in curvature error: the one that keeps
    the distances wins, and the match is reported as ambiguous (ratio just above 1);
    a clear curvature difference is left to the curvature."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    S, (T, truth) = figure_source, figure_permuted
    # a third of the figure mirrored across a plane: a swapped part of a bent figure,
    # so its distances to the rest change
    part = S.V[:, 1] > np.quantile(S.V[:, 1], 2 / 3)
    mirrored = np.where(part, truth[mirror_ids(S.V, 1)], truth)
    pb = SimpleNamespace(src=S, tgt=T)
    orient = SimpleNamespace(query=np.arange(0, S.n_vertices, 11))
    assert ch._swapped_part(
        pb, orient, *(ch.Candidate(i, np.eye(2), m) for i, m in enumerate((mirrored, truth)))
    )

    def cand(index, curvature, image):
        c = ch.Candidate(index, np.eye(2), image)
        c.first_orientation = c.orientation = 0.95
        c.curvature_error = curvature
        return c

    for wrong_curvature, right_wins in ((0.297, True), (0.25, False)):
        right, wrong = cand(0, 0.300, truth), cand(1, wrong_curvature, mirrored)
        got = _choose_from(monkeypatch, pb, orient, [wrong, right], [1.0, 1.0])
        assert (got.best is right) is right_wins
        if right_wins:
            assert got.runner_up_ratio == pytest.approx(0.300 / wrong_curvature)
        else:  # the curvature's own call, and a swapped part is no clearly different map
            assert np.isnan(got.runner_up_ratio)
        # the distortion overruled the lower curvature error: left for the rescue
        assert got.overruled == ([wrong] if right_wins else [])
        if right_wins:
            assert right.distortion == pytest.approx(0.0, abs=1e-12)
            assert wrong.distortion > 0.01
        else:  # no near-tie: no distortion measured
            assert np.isnan(right.distortion) and np.isnan(wrong.distortion)


def test_a_contested_call_needs_the_energy_and_the_distortion(
    monkeypatch, figure_source, figure_permuted
):
    """A landmark candidate up to CONTESTED behind the winner in curvature takes its
    place only when its landmark energy and its geodesic distortion are both lower;
    the distortions are measured only when the energy lets the contender in."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    S, (T, truth) = figure_source, figure_permuted
    folded, _ = folded_map(S.V, truth, 1)  # half of the figure folded over: distorted
    pb = SimpleNamespace(src=S, tgt=T)
    orient = SimpleNamespace(query=np.arange(0, S.n_vertices, 11))
    assert ch.NEAR_TIE < 0.300 / 0.288 - 1 < ch.CONTESTED < 0.300 / 0.280 - 1

    def run(leader, contender, energies):
        """``leader``/``contender``: (image, curvature); index 0 leads, 1 contends."""
        cands = []
        for index, (image, curvature) in enumerate((leader, contender)):
            c = ch.Candidate(index, np.eye(2), image)
            c.first_orientation = c.orientation = 0.95
            c.curvature_error = curvature
            cands.append(c)
        return _choose_from(monkeypatch, pb, orient, cands, energies), cands

    # the folded map leads by 4 %; the right one has the lower energy and distortion
    got, (wrong, right) = run((folded, 0.288), (truth, 0.300), [1.0, 0.9])
    assert got.best is right and got.overruled == [wrong]
    assert right.distortion == pytest.approx(0.0, abs=1e-12) and wrong.distortion > 0.01
    # reported as ambiguous: the ratio to the curvature's choice, though the two maps
    # differ on half of the figure only (not a clearly different solution)
    assert got.runner_up_ratio == pytest.approx(0.300 / 0.288)
    # its energy is higher: the curvature decides, and no distortion is measured
    got, (wrong, right) = run((folded, 0.288), (truth, 0.300), [1.0, 1.1])
    assert got.best is wrong and got.overruled == []
    assert np.isnan(right.distortion) and np.isnan(wrong.distortion)
    # more than CONTESTED behind: the curvature decides whatever the energy
    got, (wrong, right) = run((folded, 0.280), (truth, 0.300), [1.0, 0.9])
    assert got.best is wrong and np.isnan(right.distortion)
    assert np.isnan(got.runner_up_ratio)  # the curvature's own call: no clearly different map
    # a lower energy alone does not overrule the curvature: the contender distorts more
    got, (right, wrong) = run((truth, 0.288), (folded, 0.300), [1.0, 0.9])
    assert got.best is right
    assert wrong.distortion > right.distortion


def test_a_contest_needs_a_distortion_lower_by_more_than_its_window(
    monkeypatch, figure_source, figure_permuted
):
    """The contender's geodesic distortion must be below the winner's by more than
    CONTESTED: two coarse maps of one solution differ by a few per cent in it, and a
    part swap the energy prefers (TOSCA horse6 -> horse14 at 4x subdivision: 1.0 %
    lower) must not overrule the curvature on that."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    S, (T, truth) = figure_source, figure_permuted
    folded, _ = folded_map(S.V, truth, 1)
    pb = SimpleNamespace(src=S, tgt=T)
    orient = SimpleNamespace(query=np.arange(0, S.n_vertices, 11))
    lead_distortion = 0.03

    def run(contender_distortion):
        lead, rival = ch.Candidate(0, np.eye(2), folded), ch.Candidate(1, np.eye(2), truth)
        lead.curvature_error, rival.curvature_error = 0.288, 0.300
        for c in (lead, rival):
            c.first_orientation = c.orientation = 0.95
        given = {0: lead_distortion, 1: contender_distortion}

        def measure(pb, orient, cands):
            for c in cands:
                c.distortion = given[c.index]

        monkeypatch.setattr(ch, "_measure_distortions", measure)
        got = _choose_from(monkeypatch, pb, orient, [lead, rival], [1.0, 0.9])
        return got.best is rival

    edge = lead_distortion / (1.0 + ch.CONTESTED)
    assert run(0.99 * edge)
    assert not run(1.01 * edge)
    assert not run(0.99 * lead_distortion)  # lower, but within the window


def test_a_descriptor_winner_is_contested_with_the_energy_its_map_implies(
    monkeypatch, figure_source, figure_permuted
):
    """The landmark-free candidate has no landmark energy of its own: ``implied`` gives
    the energy of the landmarks its coarse map implies, and a landmark candidate with a
    lower energy and distortion takes its place; without ``implied`` it is not contested,
    and ``implied`` is asked only when the descriptor candidate leads."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    S, (T, truth) = figure_source, figure_permuted
    folded, _ = folded_map(S.V, truth, 1)
    pb = SimpleNamespace(src=S, tgt=T)
    orient = SimpleNamespace(query=np.arange(0, S.n_vertices, 11))

    def run(leads, implied):
        desc = ch.Candidate(-1, np.eye(2), folded if leads else truth)
        sets = ch.Candidate(0, np.eye(2), truth if leads else folded)
        desc.curvature_error, sets.curvature_error = (0.288, 0.300) if leads else (0.300, 0.288)
        for c in (desc, sets):
            c.first_orientation = c.orientation = 0.95
        monkeypatch.setattr(ch, "evaluate_pool", lambda *a, **k: [desc, sets])
        monkeypatch.setattr(ch, "orientation_term", lambda *a, **k: None)
        asked = []

        def energy(c):
            asked.append(c)
            return implied

        got = ch.choose(
            pb,
            None,
            np.array([0.9]),
            [0],
            orient,
            resolve_flips=True,
            exclude_identity=False,
            implied=None if implied is None else energy,
        )
        return got, desc, sets, asked

    got, desc, sets, asked = run(True, 1.0)
    assert got.best is sets and asked == [desc]
    assert sets.distortion == pytest.approx(0.0, abs=1e-12) and desc.distortion > 0.01
    assert got.overruled == [desc]
    # the map implies a lower energy than the set's: the curvature decides
    got, desc, sets, asked = run(True, 0.8)
    assert got.best is desc and asked == [desc] and np.isnan(sets.distortion)
    # no energy to compare with: not contested
    got, desc, sets, _ = run(True, None)
    assert got.best is desc and np.isnan(sets.distortion)
    # a landmark winner: nothing is asked
    got, desc, sets, asked = run(False, 1.0)
    assert got.best is sets and asked == []


def test_the_implied_energy_is_that_of_the_search_landmarks_and_their_images(
    figure_source, figure_target, monkeypatch
):
    """``implied`` (what the match gives the choice): the heat-kernel-map energy, on the
    search sample, of the sets' source landmarks (every set has the same ones) and their
    images under the candidate's coarse map; for the descriptor candidate too."""
    import hkmatch.choice as ch
    from hkmatch import matching

    seen = {}
    real_choose, real_search = matching.choose, matching.search

    def spy_search(*args, **kwargs):
        seen["found"] = real_search(*args, **kwargs)
        return seen["found"]

    def spy_choose(pb, *args, **kwargs):
        seen.update(pb=pb, implied=kwargs["implied"])
        seen["choice"] = real_choose(pb, *args, **kwargs)
        return seen["choice"]

    monkeypatch.setattr(matching, "search", spy_search)
    monkeypatch.setattr(matching, "choose", spy_choose)
    hkmatch.match(figure_source, figure_target)
    found, pb, implied = seen["found"], seen["pb"], seen["implied"]
    assert np.all(found.sets[:, :, 0] == found.sets[:1, :, 0])
    src = found.sets[0, :, 0]
    cands = seen["choice"].evaluated
    assert any(not c.from_landmarks for c in cands)
    for c in cands:
        images = ch.coarse_images(pb, c, src)[src]
        want = pb.energies(np.stack([src, images], axis=1)[None], found.sample, None)[0]
        assert implied(c) == pytest.approx(float(want), rel=1e-12)
        assert np.isfinite(want)


def test_reorient_turns_a_folded_half_back(figure_pair, figure_source, figure_target):
    """The pool's last repair (:func:`hkmatch.choice._reorient`): orientation-aware
    refinement from the whole initial map, kept only when it scores better."""
    from hkmatch.choice import Candidate, _reorient, orientation_term

    src, tgt, truth = figure_source, figure_target, figure_pair.truth
    initial, pb, orient, curv, need, err, plain = _folded_pool(src, tgt, truth)
    term = orientation_term(pb, 1)
    c = Candidate(0, np.eye(2), plain)
    c.orientation = orient.score(plain[orient.query])
    c.trusted = np.ones(src.n_vertices, dtype=bool)
    assert c.orientation < 0.9
    # better oriented but carrying the curvature worse (than a perfect 0): left alone
    c.curvature_error = 0.0
    assert _reorient(pb, c, initial, orient, curv, need, term) is False
    assert c.term is None and c.trusted is not None
    np.testing.assert_array_equal(c.refined, plain)
    c.curvature_error = curv.score(plain)
    assert _reorient(pb, c, initial, orient, curv, need, term) is True
    assert c.orientation > 0.99 and c.trusted is None and c.term is term
    assert err(c.refined) < 0.005
    assert c.curvature_error == pytest.approx(curv.score(c.refined))
    # a better-oriented map is left alone
    ok = Candidate(1, np.eye(2), truth.copy())
    ok.orientation = 1.0
    assert _reorient(pb, ok, initial, orient, curv, need, term) is False
    np.testing.assert_array_equal(ok.refined, truth)
    # the mirror wanted (symmetry()): the term's sign is -1; no flips: no term
    assert orientation_term(pb, -1).sign == -1
    assert orientation_term(pb, 0) is None


def test_the_final_refinement_carries_the_winners_orientation_term(
    figure_source, figure_target, monkeypatch
):
    """A winner whose coarse map the orientation term made (``Candidate.term``) is
    refined with it; otherwise, and with landmarks given, the final refinement is plain."""
    import hkmatch.choice as ch
    from hkmatch import matching
    from hkmatch.refine import OrientationTerm

    seen = []
    real = matching.refine_map

    def spy(*args, **kwargs):
        seen.append(kwargs.get("orientation"))
        return real(*args, **kwargs)

    monkeypatch.setattr(matching, "refine_map", spy)
    # the forward run alone (step 9's run back would refine, and choose, again)
    m = hkmatch.match(figure_source, figure_target, two_way=False)
    assert seen == [None]
    made = []
    real_choose = ch.choose

    def reoriented(pb, *args, **kwargs):
        got = real_choose(pb, *args, **kwargs)
        got.best.term = ch.orientation_term(pb, got.sign)
        made.append(got.best.term)
        return got

    monkeypatch.setattr(matching, "choose", reoriented)
    seen.clear()
    hkmatch.match(figure_source, figure_target, two_way=False)
    assert isinstance(made[0], OrientationTerm) and seen[0] is made[0]
    seen.clear()
    hkmatch.match(figure_source, figure_target, landmarks=m.landmarks)
    assert seen == [None]


def test_orientation_term_scales_each_shapes_own_operators(figure_source, figure_target):
    """The term's operators are those of the M-norm-scaled signatures (what
    ``fmap.fit_descriptors`` builds), from operators computed once per shape."""
    from conftest import K_FIGURE
    from hkmatch import fmap
    from hkmatch.choice import _shape_operators, _wks, orientation_term
    from hkmatch.propagation import Problem

    pb = Problem(figure_source, figure_target, K_FIGURE, 16, None)
    term = orientation_term(pb, 1)
    ws, wt = _wks(pb)
    norm = fmap._m_norms(figure_source.laplacian()[1].diagonal(), ws)
    k = K_FIGURE // 2
    want_s = fmap.orientation_operators(figure_source, pb.ss, ws / norm, k)
    want_t = fmap.orientation_operators(figure_target, pb.ts, wt / norm, k)
    scale = np.abs(want_s).max()
    np.testing.assert_allclose(term.source, want_s, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(term.target, want_t, rtol=0, atol=1e-12 * np.abs(want_t).max())
    # shape-only: the second pair of the same shapes reads them again
    assert _shape_operators(figure_source, pb.ss, k) is _shape_operators(figure_source, pb.ss, k)


def test_farthest_point_sampling_matches_its_oracle():
    """The per-column distances pick the samples of ``norm(points - points[c], axis=1)``
    (the oracle, written as first), ties included (duplicated points, a grid)."""
    from hkmatch.choice import _fps

    def oracle(points, n, start=0):
        n = min(n, len(points))
        chosen = np.empty(n, dtype=np.int64)
        chosen[0] = start
        d = np.linalg.norm(points - points[start], axis=1)
        for i in range(1, n):
            c = int(np.argmax(d))
            chosen[i] = c
            d = np.minimum(d, np.linalg.norm(points - points[c], axis=1))
        return chosen

    rng = np.random.default_rng(8)
    cloud = rng.normal(size=(3000, 3)) * [1.0, 1e-3, 1e3]
    grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3), axis=-1).reshape(-1, 3)
    twice = np.vstack([cloud[:500], cloud[:500]])
    for pts, n, start in ((cloud, 200, 0), (grid, 60, 17), (twice, 40, 3), (grid[:5], 9, 0)):
        got = _fps(pts, n, start)
        np.testing.assert_array_equal(got, oracle(pts, n, start))
    got = _fps(cloud, 50)
    assert len(np.unique(got)) == 50 and got[0] == 0


def test_coarse_images_repeat_the_judged_coarse_map(figure_pair, figure_source, figure_target):
    """:func:`hkmatch.choice.coarse_images` reads a candidate's coarse map on more vertices
    from its last step, as made (plain, from trusted cells, or with the orientation
    term): the images the pool read stay, and every other vertex gets what refining
    it with them would have given (the oracle: the refinement run again on all)."""
    from hkmatch.choice import Candidate, _coarse, coarse_images, orientation_term

    src, tgt, truth = figure_source, figure_target, figure_pair.truth
    initial, pb, orient, curv, need, err, plain = _folded_pool(src, tgt, truth)
    # the pool read a third of the points (on a larger shape: the two tests' points)
    part = need[::3]
    rest = np.setdiff1d(need, part)
    trusted = orient.oriented(plain, 1)
    assert not trusted.all()
    term = orientation_term(pb, 1)
    maps = []
    for how in ({}, {"trusted": trusted}, {"orientation": term}):
        ref, last = _coarse(pb, initial, part, **how)
        c = Candidate(0, np.eye(2), ref)
        c.last = last
        got = coarse_images(pb, c, need)
        np.testing.assert_array_equal(got[part], ref[part])
        np.testing.assert_array_equal(got[need], _coarse(pb, initial, need, **how)[0][need])
        # the other points were refined too (``ref`` kept their initial images)
        assert np.mean(got[rest] != ref[rest]) > 0.2
        maps.append(got)
    np.testing.assert_array_equal(maps[0][need], plain[need])
    assert err(maps[0]) < 0.03
    assert not np.array_equal(maps[1][need], plain[need])
    assert not np.array_equal(maps[2][need], plain[need])
    with pytest.raises(ValueError, match="no coarse refinement"):
        coarse_images(pb, Candidate(1, np.eye(2), plain), need)


def _spied_match(monkeypatch, source, target, **options):
    """``hkmatch.match`` with its choice and its final refinement watched: ``(problem,
    choice, orientation test, the refinement's initial map)``."""
    import hkmatch.choice as ch
    from hkmatch import matching

    chosen, starts = [], []
    real_choose, real_refine = ch.choose, matching.refine_map

    def spy_choose(pb, *args, **kwargs):
        got = real_choose(pb, *args, **kwargs)
        chosen.append((pb, got, args[3]))
        return got

    def spy_refine(source, target, initial, **kwargs):
        starts.append(np.array(initial))
        return real_refine(source, target, initial, **kwargs)

    monkeypatch.setattr(matching, "choose", spy_choose)
    monkeypatch.setattr(matching, "refine_map", spy_refine)
    hkmatch.match(source, target, **options)
    return (*chosen[0], starts[0])


def test_the_final_refinement_starts_from_the_winners_coarse_map(
    figure_source, figure_target, monkeypatch
):
    """Step 8 refines the map the choice judged: the winner's coarse map (with its
    images on the final refinement's rows), not a fresh map of its functional map."""
    import hkmatch.choice as ch

    pb, got, orient, start = _spied_match(monkeypatch, figure_source, figure_target)
    best = got.best
    np.testing.assert_array_equal(start[orient.query], best.refined[orient.query])
    # every row it reads (all of a small shape) is the winner's coarse map, refined
    np.testing.assert_array_equal(start, ch.coarse_images(pb, best, pb.s_ids))
    assert np.mean(start[pb.s_ids] != ch.pointwise(pb, best.fmap)[pb.s_ids]) > 0.05


def test_coarse_images_below_the_pool_samples(monkeypatch):
    """On a pair below ``POOL_REFINE_VERTICES`` vertices the coarse refinement runs on
    every vertex (no samples): its last step is the exact search, and the final
    refinement's start is still what re-running the winner's coarse refinement gives."""
    import hkmatch.choice as ch
    from hkmatch.datasets import articulated_pair

    pair = articulated_pair(700, seed=3)
    src, tgt = hkmatch.Shape(*pair.source), hkmatch.Shape(*pair.target)
    assert src.n_vertices < ch.POOL_REFINE_VERTICES
    pb, got, _, start = _spied_match(monkeypatch, src, tgt, k=40)
    best = got.best
    assert best.last is not None and best.last.sample is None
    initial = ch.pointwise(pb, best.fmap)
    oracle, _ = ch._coarse(pb, initial, pb.s_ids, trusted=best.trusted, orientation=best.term)
    np.testing.assert_array_equal(start[pb.s_ids], oracle[pb.s_ids])


def _rescue_setup(monkeypatch, figure_pair, figure_source, figure_target):
    """The figure pair's choice as :func:`hkmatch.choice.rescue` sees it: its problem,
    choice, orientation and curvature tests, the true map, the map with one half folded
    over, the same true map with every 7th image reversed (``worse``), two candidates
    other than the winner, and ``refine(maps)``: a stand-in refinement giving each of
    them its map of ``maps`` and recording the calls in ``calls``."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    truth = figure_pair.truth
    pb, got, orient, _ = _spied_match(monkeypatch, figure_source, figure_target)
    others = [c for c in got.evaluated if c is not got.best][:2]
    assert len(others) == 2
    calls: list = []

    def refine(maps):
        def f(c):
            calls.append(c)
            return maps[others.index(c)]

        return f

    return SimpleNamespace(
        pb=pb,
        got=got,
        orient=orient,
        curv=ch.CurvatureTest(figure_source, figure_target, (pb.ss, pb.ts)),
        truth=truth,
        folded=folded_map(figure_source.V, truth, 1)[0],
        worse=np.where(np.arange(len(truth)) % 7 == 0, truth[::-1], truth),
        others=others,
        calls=calls,
        refine=refine,
    )


def test_rescue_takes_an_excluded_candidate_whose_refined_map_wins(
    figure_pair, figure_source, figure_target, monkeypatch
):
    """A candidate the orientation bar left out replaces the winner only when its refined
    map reaches the bar and carries the curvature better than the winner's by more than
    ``RESCUE_MARGIN``; of several, the lowest curvature error (the first on a tie)."""
    import dataclasses

    import hkmatch.choice as ch

    r = _rescue_setup(monkeypatch, figure_pair, figure_source, figure_target)
    pb, orient, curv, truth, folded = r.pb, r.orient, r.curv, r.truth, r.folded
    others, calls, refine = r.others, r.calls, r.refine
    assert 0 < r.got.bar < 1
    # the folded "winner" below falls below the bar, where every other candidate would
    # be tried (the next test); here the winner keeps it
    got = dataclasses.replace(r.got, fallback=[])
    none = dataclasses.replace(got, excluded=[])
    assert ch.rescue(pb, none, orient, folded, refine([truth, truth])) is None and not calls
    one = dataclasses.replace(got, excluded=others[:1])
    c, fm, ratio = ch.rescue(pb, one, orient, folded, refine([truth]))
    assert c is others[0] and fm is truth and calls == [others[0]]
    assert ratio == pytest.approx(curv.score(folded) / curv.score(truth))
    assert ratio > 1 / (1 - ch.RESCUE_MARGIN)
    # the winner's own map: no margin; a bar it cannot reach: no rescue
    assert ch.rescue(pb, one, orient, truth, refine([truth])) is None
    assert (
        ch.rescue(pb, dataclasses.replace(one, bar=1.01), orient, folded, refine([truth])) is None
    )
    # a margin it does not clear
    margin = ch.RESCUE_MARGIN
    monkeypatch.setattr(ch, "RESCUE_MARGIN", 1.0 - 0.99 / ratio)
    assert ch.rescue(pb, one, orient, folded, refine([truth])) is None
    monkeypatch.setattr(ch, "RESCUE_MARGIN", margin)
    # a candidate the distortion overruled is tried the same way, after the excluded
    over = dataclasses.replace(got, excluded=[], overruled=others[:1])
    calls.clear()
    c, fm, _ = ch.rescue(pb, over, orient, folded, refine([truth]))
    assert c is others[0] and fm is truth and calls == [others[0]]
    assert ch.rescue(pb, over, orient, truth, refine([truth])) is None
    both = dataclasses.replace(got, excluded=others[1:], overruled=others[:1])
    calls.clear()
    assert ch.rescue(pb, both, orient, folded, refine([truth, truth]))[0] is others[1]
    assert calls == [others[1], others[0]]
    # the rival of a landmark-free winner is tried the same way, last
    riv = dataclasses.replace(got, excluded=others[1:], rival=others[:1])
    calls.clear()
    assert ch.rescue(pb, riv, orient, folded, refine([truth, truth]))[0] is others[1]
    assert calls == [others[1], others[0]]
    riv = dataclasses.replace(got, excluded=[], rival=others[:1])
    c, fm, _ = ch.rescue(pb, riv, orient, folded, refine([truth]))
    assert c is others[0] and fm is truth
    assert ch.rescue(pb, riv, orient, truth, refine([truth])) is None
    two = dataclasses.replace(got, excluded=others)
    assert ch.rescue(pb, two, orient, folded, refine([truth, truth]))[0] is others[0]
    worse = r.worse
    assert curv.score(worse) > curv.score(truth)
    assert orient.score(worse[orient.query]) >= got.bar  # both pass: the curvature decides
    assert ch.rescue(pb, two, orient, folded, refine([worse, truth]))[0] is others[1]


def test_a_winner_whose_refined_map_falls_below_the_bar_gives_way(
    figure_pair, figure_source, figure_target, monkeypatch
):
    """When the winner's own refined map scores below the bar, every other candidate
    (``Choice.fallback``) is refined, and the lowest curvature error among those that
    reach the bar wins without the margin; none reaching it, or no fallback, keeps the
    winner.  The ratio is the larger error over the smaller."""
    import dataclasses

    import hkmatch.choice as ch

    r = _rescue_setup(monkeypatch, figure_pair, figure_source, figure_target)
    pb, got, orient, curv, truth, folded = r.pb, r.got, r.orient, r.curv, r.truth, r.folded
    others, calls, refine, worse = r.others, r.calls, r.refine, r.worse
    assert got.fallback == [c for c in got.evaluated if c is not got.best]
    bar = orient.score(folded[orient.query]) + 0.01  # the folded winner falls below it
    assert orient.score(truth[orient.query]) > bar
    failed = dataclasses.replace(got, bar=bar, fallback=others, excluded=[], overruled=[])
    assert orient.score(worse[orient.query]) > bar and curv.score(worse) > curv.score(truth)
    c, fm, ratio = ch.rescue(pb, failed, orient, folded, refine([worse, truth]))
    assert c is others[1] and fm is truth and calls == others
    lo, hi = sorted((curv.score(folded), curv.score(truth)))
    assert ratio == pytest.approx(hi / lo) and ratio >= 1
    # no margin: a fallback wins even where the rescue's margin would refuse it
    monkeypatch.setattr(ch, "RESCUE_MARGIN", 0.99)
    assert ch.rescue(pb, failed, orient, folded, refine([worse, truth]))[0] is others[1]
    # ... but it must reach the bar
    assert ch.rescue(pb, failed, orient, folded, refine([folded, folded])) is None
    # a winner that keeps the bar: the fallback is not tried
    calls.clear()
    assert ch.rescue(pb, failed, orient, truth, refine([truth, truth])) is None and not calls
    # without a fallback (symmetry(), or no flips resolved) the winner stays
    alone = dataclasses.replace(failed, fallback=[])
    assert ch.rescue(pb, alone, orient, folded, refine([])) is None


def test_the_match_takes_a_rescued_candidate(figure_source, figure_target, monkeypatch):
    """When the rescue returns a candidate, the match reports it: its refined map, its
    landmarks and energy, and the ratio of the two curvature errors."""
    from hkmatch import matching

    seen = {}
    real_choose = matching.choose

    def spy_choose(pb, sets, energies, *args, **kwargs):
        got = real_choose(pb, sets, energies, *args, **kwargs)
        seen.update(pb=pb, choice=got, sets=sets, energies=energies)
        return got

    def rescued(pb, ch, orient, winner_map, refine):
        seen["winner_map"] = winner_map.copy()
        c = next(c for c in ch.evaluated if c is not ch.best and c.from_landmarks)
        seen["c"], seen["map"] = c, refine(c)
        return c, seen["map"], 1.5

    monkeypatch.setattr(matching, "choose", spy_choose)
    monkeypatch.setattr(matching, "rescue", rescued)
    m = hkmatch.match(figure_source, figure_target, two_way=False)  # the forward run alone
    c = seen["c"]
    np.testing.assert_array_equal(m.map, seen["map"])
    np.testing.assert_array_equal(m.landmarks, seen["sets"][c.index])
    assert m.energy == float(seen["energies"][c.index])
    assert m.origin == "landmarks" and m.runner_up_ratio == 1.5
    # a candidate is refined as step 8 refines the winner: on the winner, its final map
    best = seen["choice"].best
    again = matching.refined_candidate(seen["pb"], best, matching.MatchOptions())
    np.testing.assert_array_equal(again, seen["winner_map"])


def test_symmetry_rescues_nothing(figure_source, monkeypatch):
    """symmetry() keeps its choice: no candidate is left for a rescue."""
    from hkmatch import matching

    seen = []
    real_choose = matching.choose

    def spy_choose(*args, **kwargs):
        got = real_choose(*args, **kwargs)
        seen.append(got)
        return got

    monkeypatch.setattr(matching, "choose", spy_choose)
    hkmatch.symmetry(figure_source)
    assert seen and seen[0].excluded == [] and seen[0].overruled == []
    assert seen[0].fallback == [] and seen[0].rival == []


def test_the_pool_needs_twins_only_when_it_reverses_more_than_it_keeps():
    """``_needs_twins``: the most reversing candidate's mirror image would set a bar
    (``ORIENTATION_BAR`` of its score turned over) that no candidate reaches."""
    from types import SimpleNamespace

    import hkmatch.choice as ch

    def pool(*scores):
        return [SimpleNamespace(orientation=o) for o in scores]

    bar = ch.ORIENTATION_BAR
    assert ch._needs_twins(pool(-0.9, -0.8, -0.2), 1)  # every candidate a mirror image
    assert ch._needs_twins(pool(-0.9, 0.5 * bar), 1)  # the best far below the mirror's bar
    assert not ch._needs_twins(pool(-0.9, 0.9), 1)  # the usual pool: both orientations
    assert not ch._needs_twins(pool(-0.5, 0.36), 1)  # at the bar the mirror would set
    assert not ch._needs_twins(pool(0.1, 0.2), 1)  # nothing reversing to mirror
    assert ch._needs_twins(pool(0.9, 0.2), -1)  # symmetry()'s sign: reversing is wanted


def _mirrored_pool(monkeypatch, shape):
    """``shape``, a permuted copy of it and the copy's mirror map; every coarse map of a
    pool between two different shapes is replaced by its mirror image (a pool of mirror
    images), a self-map's (symmetry()) left as it is."""
    import hkmatch.choice as ch
    from conftest import permuted_copy

    V2, F2, truth = permuted_copy(shape.V, shape.F, seed=3)
    target = Shape(V2, F2, name="permuted mirror")
    inverse = np.empty_like(truth)
    inverse[truth] = np.arange(len(truth))
    mirror = truth[mirror_ids(shape.V, 0)[inverse]]  # x -> -x on the target's ids
    pointwise = ch.pointwise

    def mirrored(pb, C, rows=None):
        out = pointwise(pb, C) if rows is None else pointwise(pb, C, rows)
        if pb.src is pb.tgt:
            return out
        return np.where(out >= 0, mirror[np.maximum(out, 0)], -1)

    monkeypatch.setattr(ch, "pointwise", mirrored)
    return target, truth, mirror


def test_a_pool_of_mirror_images_gets_its_twins(monkeypatch, mirror_shape):
    """Every candidate of the pool mirrored: with the target's symmetry the twins come in
    and one wins (orientation preserving, the true map); without it a mirror image wins."""
    import hkmatch.matching as hm
    from conftest import K_FIGURE

    source = Shape(mirror_shape.V, mirror_shape.F)  # the fixture's spectra stay as they are
    target, truth, mirror = _mirrored_pool(monkeypatch, source)
    # step 6 alone: step 9's run back (its pool mirrored too) is not what is tested
    m = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    assert m.origin == "twin"
    assert m.orientation > 0.9
    assert np.mean(m.map == truth) > 0.95
    # the symmetry the twins were composed with is the target's own, found once
    kept = [v for k, v in target._derived.items() if k.startswith("mirror:")]
    assert len(kept) == 1 and np.mean(kept[0] == mirror) > 0.95

    asked = []
    monkeypatch.setattr(hm, "_mirror", lambda shape, opt: asked.append(shape) or None)
    m = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    assert asked == [target]  # asked for, and refused: no twins
    assert m.origin == "landmarks"
    assert m.orientation < -0.9
    assert np.mean(m.map == truth[mirror_ids(source.V, 0)]) > 0.95


def test_a_pool_with_both_orientations_asks_for_no_symmetry(monkeypatch, mirror_shape):
    """The usual pool (right maps beside mirror images): the twins are not made and the
    target's symmetry is never computed."""
    import hkmatch.matching as hm
    from conftest import K_FIGURE, permuted_copy

    source = Shape(mirror_shape.V, mirror_shape.F)  # the fixture's spectra stay as they are
    V2, F2, truth = permuted_copy(source.V, source.F, seed=3)
    target = Shape(V2, F2, name="permuted mirror")
    asked = []
    monkeypatch.setattr(hm, "_mirror", lambda shape, opt: asked.append(shape) or None)
    m = hkmatch.match(source, target, k=K_FIGURE)
    assert asked == []
    assert m.origin == "landmarks" and m.orientation > 0.9
    assert np.mean(m.map == truth) > 0.95


def test_a_failed_symmetry_leaves_the_twins_out_with_a_warning(monkeypatch, mirror_shape):
    """The self-match behind the twins fails: the pair is still matched (without twins,
    so the mirrored pool's mirror image) and a ShapeWarning names the error."""
    import hkmatch.matching as hm
    from conftest import K_FIGURE

    source = Shape(mirror_shape.V, mirror_shape.F)
    target, truth, _ = _mirrored_pool(monkeypatch, source)
    real = hm.match

    def failing(s, t, **kw):
        if s is t:
            raise RuntimeError("eigensolver broke down")
        return real(s, t, **kw)

    monkeypatch.setattr(hm, "match", failing)
    with pytest.warns(hkmatch.ShapeWarning, match=r"mirror twins failed \(RuntimeError: eigen"):
        m = hkmatch.match(source, target, k=K_FIGURE, two_way=False)  # step 6 alone
    assert m.origin == "landmarks" and m.orientation < -0.9
    assert [v for k, v in target._derived.items() if k.startswith("mirror:")] == [None]
