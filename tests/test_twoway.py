"""Step 9, the two-way check: agreement, inverse maps, the judgement, and match()."""

from __future__ import annotations

import hkmatch
import numpy as np
from conftest import K_FIGURE, mirror_ids, permuted_copy, random_rotation
from hkmatch import Shape
from hkmatch.choice import OrientationTest
from hkmatch.twoway import (
    AGREEMENT,
    AGREEMENT_RADIUS,
    COARSE_AGREEMENT,
    PART_FRACTION,
    PART_RADIUS,
    agreement,
    agrees,
    coarse_agreement,
    coarse_returns,
    inverse,
    judge,
    returns,
)
from scipy.spatial import cKDTree


def _pair(mirror_shape, seed=5):
    """A fresh copy of the mirror fixture and a permuted copy of it: (source, target, truth)."""
    source = Shape(mirror_shape.V, mirror_shape.F)  # the fixture's spectra stay as they are
    V2, F2, truth = permuted_copy(source.V, source.F, seed=seed)
    return source, Shape(V2, F2, name="permuted mirror"), truth


def _turned(source: Shape, truth: np.ndarray, degrees: float) -> np.ndarray:
    """The true map after turning the source about its z axis: smooth, orientation
    preserving and wrong (every vertex takes the true image of the vertex nearest to
    its turned position)."""
    a = np.radians(degrees)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    c = source.V.mean(axis=0)
    _, j = cKDTree(source.V).query((source.V - c) @ R.T + c)
    return truth[j]  # type: ignore[no-any-return]


def test_inverse_of_a_bijection_is_its_inverse(mirror_shape):
    source, target, truth = _pair(mirror_shape)
    back = inverse(source, target, truth)
    assert np.array_equal(back[truth], np.arange(source.n_vertices))
    # an unmapped source vertex is nobody's preimage; unreferenced target vertices get -1
    partial = truth.copy()
    partial[7] = -1
    assert 7 not in inverse(source, target, partial)


def test_agreement_counts_the_vertices_that_come_back(mirror_shape):
    source, target, truth = _pair(mirror_shape)
    back = inverse(source, target, truth)
    assert agreement(source, truth, back) == 1.0
    # half the source sent to its mirror image and back again by the true inverse
    mirror = mirror_ids(source.V, 0)
    half = source.V[:, 0] > np.median(source.V[:, 0]) + 0.1
    folded = np.where(half, truth[mirror], truth)
    got = agreement(source, folded, back)
    assert abs(got - (1 - half.mean())) < 0.02
    assert got < AGREEMENT
    # a vertex whose image is unmapped backwards does not come back
    lost = back.copy()
    lost[truth[:10]] = -1
    assert agreement(source, truth, lost) == 1.0 - 10 / source.n_vertices


def test_coarse_agreement_reads_the_mapped_target_vertices_only(mirror_shape):
    """The first look of step 9: over the target vertices the run back's coarse map
    maps (its refinement's samples), the fraction the forward map returns."""
    source, target, truth = _pair(mirror_shape)
    back = inverse(source, target, truth)
    assert coarse_agreement(target, back, truth) == 1.0
    # a sampled start map: only its mapped vertices count
    rng = np.random.default_rng(0)
    sampled = np.full(target.n_vertices, -1)
    keep = rng.choice(target.n_vertices, 200, replace=False)
    sampled[keep] = back[keep]
    assert coarse_agreement(target, sampled, truth) == 1.0
    assert coarse_agreement(target, back, truth, keep) == 1.0  # the same, points given
    # a forward map sending half the source to its mirror image: those samples whose
    # preimage lies in that half do not come back
    mirror = mirror_ids(source.V, 0)
    half = source.V[:, 0] > np.median(source.V[:, 0]) + 0.1
    folded = np.where(half, truth[mirror], truth)
    expected = 1 - np.mean(half[sampled[keep]])
    assert abs(coarse_agreement(target, sampled, folded) - expected) < 0.02
    assert coarse_agreement(target, sampled, folded) < COARSE_AGREEMENT
    # an unmapped forward image never returns; no mapped vertex: 0
    lost = truth.copy()
    lost[sampled[keep[:20]]] = -1
    assert coarse_agreement(target, sampled, lost) == 1.0 - 20 / 200
    assert coarse_agreement(target, np.full(target.n_vertices, -1), truth) == 0.0


def _part_elsewhere(shape: Shape, back: np.ndarray, fraction: float) -> np.ndarray:
    """``back`` (a map onto ``shape``) with the images in one end of ``shape`` (the
    ``fraction`` of its vertices of largest x) moved to the vertex of least x."""
    x = shape.V_normalized[:, 0]
    end = x >= np.quantile(x, 1 - fraction)
    out = back.copy()
    out[end[np.maximum(back, 0)] & (back >= 0)] = int(np.argmin(x))
    return out


def test_returns_count_the_part_a_map_sends_elsewhere(mirror_shape):
    """The second fraction of step 9's looks: of the vertices that come back, those
    that land farther than PART_RADIUS, against the distances computed by hand."""
    source, target, truth = _pair(mirror_shape)
    back = inverse(source, target, truth)
    assert returns(source, truth, back) == (1.0, 0.0)
    assert coarse_returns(target, back, truth) == (1.0, 0.0)
    moved = _part_elsewhere(source, back, 0.06)
    V = source.V_normalized
    d = np.linalg.norm(V - V[moved[truth]], axis=1)
    agree, part = returns(source, truth, moved)
    assert agree == np.mean(d <= AGREEMENT_RADIUS) == agreement(source, truth, moved)
    assert part == np.mean(d > PART_RADIUS)
    # most of the source comes back, and a part does not: 6 % of it, far away
    assert agree >= AGREEMENT and part > PART_FRACTION and abs(part - 0.06) < 0.01
    assert not agrees((agree, part), AGREEMENT) and agrees(returns(source, truth, back), AGREEMENT)
    # the same from the target's side, on a sampled start map
    keep = np.random.default_rng(0).choice(target.n_vertices, 300, replace=False)
    sampled = np.full(target.n_vertices, -1)
    sampled[keep] = moved[keep]
    Vt = target.V_normalized
    dt = np.linalg.norm(Vt[keep] - Vt[truth[sampled[keep]]], axis=1)
    c_agree, c_part = coarse_returns(target, sampled, truth)
    assert c_agree == np.mean(dt <= AGREEMENT_RADIUS) == coarse_agreement(target, sampled, truth)
    assert c_part == np.mean(dt > PART_RADIUS) > PART_FRACTION
    # an unmapped vertex counts in neither fraction
    lost = back.copy()
    lost[truth[:10]] = -1
    assert returns(source, truth, lost) == (1.0 - 10 / source.n_vertices, 0.0)


def test_judge_keeps_the_true_map_and_takes_it_from_either_side(mirror_shape):
    """The true map against a turned one, each way round: the true map wins by both
    measures, whichever run found it, and the ratio says by how much."""
    source, target, truth = _pair(mirror_shape)
    k = K_FIGURE
    spectra = (source.spectrum(k), target.spectrum(k))
    orient = OrientationTest(source, target)
    wrong = _turned(source, truth, 40.0)
    true_back, wrong_back = inverse(source, target, truth), inverse(source, target, wrong)
    assert agreement(source, truth, wrong_back) < AGREEMENT

    v = judge(source, target, truth, wrong_back, orient, spectra)
    assert not v.backward
    assert v.scores[0] < v.scores[1] and v.ratio == v.scores[1] / v.scores[0] > 1.5
    assert min(v.orientations) > 0.5  # both orientation preserving: the product decided

    v = judge(source, target, wrong, true_back, orient, spectra)
    assert v.backward
    assert v.scores[1] < v.scores[0] and v.ratio > 1.5


def test_judge_does_not_prefer_a_mirror_image(mirror_shape):
    """A mirror image keeps curvature and distances (the shape's own symmetry): the
    exact mirror image scores below a slightly noisy true map, and only the
    orientation keeps it out, whichever run found it."""
    source, target, truth = _pair(mirror_shape)
    k = K_FIGURE
    spectra = (source.spectrum(k), target.spectrum(k))
    orient = OrientationTest(source, target)
    mirrored = truth[mirror_ids(source.V, 0)]
    # the true map with every 10th vertex sent to the image of a neighbour
    nbr = source.adjacency().tocsr()
    noisy = truth.copy()
    for x in range(0, source.n_vertices, 10):
        noisy[x] = truth[nbr.indices[nbr.indptr[x]]]
    v = judge(source, target, noisy, inverse(source, target, mirrored), orient, spectra)
    assert v.scores[1] < v.scores[0]  # the product alone would take the mirror image
    assert not v.backward
    assert v.orientations[0] > 0.9 and v.orientations[1] < -0.9
    v = judge(source, target, mirrored, inverse(source, target, noisy), orient, spectra)
    assert v.scores[0] < v.scores[1]
    assert v.backward
    assert v.orientations[1] > 0.9 and v.orientations[0] < -0.9


def test_match_takes_the_run_back_when_the_forward_map_went_wrong(monkeypatch, mirror_shape):
    """The forward run's map replaced by a turned one (its last step): the run back
    disagrees, wins the judgement, and its map read forward is the result."""
    import hkmatch.matching as hm

    source, target, truth = _pair(mirror_shape, seed=11)
    wrong = _turned(source, truth, 40.0)
    real = hm.rescue
    calls = []

    def forward_goes_wrong(pb, ch, orient, full_map, refine):
        calls.append(pb.src)
        out = real(pb, ch, orient, full_map, refine)
        if pb.src is source:  # the forward run only
            full_map[:] = wrong
            return None
        return out

    monkeypatch.setattr(hm, "rescue", forward_goes_wrong)
    m = hkmatch.match(source, target, k=K_FIGURE)
    assert calls == [source, target]  # both runs, forward first
    assert m.origin == "reverse" and m.judged
    # the two runs disagreed: the turned map's vertices do not come back
    assert 0 <= m.agreement < AGREEMENT
    assert np.mean(m.map == truth) > 0.95
    assert m.orientation > 0.9
    assert m.runner_up_ratio > 1.5
    assert "two-way check" in m.timings and m.params["two_way"] is True
    # the landmarks are the run back's, source ids first, and valid on the two shapes
    assert m.landmarks.shape[1] == 2
    assert np.all(m.landmarks[:, 0] < source.n_vertices)
    assert np.all(m.landmarks[:, 1] < target.n_vertices)
    assert np.mean(truth[m.landmarks[:, 0]] == m.landmarks[:, 1]) >= 0.5

    calls.clear()
    m = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    assert calls == [source]  # no run back
    assert np.array_equal(m.map, wrong) and m.origin == "landmarks"
    assert "two-way check" not in m.timings and m.params["two_way"] is False
    assert np.isnan(m.agreement) and not m.judged


def _refined_sources(monkeypatch):
    """Spy on step 8: the list of the source shapes the final refinement runs for."""
    import hkmatch.matching as hm

    real, seen = hm._final_refinement, []

    def spy(src, *args):
        seen.append(src)
        return real(src, *args)

    monkeypatch.setattr(hm, "_final_refinement", spy)
    return seen


def test_two_runs_that_agree_leave_the_forward_map(monkeypatch, mirror_shape):
    """The usual case: the run back's coarse map agrees, so its winner is not refined,
    nothing is judged and the forward map stands."""
    import hkmatch.matching as hm

    source, target, truth = _pair(mirror_shape, seed=13)
    judged = []
    monkeypatch.setattr(hm, "judge", lambda *a: judged.append(a) or None)
    refined = _refined_sources(monkeypatch)
    starts = []
    real_begin = hm._begin

    def begin(src, *args):
        run = real_begin(src, *args)
        starts.append((src, run.start.copy(), run.read))
        return run

    monkeypatch.setattr(hm, "_begin", begin)
    measured = []  # the shapes whose map's heat-kernel residuals were measured
    real_residuals = hm.residuals
    monkeypatch.setattr(
        hm, "residuals", lambda pb, *a: measured.append(pb.src) or real_residuals(pb, *a)
    )
    m = hkmatch.match(source, target, k=K_FIGURE)
    assert judged == [] and refined == [source]  # the run back stopped before step 8
    assert measured == [source]  # the run back's Match.distance is never read
    assert [s for s, _, _ in starts] == [source, target]
    plain = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    assert np.array_equal(m.map, plain.map) and m.origin == plain.origin
    assert m.runner_up_ratio == plain.runner_up_ratio
    assert np.array_equal(m.distance, plain.distance)
    assert np.isfinite(m.distance[source.referenced]).all()
    # what was measured, and the same as the function on the two maps
    assert m.agreement == coarse_agreement(target, starts[1][1], plain.map, starts[1][2])
    assert m.agreement >= COARSE_AGREEMENT and not m.judged
    assert np.isnan(plain.agreement) and not plain.judged
    assert np.mean(m.map == truth) > 0.95


def test_a_rescue_in_the_run_back_is_still_judged(monkeypatch, mirror_shape):
    """The coarse maps agree, so the run back's winner is not refined: the forward map
    read backwards stands in for its refined map, and step 8's rescue still runs on
    it.  A candidate the rescue puts in the winner's place (here a turned map) makes
    the runs disagree, and the judgement keeps the true forward map."""
    import hkmatch.matching as hm

    source, target, truth = _pair(mirror_shape, seed=13)
    plain = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    turned_back = inverse(source, target, _turned(source, truth, 40.0))
    real, seen, judged = hm.rescue, [], []

    def back_switches(pb, ch, orient, winner_map, refine):
        if pb.src is target:
            seen.append(winner_map.copy())
            return ch.best, turned_back.copy(), 1.5
        return real(pb, ch, orient, winner_map, refine)

    real_judge = hm.judge
    monkeypatch.setattr(hm, "rescue", back_switches)
    monkeypatch.setattr(hm, "judge", lambda *a: judged.append(a) or real_judge(*a))
    refined = _refined_sources(monkeypatch)
    m = hkmatch.match(source, target, k=K_FIGURE)
    assert refined == [source]  # the run back's winner was not refined
    assert len(seen) == 1 and np.array_equal(seen[0], inverse(source, target, plain.map))
    assert len(judged) == 1 and np.array_equal(judged[0][3], turned_back)
    assert m.agreement == agreement(source, plain.map, turned_back) < AGREEMENT
    assert np.array_equal(m.map, plain.map) and m.origin == plain.origin and m.judged


def test_a_coarse_disagreement_refines_the_run_back_before_judging(monkeypatch, mirror_shape):
    """When the coarse look disagrees, the run back is refined and its refined map
    decides: here the two refined maps agree, so the forward map stands unjudged, as
    the full run back's verdict (the oracle of the coarse stop) would have it."""
    import hkmatch.matching as hm

    source, target, truth = _pair(mirror_shape, seed=13)
    monkeypatch.setattr(hm, "COARSE_AGREEMENT", 1.01)  # never agrees coarsely
    judged = []
    monkeypatch.setattr(hm, "judge", lambda *a: judged.append(a) or None)
    refined = _refined_sources(monkeypatch)
    m = hkmatch.match(source, target, k=K_FIGURE)
    assert refined == [source, target] and judged == []
    plain = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    back = hkmatch.match(target, source, k=K_FIGURE, two_way=False)
    assert m.agreement == agreement(source, plain.map, back.map) >= AGREEMENT
    assert np.array_equal(m.map, plain.map) and m.origin == plain.origin


def test_a_part_sent_elsewhere_refines_the_run_back_though_most_comes_back(
    monkeypatch, mirror_shape
):
    """A coarse map back that agrees on most of the target but sends one end of it
    elsewhere is not taken for the forward answer: the run back is refined, and here
    its refined map agrees, so the forward map stands unjudged."""
    import hkmatch.matching as hm

    source, target, truth = _pair(mirror_shape, seed=13)
    looks = []
    real_begin = hm._begin

    def begin(src, *args):
        run = real_begin(src, *args)
        if src is not target:
            return run
        # the run back's start with one end of the target mapped elsewhere (its
        # refinement still starts from the map it found)
        start = _part_elsewhere(source, run.start, 0.06)
        looks.append(coarse_returns(target, start, truth, run.read))
        return hm._Run(start, run.read, run.finish)

    monkeypatch.setattr(hm, "_begin", begin)
    judged = []
    monkeypatch.setattr(hm, "judge", lambda *a: judged.append(a) or None)
    refined = _refined_sources(monkeypatch)
    m = hkmatch.match(source, target, k=K_FIGURE)
    ((agree, part),) = looks
    assert agree >= COARSE_AGREEMENT and part > PART_FRACTION  # the part alone decided
    assert refined == [source, target] and judged == []
    plain = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    assert np.array_equal(m.map, plain.map) and m.origin == plain.origin
    assert m.agreement >= AGREEMENT and not m.judged


def test_refined_maps_that_disagree_on_a_part_are_judged(monkeypatch, mirror_shape):
    """The run back's refined map (here put in place by its rescue) sends one end of
    the source elsewhere: more than AGREEMENT of the source comes back, but the part
    that does not is judged, and the judgement keeps the true forward map."""
    import hkmatch.matching as hm

    source, target, truth = _pair(mirror_shape, seed=13)
    plain = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    part_back = _part_elsewhere(source, inverse(source, target, truth), 0.06)
    real, judged = hm.rescue, []

    def back_switches(pb, ch, orient, winner_map, refine):
        if pb.src is target:
            return ch.best, part_back.copy(), 1.5
        return real(pb, ch, orient, winner_map, refine)

    real_judge = hm.judge
    monkeypatch.setattr(hm, "rescue", back_switches)
    monkeypatch.setattr(hm, "judge", lambda *a: judged.append(a) or real_judge(*a))
    m = hkmatch.match(source, target, k=K_FIGURE)
    agree, part = returns(source, plain.map, part_back)
    assert m.agreement == agree >= AGREEMENT and part > PART_FRACTION
    assert len(judged) == 1 and np.array_equal(judged[0][3], part_back)
    assert np.array_equal(m.map, plain.map) and m.origin == plain.origin
    assert m.judged  # told apart from a pair whose runs agreed at this agreement


def test_symmetry_and_given_landmarks_make_no_run_back(mirror_shape):
    """The self-match of symmetry() and a match from given landmarks have no step 9."""
    source, target, truth = _pair(mirror_shape, seed=17)
    s = hkmatch.symmetry(source, k=K_FIGURE)
    assert "two-way check" not in s.timings and np.isnan(s.agreement)
    lm = np.array([[i, truth[i]] for i in (0, 100, 200, 300)])
    m = hkmatch.match(source, target, landmarks=lm, k=K_FIGURE)
    assert "two-way check" not in m.timings and np.isnan(m.agreement)
    # a rotated, scaled copy is still matched the same either way (the check changes
    # nothing where both runs are right)
    V = source.V @ random_rotation(3).T * 2.0
    moved = Shape(V, source.F)
    a = hkmatch.match(source, moved, k=K_FIGURE)
    assert np.mean(a.map == np.arange(source.n_vertices)) > 0.95


def test_a_failed_match_back_keeps_the_forward_map_with_a_warning(monkeypatch, mirror_shape):
    """The run back fails (the search finds no landmark set from the target's side, an
    eigensolver breaks down): the forward map stands, and a ShapeWarning names the
    error."""
    import hkmatch.matching as hm
    import pytest

    source, target, truth = _pair(mirror_shape, seed=19)
    plain = hkmatch.match(source, target, k=K_FIGURE, two_way=False)
    real = hm._begin

    def failing_back(src, tgt, *args):
        if src is target:
            raise hkmatch.InputError("no candidate landmark sets; give `landmarks` explicitly")
        return real(src, tgt, *args)

    monkeypatch.setattr(hm, "_begin", failing_back)
    with pytest.warns(hkmatch.ShapeWarning, match=r"match back .* failed \(InputError: no cand"):
        m = hkmatch.match(source, target, k=K_FIGURE)
    assert np.array_equal(m.map, plain.map) and m.origin == plain.origin
    assert "two-way check" in m.timings and np.isnan(m.agreement)
    monkeypatch.setattr(hm, "_begin", real)

    # the run back's refinement fails, after a coarse disagreement: the same
    monkeypatch.setattr(hm, "COARSE_AGREEMENT", 1.01)
    final = hm._final_refinement

    def failing_refinement(src, *args):
        if src is target:
            raise FloatingPointError("the refinement diverged")
        return final(src, *args)

    monkeypatch.setattr(hm, "_final_refinement", failing_refinement)
    with pytest.warns(hkmatch.ShapeWarning, match=r"match back .* failed \(FloatingPointError"):
        m = hkmatch.match(source, target, k=K_FIGURE)
    assert np.array_equal(m.map, plain.map) and m.origin == plain.origin
    assert "two-way check" in m.timings and np.isnan(m.agreement)


def test_each_shapes_curvature_is_smoothed_once_for_both_directions(monkeypatch, mirror_shape):
    """The curvature test smooths each shape for the time of its own spectrum, so the
    forward run, the run back and a second pair of the same shapes read the two
    curvatures the first choice computed: one sparse solve per shape."""
    import hkmatch.choice as ch

    source, target, _ = _pair(mirror_shape, seed=13)
    solved = []
    real = ch._spd_solve
    monkeypatch.setattr(
        ch, "_spd_solve", lambda A, *a, **kw: solved.append(A.shape[0]) or real(A, *a, **kw)
    )
    hkmatch.match(source, target, k=K_FIGURE)
    assert sorted(solved) == sorted([source.n_vertices, target.n_vertices])
    hkmatch.match(target, source, k=K_FIGURE, two_way=False)
    assert len(solved) == 2  # shape-only: nothing smoothed again
    kept = [k for k in source._derived if k.startswith("mean_curvature_")]
    assert kept == [f"mean_curvature_{ch.curvature_time(source.spectrum(K_FIGURE))!r}"]
