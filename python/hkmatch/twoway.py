"""Two-way check: the pair matched back, and the answer both shapes agree on.

Step 9 of :func:`hkmatch.match`.  The search and the choice are not symmetric in the
two shapes (the energy sums over the source, the landmark sets spread over the
source's features, the tests read the source's points), so on a pair whose choice
is close the pipeline run from the target back to the source can find the right
map where the forward run kept a part swap or a front/back-turned body, and the
other way round.  The run back is a complete pipeline, looked at twice.  First
its coarse map, the start of its refinement, on that refinement's samples
(:func:`coarse_agreement`, from the target's side): when the forward map sends
most of them back where they started and none of its parts elsewhere, the run
back's winner is the forward answer, so the forward map read backwards stands
for its refined map and the winner is not refined again (about half the run
back's cost); step 8's rescue still refines the candidates that might take its
place, and when none does, the forward map stands.  Otherwise the run back's
refined map, read forward, is compared with the forward map on the whole source
(:func:`agreement`); when most of it comes back and no part of it lands
elsewhere the forward map stands too.  A part is elsewhere when more than
:data:`PART_FRACTION` of the points return farther than :data:`PART_RADIUS`
(:func:`returns`, :func:`coarse_returns`): a hand, a foot or a leg that one of
the two maps puts on another limb, however much of the rest agrees; the scatter
of a coarse map stays within that radius.  When the two disagree, each
answer is judged in both directions, by the measures that see what the other
misses: the curvature error (:class:`hkmatch.choice.CurvatureTest`: a region
turned front to back carries other curvature) and the geodesic distortion
(:func:`hkmatch.choice.geodesic_distortion`: a swapped arm stretches the
distances to the rest of the body), each summed over the map and its inverse,
and their product (both are relative measures, so the product weighs a relative
gain in one against a relative loss in the other).  A map whose orientation score
falls short of :data:`hkmatch.choice.ORIENTATION_BAR` of the other's in either
direction is not preferred (a mirror image keeps both curvature and distances).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import _threads
from .choice import (
    ORIENTATION_BAR,
    CurvatureTest,
    OrientationTest,
    _distortion_points,
    _distortions,
)
from .shape import Shape, Spectrum

__all__ = [
    "AGREEMENT",
    "AGREEMENT_RADIUS",
    "COARSE_AGREEMENT",
    "PART_FRACTION",
    "PART_RADIUS",
    "Verdict",
    "agrees",
    "agreement",
    "coarse_agreement",
    "coarse_returns",
    "inverse",
    "judge",
    "returns",
]

#: a source vertex comes back when the backward map of its forward image lies within
#: this many sqrt(area) of it (a hand's width on a body: the refined maps' own error
#: is below a tenth of it, a swapped or turned part lies much farther)
AGREEMENT_RADIUS = 0.05
#: the two runs agree when at least this fraction of the source comes back (measured
#: on the four sets: the 255 agreeing pairs 0.82-1.00, the 12 judged ones 0.48-0.79;
#: SCAPE with holes, a forward map with a part swapped or turned 0.35-0.36)
AGREEMENT = 0.8
#: ... and at most this fraction of it returns farther than ``PART_RADIUS``: a map
#: back that sends a part of the body elsewhere (a hand is about 2 % of a body's
#: area) disagrees however much of the rest comes back (both looks of step 9: the
#: coarse one and the refined one).  Measured on the four sets' saved refined maps:
#: the agreeing pairs' fraction beyond 0.2 has median 0, 90th percentile 0.002 and
#: 95th 0.015; at 0.02 the bench judges 4 more tosca_r pairs and 1 TOSCA pair
#: (three legs and a tail put right, TOSCA cat1 -> cat10 0.048 -> 0.035; one judged
#: wrongly, tosca_r horse14 -> horse7 0.022 -> 0.086), SCAPE and faust_r unchanged;
#: remeshed SCAPE mesh067 -> mesh001 (agreement 0.87, 8.8 % of the coarse samples
#: returning farther than 0.2) 0.081 -> 0.026
PART_FRACTION = 0.02
#: a return this many sqrt(area) away lands on another part (four times
#: ``AGREEMENT_RADIUS``: about a forearm's length on a body, beyond the scatter of
#: a coarse map's images)
PART_RADIUS = 0.2
#: the run back's winner is not refined when at least this fraction of its
#: refinement's samples comes back under its coarse map and the forward map
#: (:func:`coarse_agreement`, the same radius).  Measured on the four sets (267
#: pairs): the 10 pairs whose refined maps disagree 0.45-0.68; the agreeing ones' 5th
#: percentiles 0.77-0.94, medians 0.96-0.97 (the coarse maps are less accurate), so 243
#: pairs skip it and 14 agreeing ones are refined to be sure.  SCAPE with holes has the
#: one case the rescue is kept for: mesh033 -> mesh064 (radius 0.03) 0.86 here, its run
#: back's rescue switching to another candidate (refined agreement 0.36)
COARSE_AGREEMENT = 0.8


def agreement(source: Shape, forward: np.ndarray, backward: np.ndarray) -> float:
    """Fraction of the referenced source vertices that ``backward ∘ forward`` returns.

    ``forward`` maps source to target vertex ids, ``backward`` target to source (-1:
    unmapped, which never returns); returned means within :data:`AGREEMENT_RADIUS`
    sqrt(area) in space, on the area-normalised source.
    """
    return returns(source, forward, backward)[0]


def returns(source: Shape, forward: np.ndarray, backward: np.ndarray) -> tuple[float, float]:
    """(:func:`agreement`, the fraction of the source sent to another part).

    The part: the referenced source vertices that ``backward ∘ forward`` sends
    farther than :data:`PART_RADIUS`.  Unmapped vertices count in neither.
    """
    return _returns(source, np.flatnonzero(source.referenced), forward, backward)


def agrees(returned: tuple[float, float], bar: float) -> bool:
    """Whether two maps agree, by their fractions ``returned``.

    ``returned`` is what :func:`returns` or :func:`coarse_returns` gives: at least
    ``bar`` of the points come back and at most :data:`PART_FRACTION` return from
    another part.
    """
    return returned[0] >= bar and returned[1] <= PART_FRACTION


def coarse_agreement(
    target: Shape, backward: np.ndarray, forward: np.ndarray, points: np.ndarray | None = None
) -> float:
    """Fraction of the target's ``points`` that ``forward ∘ backward`` returns.

    The first, cheaper look of the two-way check, from the target's side:
    ``backward`` is the run back's coarse map (target → source), the start of its
    refinement, and ``points`` the target vertices whose images that refinement
    reads (its samples; default, and of those given: every vertex ``backward``
    maps, -1 unmapped);
    ``forward`` is the forward run's refined map (source → target, -1 unmapped,
    which never returns).  Returned means within :data:`AGREEMENT_RADIUS`
    sqrt(area) in space, on the area-normalised target.  0 without a point.
    """
    return coarse_returns(target, backward, forward, points)[0]


def coarse_returns(
    target: Shape, backward: np.ndarray, forward: np.ndarray, points: np.ndarray | None = None
) -> tuple[float, float]:
    """(:func:`coarse_agreement`, the fraction of the points sent to another part).

    The part: the points that ``forward ∘ backward`` sends farther than
    :data:`PART_RADIUS` (unmapped: neither).
    """
    y = np.flatnonzero(backward >= 0) if points is None else np.asarray(points, dtype=np.int64)
    return _returns(target, y[backward[y] >= 0], backward, forward)


def _returns(
    shape: Shape, x: np.ndarray, there: np.ndarray, back: np.ndarray
) -> tuple[float, float]:
    """Fractions of ``shape``'s vertices ``x`` that ``back ∘ there`` returns and moves far.

    Returned: both maps defined (-1 never returns) and the end within
    :data:`AGREEMENT_RADIUS` of the start on the area-normalised ``shape``; another
    part: both defined and the end farther than :data:`PART_RADIUS`.
    """
    if x.size == 0:
        return 0.0, 0.0
    y = there[x]
    end = np.where(y >= 0, back[np.maximum(y, 0)], -1)
    ok = end >= 0
    V = shape.V_normalized
    d = np.full(x.size, np.nan)
    d[ok] = np.linalg.norm(V[x[ok]] - V[end[ok]], axis=1)
    # NaN (unmapped) compares False: in neither
    return float(np.mean(d <= AGREEMENT_RADIUS)), float(np.mean(d > PART_RADIUS))


def inverse(source: Shape, target: Shape, image: np.ndarray) -> np.ndarray:
    """A target → source vertex map from the source → target map ``image``.

    Every referenced target vertex takes a source vertex whose image is nearest to it
    in space (the lowest id among images at the same vertex); unreferenced target
    vertices get -1.
    """
    out = np.full(target.n_vertices, -1, dtype=np.int64)
    x = np.flatnonzero(image >= 0)
    if x.size == 0:
        return out
    y = np.flatnonzero(target.referenced)
    V = target.V_normalized
    _, j = cKDTree(V[image[x]]).query(V[y], workers=_threads.current() or -1)
    out[y] = x[j]
    return out


@dataclass(frozen=True)
class Verdict:
    """The two-way judgement of a disagreeing pair.

    ``backward`` is True when the backward run's map wins; ``ratio`` is the losing
    map's score over the winner's (>= 1); ``scores`` are the forward and backward
    maps' products of curvature and distortion sums, ``orientations`` their worse
    orientation score of the two directions.
    """

    backward: bool
    ratio: float
    scores: tuple[float, float]
    orientations: tuple[float, float]


def judge(
    source: Shape,
    target: Shape,
    forward: np.ndarray,
    backward: np.ndarray,
    orient: OrientationTest,
    spectra: tuple[Spectrum, Spectrum],
    back_orient: OrientationTest | None = None,
) -> Verdict:
    """Which of two disagreeing maps of a pair both shapes agree on better.

    ``forward`` (source → target) and ``backward`` (target → source) are the two
    runs' maps; ``orient`` is the forward orientation test, ``back_orient`` the
    backward one (built when not given) and ``spectra`` the two shapes' spectra (for
    their curvature times).  Each map is read in both directions
    (its inverse by :func:`inverse`) and scored by the product of its curvature
    errors' sum and its geodesic distortions' sum; the lower wins, unless its
    orientation (the lower of its two directions') is below :data:`ORIENTATION_BAR`
    of the other's.
    """
    if back_orient is None:
        back_orient = OrientationTest(target, source)
    f_inv = inverse(source, target, forward)  # target -> source
    b_inv = inverse(target, source, backward)  # source -> target
    c_st = CurvatureTest(source, target, spectra)
    c_ts = CurvatureTest(target, source, (spectra[1], spectra[0]))
    d_st = _distortions(source, target, [forward, b_inv], _distortion_points(orient))
    d_ts = _distortions(target, source, [f_inv, backward], _distortion_points(back_orient))
    curv = (c_st.score(forward) + c_ts.score(f_inv), c_st.score(b_inv) + c_ts.score(backward))
    dist = (d_st[0] + d_ts[0], d_st[1] + d_ts[1])
    scores = (curv[0] * dist[0], curv[1] * dist[1])
    o_f = min(orient.score(forward[orient.query]), back_orient.score(f_inv[back_orient.query]))
    o_b = min(orient.score(b_inv[orient.query]), back_orient.score(backward[back_orient.query]))
    won = scores[1] < scores[0]
    if won and o_b < ORIENTATION_BAR * o_f:
        won = False
    elif not won and o_f < ORIENTATION_BAR * o_b:
        won = True
    lo, hi = sorted(scores)
    return Verdict(
        backward=bool(won),
        ratio=float(hi / lo) if lo > 0 else float("inf"),
        scores=(float(scores[0]), float(scores[1])),
        orientations=(float(o_f), float(o_b)),
    )
