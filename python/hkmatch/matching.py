"""Isometric matching with the heat kernel: the pipeline, stage by stage.

:func:`match` is an orchestration over a :class:`MatchOptions`; each stage has its
own module:

========================  ==========================================================
spectrum                  :meth:`hkmatch.Shape.spectrum` (cotangent Laplacian, mass)
candidate search          :mod:`hkmatch.search` (features, one-point energies,
                          landmark sets, :mod:`hkmatch.landmarks`)
flip / part-swap choice   :mod:`hkmatch.choice` (orientation-aware functional maps,
                          :mod:`hkmatch.fmap`, orientation test, curvature error)
propagation               :mod:`hkmatch.propagation` (heat-kernel-map nearest
                          neighbours, functional map to vertex map)
refinement                :mod:`hkmatch.refine` (ZoomOut)
two-way check             :mod:`hkmatch.twoway` (the pair matched back; the answer
                          both shapes agree on)
========================  ==========================================================
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, TypeVar

import numpy as np

from ._threads import check as _check_threads
from ._threads import limit as _limit_threads
from .choice import (
    ORIENTATION_BAR,
    Candidate,
    Choice,
    OrientationTest,
    choose,
    coarse_images,
    rescue,
)
from .heat import _check_ids, _check_times
from .propagation import Problem, both_spectra, pointwise, residuals
from .refine import OrientationTerm, read_rows, refine_map
from .search import CANDIDATE_DTYPE, Search, search, solution_dtype
from .shape import InputError, Shape, ShapeWarning, as_shape
from .twoway import (
    AGREEMENT,
    COARSE_AGREEMENT,
    Verdict,
    agrees,
    coarse_returns,
    inverse,
    judge,
    returns,
)

__all__ = ["Match", "MatchOptions", "match", "symmetry"]

_T = TypeVar("_T")

#: landmark sets of lowest energy that are fitted, refined and compared
N_POOL = 4
#: the final refinement adds ``k // FINAL_STEP_DIVISOR`` eigenpairs per iteration (2 for
#: k = 100), half the step of the pool's coarse refinements: zooming in more slowly
#: gave SCAPE every 10th pair 0.0278 -> 0.0248 for 0.65 s more; step 1 gave 0.0245
#: for 2 s more (the original ZoomOut's step)
FINAL_STEP_DIVISOR = 50


@dataclass(frozen=True)
class Match:
    """The result of :func:`match` or :func:`symmetry`.

    Attributes
    ----------
    map : (n_source,) int64
        Target vertex id of every source vertex (-1 for vertices no triangle uses).
    distance : (n_source,) float64
        L∞ residual ``‖Φ(x) − Ψ(map[x])‖∞`` in heat-kernel-map space (inf for -1).
    landmarks : (L, 2) int64
        The (source, target) landmark pairs the map was propagated from.  When
        the landmark-free candidate won (``origin == "descriptors"``): the source
        landmarks of the lowest-energy set and their images under the map.
    energy : float
        ``E = Σ_x min_y ‖Φ(x) − Ψ(y)‖∞²`` of ``landmarks`` (without HKS columns;
        on the search sample in automatic mode, on all vertices otherwise).
    candidates : structured array (p int64, q int64, energy float64)
        The ranked single-landmark table of the automatic search (empty when the
        landmarks were given).
    runner_up_ratio : float
        Mean-curvature error (see :func:`match`, step 6) of the best clearly
        different orientation-preserving solution over the chosen one's, >= 1;
        when the geodesic distortion overruled the curvature (a near-tie or a
        contested call), the ratio of the two candidates' curvature errors,
        however close their maps; with ``resolve_flips=False`` the ratio of
        their energies; when the two runs of the two-way check (step 9)
        disagreed, at most the ratio of their two-way scores.  Close to 1: an
        ambiguous match (a mirror image, a front/back turn or a part swap fits
        almost as well).  NaN when there was
        no alternative (landmarks given, or no clearly different solution).
    orientation : float
        Orientation consistency of the map in [-1, 1]: +1 preserves the surface
        orientation everywhere, -1 is a mirror image.
    solutions : structured array (landmarks int64 (m, 2), energy float64, orientation float64)
        Every candidate landmark set the automatic search scored, by energy
        (empty when the landmarks were given); orientation is NaN where the set
        was not fitted (energy beyond the pool).
    times : (T,) float64
        The time samples (of the area-normalised shapes).
    timings : dict
        Seconds per stage.
    params : dict
        The options used.
    origin : str
        Where the map came from: ``"landmarks"`` (a landmark set of the search),
        ``"descriptors"`` (the landmark-free wave-kernel-signature candidate of the
        choice, step 6), ``"twin"`` (the mirror twin of a pool candidate, step 6: its
        map composed with the target's intrinsic symmetry, made only when the whole
        pool reverses the orientation), ``"reverse"`` (the pair matched from the
        target back, read forward: the two-way check of step 9 preferred it) or
        ``"given"`` (``landmarks`` were passed).
    agreement : float
        The two-way check's agreement (step 9): the fraction that came back within
        ``AGREEMENT_RADIUS`` (0.05) sqrt(area) of where it started.  When the run
        back's winner was not refined (its coarse map agreed and no rescue took its
        place), of that run's refinement samples under its coarse map followed by
        the forward map
        (:func:`hkmatch.twoway.coarse_agreement`, at least ``COARSE_AGREEMENT``,
        0.8); otherwise of the source under the forward map followed by the run
        back's refined one (:func:`hkmatch.twoway.agreement`).  At least
        ``AGREEMENT`` (0.8): most of the shape agreed and, unless a part of it
        came back from another limb (more than ``PART_FRACTION``, 2 %, returning
        farther than ``PART_RADIUS``, 0.2 sqrt(area); then the two maps were
        judged too), the map is the forward run's (on the four benchmark sets:
        0.80-1.00, median 0.96); below: they disagreed, the map is the one the
        judgement preferred, and the pair deserves a look (the judged pairs of
        those sets measured 0.48-0.79; ``origin`` ``"reverse"`` when the run
        back's map won).
        NaN when step 9 did
        not run (``two_way=False``, given landmarks, ``refine=False``, a
        self-match, or a run back that failed).
    judged : bool
        Whether step 9 judged the pair: its two runs disagreed (``agreement``
        below ``AGREEMENT``, or a part coming back from another limb at any
        agreement), so the map is the judgement's pick between two answers (the
        forward run's, or the run back's with ``origin`` ``"reverse"``) and the
        pair deserves a look.  False when the runs agreed or step 9 did not run.
    """

    map: np.ndarray
    distance: np.ndarray
    landmarks: np.ndarray
    energy: float
    candidates: np.ndarray
    runner_up_ratio: float
    orientation: float
    solutions: np.ndarray
    times: np.ndarray
    timings: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    origin: str = "landmarks"
    agreement: float = float("nan")
    judged: bool = False

    def __repr__(self) -> str:
        lm = ", ".join(f"({p}, {q})" for p, q in self.landmarks.tolist())
        return (
            f"Match(n_source={self.map.shape[0]}, landmarks=[{lm}], energy={self.energy:.4g}, "
            f"runner_up_ratio={self.runner_up_ratio:.3f}, orientation={self.orientation:+.2f})"
        )


# ---------------------------------------------------------------------------------
def _int_option(value: Any, name: str, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise InputError(f"`{name}` must be an integer >= {lo}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class MatchOptions:
    """The options of :func:`match`, validated when made.

    Every default is the same for every shape: sizes, and scales derived from the
    spectrum or from the mesh, never tuned per dataset.

    Attributes
    ----------
    k : int
        Eigenpairs per shape.
    n_times : int
        Number of time samples ``T``.
    times : (T,) float64, optional
        Explicit time samples (for area-normalised shapes) instead of the default.
    hks : bool
        Append the HKS block in the propagation.
    threads : int, optional
        Threads of the Rust core and of BLAS/LAPACK together, for the whole call
        (default: all cores).  Results do not depend on it.
    seed : int
        Seed of the search sample.
    n_sample : int
        Source vertices the energies of the search are summed over.
    n_pool : int
        Lowest-energy landmark sets that the flip and part-swap choice compares
        (with, for each landmark of the lowest set, the lowest set that sends it
        elsewhere when none of them does).
    max_features : int
        Feature points per shape (strongest first).
    resolve_flips : bool
        Prefer orientation-preserving solutions (step 6).
    exclude_identity : bool
        Reject candidate pairs (p, p) and solutions close to the identity map
        (used by :func:`symmetry`).
    refine : bool
        Refine the propagated map (step 8).
    refine_vertices : int or None
        Vertices per shape the refinement iterates on (None: all).
    refine_k : int or None
        Eigenpairs the refinement ends at (None: ``k``).  Larger values continue
        ZoomOut past ``k`` with the same step (the spectrum stage then computes
        ``refine_k`` eigenpairs; the search and the choice use the first ``k``).
    two_way : bool
        Match the pair back from the target too and, when the two answers
        disagree, keep the one both shapes agree on better (step 9,
        :mod:`hkmatch.twoway`; automatic mode with ``refine`` only).
    """

    k: int = 100
    n_times: int = 16
    times: Any = None
    hks: bool = True
    threads: int | None = None
    seed: int = 0
    n_sample: int = 1000
    n_pool: int = N_POOL
    max_features: int = 30
    resolve_flips: bool = True
    exclude_identity: bool = False
    refine: bool = True
    refine_vertices: int | None = 5000
    refine_k: int | None = None
    two_way: bool = True

    def __post_init__(self) -> None:
        for name, lo in (
            ("k", 2),
            ("n_times", 1),
            ("n_sample", 1),
            ("n_pool", 1),
            ("max_features", 1),
        ):
            object.__setattr__(self, name, _int_option(getattr(self, name), name, lo))
        object.__setattr__(self, "threads", _check_threads(self.threads))
        if self.refine_vertices is not None:
            object.__setattr__(
                self, "refine_vertices", _int_option(self.refine_vertices, "refine_vertices", 2)
            )
        if self.refine_k is not None:
            object.__setattr__(self, "refine_k", _int_option(self.refine_k, "refine_k", 2))
            if self.refine_k < self.k:
                raise InputError(
                    f"`refine_k` ({self.refine_k}) must not be smaller than `k` ({self.k})"
                )
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise InputError(f"`seed` must be an integer, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        if self.times is not None:
            object.__setattr__(self, "times", _check_times(self.times))

    @property
    def k_refine(self) -> int:
        """The eigenpairs the refinement ends at."""
        return self.k if self.refine_k is None else self.refine_k

    def refine_schedule(self, src: Shape, tgt: Shape) -> tuple[int, int, int]:
        """:func:`hkmatch.refine.refine_map`'s ``(k, k0, step)``.

        From ``k // 5`` in steps of ``k // FINAL_STEP_DIVISOR`` to ``refine_k``, capped
        below the referenced vertices of either shape.
        """
        n_ref = min(int(src.referenced.sum()), int(tgt.referenced.sum()))
        k0 = max(2, self.k // 5)
        top = max(min(self.k_refine, n_ref - 1), k0)
        return top, k0, max(1, self.k // FINAL_STEP_DIVISOR)

    def params(self, n_times: int, landmarks_given: bool) -> dict[str, Any]:
        """What :attr:`Match.params` records."""
        return dict(
            k=self.k,
            n_times=n_times,
            hks=bool(self.hks),
            seed=self.seed,
            n_sample=self.n_sample,
            n_pool=self.n_pool,
            max_features=self.max_features,
            resolve_flips=bool(self.resolve_flips),
            refine=bool(self.refine),
            refine_vertices=self.refine_vertices,
            refine_k=self.k_refine,
            two_way=bool(self.two_way),
            landmarks_given=landmarks_given,
        )


def _options(options: MatchOptions | None, values: dict[str, Any]) -> MatchOptions:
    if options is not None and not isinstance(options, MatchOptions):
        raise InputError(f"`options` must be an hkmatch.MatchOptions, got {type(options).__name__}")
    names = {f.name for f in dataclasses.fields(MatchOptions)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise InputError(
            f"unknown option{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
            f"the options are {', '.join(sorted(names))}"
        )
    return dataclasses.replace(options, **values) if options else MatchOptions(**values)


def _user_landmarks(landmarks: Any, src: Any, tgt: Any) -> np.ndarray:
    lm = np.asarray(landmarks)
    if lm.ndim == 1 and lm.size == 2:
        lm = lm.reshape(1, 2)
    if lm.ndim != 2 or lm.shape[1] != 2 or lm.shape[0] == 0:
        raise InputError(
            f"`landmarks` must be a non-empty list of (source, target) id pairs, got shape "
            f"{lm.shape}"
        )
    _check_ids(lm[:, 0], src.n_vertices, "landmarks (source ids)")
    _check_ids(lm[:, 1], tgt.n_vertices, "landmarks (target ids)")
    lm = lm.astype(np.int64)
    for col, sh, side in ((0, src, "source"), (1, tgt, "target")):
        unref = ~sh.referenced[lm[:, col]]
        if np.any(unref):
            raise InputError(
                f"`landmarks` uses {side} vertex {int(lm[unref, col][0])}, which no "
                "triangle references"
            )
    return lm


# ---------------------------------------------------------------------------------
def match(
    source: Any,
    target: Any,
    *,
    landmarks: Any = None,
    options: MatchOptions | None = None,
    progress: bool = False,
    **option_values: Any,
) -> Match:
    """Dense correspondence from ``source`` to ``target`` with the heat kernel.

    Automatic mode (``landmarks=None``) does exactly this:

    1. Spectrum: ``k`` smallest eigenpairs of the cotangent Laplacian of each
       shape scaled to area 1 (cached on the :class:`Shape`).
    2. Times: ``T = n_times`` samples ``geomspace(4 ln10/λ_k, 4 ln10/λ_1)`` of
       the source spectrum, shared by both shapes.
    3. Features (candidate search, :mod:`hkmatch.search`): HKS maxima over the
       2-ring at a large time, on each shape (at most ``max_features``,
       strongest first).
    4. Landmark search: ``E(p, q) = Σ_x min_y ‖Φ_p(x) − Ψ_q(y)‖∞²`` for every
       feature pair, on a seeded random sample of ``n_sample`` source vertices
       (the ``candidates`` table).
    5. Landmark sets (:mod:`hkmatch.landmarks`): 4 source features spread over
       the shape (farthest-point order in biharmonic distance from the feature
       with the lowest single energy), for each the 4 lowest-energy target
       features that are not close to one another, every injective combination
       ranked by how well it preserves the biharmonic distances between the
       landmarks; the best 64 are scored with the heat-kernel-map energy ``E``
       of all their landmarks on the sample (the ``solutions`` table).
    6. Flip and part-swap choice (:mod:`hkmatch.choice`): the ``n_pool``
       distinct sets of lowest ``E``, and for each landmark of the lowest set the
       lowest-``E`` set that sends it elsewhere (:meth:`hkmatch.search.Search.pool`),
       each give an orientation-aware functional
       map (:func:`hkmatch.fmap.fit`: the heat kernels of the landmarks as
       descriptors, commutativity with the Laplacians and with the orientation
       operators ``g ↦ ⟨n × ∇f, ∇g⟩``); one more, landmark-free, candidate is the
       same fit with the wave kernel signatures of the shapes as descriptors
       (:func:`hkmatch.fmap.wave_kernel_signature`).  Each is converted to a vertex map, coarsely
       refined (ZoomOut on 1000 samples) and scored: the orientation test (100
       farthest-point cells of the source cut along its surface, 16 vertices
       each, their images averaged; the sign of ``n · (a − x) × (b − x)`` for triples of
       neighbouring cells compared between source and target, in [-1, 1]) and
       the relative error of the mean curvature ``½⟨M⁻¹ L x, n⟩`` that the map
       carries over, integrated over the source's area (on up to 8192 vertices
       spread over it), the curvature smoothed by one implicit
       heat step at time ``2 / λ_k`` (the scale of a foot or a face, just below
       what the spectrum resolves).  Among the orientation-preserving ones
       (score > 0 and at least 0.7 of the pool's best, or at least half of it
       with less than half the curvature error of those) the lowest curvature
       error wins.  A candidate below that bar is first refined again with
       its coarsest functional map fitted only on the cells whose orientation it
       preserves (a region it turned over is then mapped from the rest of the
       body), up to 3 rounds, and keeps the new map while it scores better.  Without
       ``resolve_flips`` there is no orientation term and the lowest ``E`` wins.
    7. Propagation (:mod:`hkmatch.propagation`): the winner's vertex map
       (``distance`` is its L∞ residual in the heat-kernel-map space of its
       landmarks, with the HKS block when ``hks``).
    8. Refinement (``refine``, beyond the paper, :mod:`hkmatch.refine`):
       bidirectional ZoomOut spectral upsampling from ``k // 5`` to ``k``
       eigenpairs (``refine_k`` when given), ``k // 50`` more per iteration
       (the map back is recovered from ``Cᵀ`` and ``C`` fitted to
       both directions), iterated on
       ``refine_vertices`` farthest-point samples of each shape and extended to
       all vertices at the end (a repaired candidate's first functional map
       fitted on the cells it was repaired from).  When the refined map keeps
       less than 0.7 of the orientation score of the winner's coarse map, the
       refinement is run again with its first functional map fitted on the
       cells the coarse map keeps oriented, and the better-oriented map is kept.
       A candidate that step 6's orientation bar left out although its repairs
       raised it towards the bar, and one with a lower curvature error than the
       winner's that the geodesic distortion overruled (which cannot see a
       front/back-turned body), is refined the same way; when its
       refined map reaches the bar and carries the curvature better than the
       winner's refined map by more than ``RESCUE_MARGIN`` (12 %), it takes the
       winner's place (:func:`hkmatch.choice.rescue`; ``runner_up_ratio`` is then
       the ratio of the two refined maps' curvature errors).  So does, when the
       landmark-free candidate won, the best landmark candidate above the bar.
       When the winner's own refined map falls below the bar, every other
       candidate is refined and the lowest curvature error among those reaching
       the bar wins, without the margin.
       ``distance`` and ``orientation`` then describe the refined map.

    9. Two-way check (``two_way``, :mod:`hkmatch.twoway`): steps 1-8 again from
       the target back to the source.  When at least 80 % of the samples of
       that run's refinement come back within 0.05 sqrt(area) of where they
       started under its coarse map (the start of step 8) followed by the
       forward map, its winner is the forward answer: the forward map read
       backwards stands for the winner's refined map (it is not refined
       again), and only step 8's rescue runs; when it puts no candidate in
       the winner's place the runs agree.  Otherwise, when fewer than 80 % of
       the source vertices come back under the forward map followed by the
       run back's refined one, the two runs disagree: each
       map is scored, read in both directions (its inverse by nearest image),
       by the sum of its two curvature errors times the sum of its two
       geodesic distortions, and the lower wins unless its orientation score
       is below 0.7 of the other's.  When the backward map wins it is the
       result, read forward (``origin == "reverse"``, its landmarks turned
       round), and ``runner_up_ratio`` is the ratio of the two scores (also
       when the forward map wins and the ratio is lower than step 6's).

    With ``landmarks=[(p, q), ...]`` steps 3-6 are skipped and the map is
    propagated from the given pairs: every source vertex takes its nearest
    target vertex under L∞ in their heat-kernel-map space (the paper's
    propagation), then step 8.

    Parameters
    ----------
    source, target : Shape, path, trimesh.Trimesh or (V, F)
        The meshes; ids in and out are the files' own, 0-based.
    landmarks : (L, 2) int64, optional
        Known (source, target) correspondences; skip the search.
    options : MatchOptions, optional
        The options (default ``MatchOptions()``).
    progress : bool
        Draw a stage progress bar on stderr.
    **option_values
        Fields of :class:`MatchOptions` (``k``, ``n_times``, ``times``, ``hks``,
        ``threads``, ``seed``, ``n_sample``, ``n_pool``, ``max_features``,
        ``resolve_flips``, ``exclude_identity``, ``refine``,
        ``refine_vertices``, ``refine_k``, ``two_way``), overriding those of ``options``.

    Returns
    -------
    Match
    """
    t_start = time.perf_counter()
    opt = _options(options, option_values)
    with _limit_threads(opt.threads):  # BLAS/LAPACK as well as the Rust core
        return _match(source, target, landmarks, opt, progress, t_start)


class _Run(NamedTuple):
    """A match run up to its refinement (steps 1-7, :func:`_begin`).

    ``start`` is the map step 8 starts from (in automatic mode the coarse map the
    choice judged); ``read`` the source vertices whose images in it the refinement
    reads (every referenced source vertex, or the refinement's samples of them when
    it subsamples: only these carry the coarse refinement's own images);
    ``finish()`` runs the rest and returns the :class:`Match` (once);
    ``finish(refined)`` takes ``refined`` for the winner's refined map instead of
    refining it (step 8's rescue and the rest still run); ``finish(distances=False)``
    leaves :attr:`Match.distance` infinite instead of measuring the map's heat-kernel
    residuals (the run back of step 9 reads its map only: 1.4 s at 500k vertices).
    """

    start: np.ndarray
    read: np.ndarray
    finish: Callable[..., Match]


def _match(
    source: Any, target: Any, landmarks: Any, opt: MatchOptions, progress: bool, t_start: float
) -> Match:
    """:func:`match` of shapes or paths."""
    return _begin(source, target, landmarks, opt, progress, t_start).finish()


def _begin(
    source: Any,
    target: Any,
    landmarks: Any,
    opt: MatchOptions,
    progress: bool,
    t_start: float,
    orient: OrientationTest | None = None,
) -> _Run:
    """:func:`_match` up to the refinement: the start map and the rest to run.

    ``orient``, when given, is the pair's :class:`OrientationTest` already built (the
    run back of step 9 shares its own with the judgement).
    """
    from ._progress import Progress

    auto = landmarks is None
    threads = opt.threads
    prog = Progress(
        (8 if auto else 4) + bool(opt.refine) + _two_way(opt, auto, source, target),
        enabled=progress,
    )
    with prog.stage("load"):
        src = as_shape(source, "source")
        tgt = target if target is source else as_shape(target, "target")
    lm_user = None if auto else _user_landmarks(landmarks, src, tgt)
    with prog.stage("spectrum"):
        kr = opt.refine_schedule(src, tgt)[0]
        if opt.refine and kr > opt.k:
            # one eigensolve per shape: the first k pairs serve the search and the choice
            both_spectra(src, tgt, kr)
        pb = Problem(src, tgt, opt.k, opt.n_times, opt.times)
    with prog.stage("orientation setup"):
        orient = OrientationTest(src, tgt) if orient is None else orient
    cands = np.zeros(0, dtype=CANDIDATE_DTYPE)
    sols = np.zeros(0, dtype=solution_dtype(2))
    ratio = float("nan")
    origin = "landmarks" if auto else "given"
    sample = None
    agree = float("nan")
    judged = False
    if lm_user is None:
        found = search(
            pb,
            prog,
            threads=threads,
            seed=opt.seed,
            n_sample=opt.n_sample,
            max_features=opt.max_features,
            exclude_identity=opt.exclude_identity,
        )
        with prog.stage("orientation"):
            ch = choose(
                pb,
                found.sets,
                found.energies,
                found.pool(opt.n_pool),
                orient,
                resolve_flips=opt.resolve_flips,
                exclude_identity=opt.exclude_identity,
                implied=lambda c: _implied_energy(pb, found, c, threads),
                mirror=lambda: _mirror(tgt, opt),
            )
        scores = np.full(len(found.sets), np.nan)
        for c in ch.evaluated:
            if c.from_landmarks:
                scores[c.index] = c.orientation
        cands, sols, ratio = found.candidates, found.solutions(scores), ch.runner_up_ratio
        chosen, energy, origin, sample = _chosen(found, ch.best)
    else:
        chosen = lm_user
        with prog.stage("energy"):
            energy = float(pb.energies(chosen[None], None, threads)[0])
    with prog.stage("propagation"):
        full_dist = np.full(src.n_vertices, np.inf)
        if lm_user is not None:
            img, dist = pb.propagate_all(chosen, bool(opt.hks), threads)
            full_map = np.full(src.n_vertices, -1, dtype=np.int64)
            full_map[pb.s_ids] = img
            full_dist[pb.s_ids] = dist
        else:
            if opt.refine:
                # the refinement starts from the map the choice judged
                full_map = _refinement_start(pb, ch.best, opt)
            else:  # without a refinement `distance` describes this map
                full_map = pointwise(pb, ch.best.fmap)
                if sample is not None:
                    chosen, energy = _implied(pb, chosen, full_map, sample, threads)
                full_dist[pb.s_ids] = residuals(
                    pb, chosen, bool(opt.hks), full_map[pb.s_ids], threads
                )

    def finish(refined: np.ndarray | None = None, distances: bool = True) -> Match:
        nonlocal full_map, chosen, energy, origin, sample, ratio, agree, judged
        if opt.refine:
            with prog.stage("refinement"):
                trusted = ch.best.trusted if lm_user is None else None
                initial = full_map
                term = ch.best.term if lm_user is None else None
                if refined is not None:  # the winner's refined map, known already
                    full_map = refined
                else:
                    full_map = _final_refinement(src, tgt, initial, opt, trusted, term)
                if refined is None and lm_user is None and ch.sign and trusted is None:
                    full_map = _kept_oriented(src, tgt, initial, full_map, ch, orient, opt)
                if lm_user is None:
                    saved = rescue(
                        pb, ch, orient, full_map, lambda c: refined_candidate(pb, c, opt)
                    )
                    if saved is not None:
                        # a candidate the bar left out, right once refined: it wins, and
                        # the ratio is of the two refined maps' curvature errors
                        best, full_map, ratio = saved
                        chosen, energy, origin, sample = _chosen(found, best)
                if sample is not None:
                    chosen, energy = _implied(pb, chosen, full_map, sample, threads)
            if _two_way(opt, auto, src, tgt):
                with prog.stage("two-way check"):
                    agree, back, v = _two_way_check(pb, opt, orient, full_map)
                judged = v is not None
                if back is not None and v is not None and v.backward:
                    # the backward run's refined map read forward (refined forward
                    # again from there, without that run's orientation term, it came
                    # out less accurate: SCAPE mesh007 -> mesh019 0.025 -> 0.030)
                    full_map = inverse(tgt, src, back.map)
                    chosen = back.landmarks[:, ::-1].copy()
                    energy = float(pb.energies(chosen[None], None, threads)[0])
                    origin, ratio = "reverse", v.ratio
                elif v is not None:
                    ratio = v.ratio if np.isnan(ratio) else min(ratio, v.ratio)
            if distances:
                full_dist[pb.s_ids] = residuals(
                    pb, chosen, bool(opt.hks), full_map[pb.s_ids], threads
                )
        orientation = orient.score(full_map[orient.query])
        prog.close()
        timings = dict(prog.timings)
        timings["total"] = time.perf_counter() - t_start
        return Match(
            map=full_map,
            distance=full_dist,
            landmarks=np.asarray(chosen, dtype=np.int64),
            energy=float(energy),
            candidates=cands,
            runner_up_ratio=float(ratio),
            orientation=float(orientation),
            solutions=sols,
            times=pb.times,
            timings=timings,
            params=opt.params(len(pb.times), not auto),
            origin=origin,
            agreement=agree,
            judged=judged,
        )

    return _Run(full_map, _read_rows(pb, opt) if opt.refine else pb.s_ids, finish)


def _two_way(opt: MatchOptions, auto: bool, source: Any, target: Any) -> bool:
    """Whether step 9 runs: automatic, refined, not a self-match (:func:`symmetry`)."""
    return bool(opt.two_way and auto and opt.refine and not opt.exclude_identity) and (
        source is not target
    )


def _two_way_check(
    pb: Problem, opt: MatchOptions, orient: OrientationTest, forward: np.ndarray
) -> tuple[float, Match | None, Verdict | None]:
    """Step 9 on the forward run's refined map ``forward``: (agreement, back, verdict).

    The pair is matched from the target back to the source (steps 1-7,
    :func:`_begin`, with that run's own :class:`OrientationTest`, which the judgement
    reads too).  First its coarse map, the start of its refinement, is compared with
    ``forward`` on that refinement's samples (:func:`hkmatch.twoway.coarse_returns`).
    At ``COARSE_AGREEMENT`` or more, with at most ``PART_FRACTION`` of the samples
    returning from another part, the run back's winner is the forward run's answer,
    so ``forward`` read backwards stands for its refined map: the winner is not
    refined again (the larger part of the run back's cost), but step 8's rescue still
    refines the candidates that may take its place.  When none does, the runs agree
    (``back`` None).  Otherwise (a rescued candidate, or coarse maps that disagree)
    the run back's refined map is compared (:func:`hkmatch.twoway.returns`); below
    ``AGREEMENT``, or with more than ``PART_FRACTION`` of the source returning from
    another part, the two maps are judged (``verdict``).  A run back that fails gives
    (NaN, None, None) with a :class:`ShapeWarning` naming the error: it is a second
    opinion, so a pair the forward run matched keeps its map (the search can find no
    landmark set from one side of a mesh that it finds from the other, e.g. on a
    non-manifold bow tie).
    """
    src, tgt = pb.src, pb.tgt
    what = f"{tgt._label} -> {src._label}: the match back for the two-way check"
    instead = "the forward map is kept unchecked"

    def begin() -> tuple[_Run, OrientationTest]:
        t0 = time.perf_counter()
        back_orient = OrientationTest(tgt, src)
        one_way = dataclasses.replace(opt, two_way=False)
        run = _begin(tgt, src, None, one_way, False, t0, back_orient)
        return run, back_orient

    started = _or_warn(begin, what, instead)
    if started is None:
        return float("nan"), None, None
    run, back_orient = started
    coarse = coarse_returns(tgt, run.start, forward, run.read)
    stand_in = inverse(src, tgt, forward) if agrees(coarse, COARSE_AGREEMENT) else None
    back = _or_warn(lambda: run.finish(stand_in, distances=False), what, instead)
    if back is None:
        return float("nan"), None, None
    if stand_in is not None and np.array_equal(back.map, stand_in):
        return coarse[0], None, None  # no candidate took the stand-in winner's place
    refined = returns(src, forward, back.map)
    if agrees(refined, AGREEMENT):
        return refined[0], back, None
    return refined[0], back, judge(src, tgt, forward, back.map, orient, (pb.ss, pb.ts), back_orient)


def _or_warn(run: Callable[[], _T], what: str, instead: str) -> _T | None:
    """``run()``, or None with a :class:`ShapeWarning` naming the error.

    For the second opinions of a match (the mirror twins, the two-way check): any
    failure of theirs only leaves them out, it must not fail a pair that has a map.
    """
    try:
        return run()
    except Exception as exc:  # any failure only leaves the second opinion out
        warnings.warn(
            f"{what} failed ({type(exc).__name__}: {exc}); {instead}", ShapeWarning, stacklevel=3
        )
        return None


def _chosen(found: Search, best: Candidate) -> tuple[np.ndarray, float, str, np.ndarray | None]:
    """Landmarks, energy, origin and search sample of the candidate ``best`` of a search.

    The landmark-free candidate has its landmarks implied once the map is known (from
    the search ``sample``; the lowest-energy set stands in until then).
    """
    if best.from_landmarks:
        return found.sets[best.index], float(found.energies[best.index]), "landmarks", None
    origin = "twin" if best.twin else "descriptors"
    return found.sets[found.rank[0]].copy(), float("nan"), origin, found.sample


def _mirror(shape: Shape, opt: MatchOptions) -> np.ndarray | None:
    """The intrinsic symmetry of ``shape`` (:func:`symmetry`'s map), once per shape and options.

    For the choice's mirror twins (:func:`hkmatch.choice.evaluate_pool`); None when the
    self-map found does not reverse the orientation (no mirror symmetry to compose with),
    or when the self-match fails: the twins are a second chance, so the pair goes on
    without them (with a :class:`ShapeWarning` naming the error).
    """
    # symmetry() has no step 9, so neither threads nor two_way changes its map
    key = f"mirror:{dataclasses.replace(opt, threads=None, two_way=False)!r}"
    if key not in shape._derived:
        m = _or_warn(
            lambda: symmetry(shape, options=opt),
            f"{shape.name}: the intrinsic symmetry for the choice's mirror twins",
            "the pair is chosen without them",
        )
        shape._derived[key] = m.map if m is not None and m.orientation < 0 else None
    return shape._derived[key]  # type: ignore[no-any-return]


def _refinement_start(pb: Problem, c: Candidate, opt: MatchOptions) -> np.ndarray:
    """Pool candidate ``c``'s coarse map as the choice judged it, the start of step 8.

    With images on the vertices the refinement reads (:func:`_read_rows`; a
    subsampling refinement reads its samples only; :func:`hkmatch.choice.coarse_images`).
    """
    return coarse_images(pb, c, _read_rows(pb, opt))


def _read_rows(pb: Problem, opt: MatchOptions) -> np.ndarray:
    """The source vertices whose start image step 8 reads: its samples, or all referenced."""
    rows = read_rows(pb.src, pb.s_ids, len(pb.t_ids), opt.refine_vertices)
    return pb.s_ids if rows is None else rows


def refined_candidate(pb: Problem, c: Candidate, opt: MatchOptions) -> np.ndarray:
    """Pool candidate ``c`` refined as step 8 refines the winner.

    From its coarse map as the choice judged it (:func:`_refinement_start`), with its
    trusted cells and orientation term.
    """
    start = _refinement_start(pb, c, opt)
    return _final_refinement(pb.src, pb.tgt, start, opt, c.trusted, c.term)


def _final_refinement(
    src: Shape,
    tgt: Shape,
    initial: np.ndarray,
    opt: MatchOptions,
    trusted: Any,
    term: OrientationTerm | None = None,
) -> np.ndarray:
    """ZoomOut of step 8 on the options' schedule (:meth:`MatchOptions.refine_schedule`).

    With the winner's orientation term (``term``: its coarse map was refined with it),
    orientation-aware on the lower half of the spectrum, as that coarse map was
    (:class:`hkmatch.refine.OrientationTerm`).
    """
    kr, k0, step = opt.refine_schedule(src, tgt)
    return refine_map(
        src,
        tgt,
        initial,
        k=kr,
        k0=k0,
        step=step,
        max_vertices=opt.refine_vertices,
        trusted=trusted,
        orientation=term,
    )


def _kept_oriented(
    src: Shape,
    tgt: Shape,
    initial: np.ndarray,
    refined: np.ndarray,
    ch: Choice,
    orient: OrientationTest,
    opt: MatchOptions,
) -> np.ndarray:
    """The final refinement, or a second one when it lost the chosen candidate's orientation.

    When the refined map's orientation score falls below ``ORIENTATION_BAR`` of the
    chosen candidate's coarse map, ZoomOut on the finer samples has turned a region
    over that the coarse map had right; it is run again with its first functional
    map fitted on the cells the coarse map keeps oriented, and the map that scores
    better is kept (measured: tosca_r cat4 -> cat6, 0.73 coarse, 0.21 refined, error
    0.128 -> 0.096; at 02bc74e no other map of the four sets triggered it).
    """
    sign, best = ch.sign, ch.best
    got = sign * orient.score(refined[orient.query])
    if got >= ORIENTATION_BAR * sign * best.orientation:
        return refined
    again = _final_refinement(
        src, tgt, initial, opt, orient.oriented(best.refined, sign), best.term
    )
    return again if sign * orient.score(again[orient.query]) > got else refined


def _implied_energy(pb: Problem, found: Search, c: Candidate, threads: int | None) -> float:
    """The landmark energy of pool candidate ``c``'s coarse map (the descriptor candidate's).

    Of the search's source landmarks (the lowest-energy set's; every set has the same
    ones) and their images under the map the choice judged, on the search sample:
    comparable with the energies of the sets.
    """
    lm = found.sets[found.rank[0]]
    coarse = coarse_images(pb, c, lm[:, 0])
    return _implied(pb, lm, coarse, found.sample, threads)[1]


def _implied(
    pb: Problem, lm: np.ndarray, full_map: np.ndarray, sample: np.ndarray, threads: int | None
) -> tuple[np.ndarray, float]:
    """Landmarks of a map that came without: ``lm``'s source points and their images.

    Their energy is on the search ``sample``, like the energies of the solutions.
    """
    out = np.stack([lm[:, 0], full_map[lm[:, 0]]], axis=1).astype(np.int64)
    return out, float(pb.energies(out[None], sample, threads)[0])


def symmetry(shape: Any, **options: Any) -> Match:
    """Intrinsic self-symmetry: the shape matched to itself, excluding the identity.

    Candidate pairs (p, p) and landmark sets made only of them are excluded, and
    solutions that map most samples to themselves are rejected.  The functional
    maps are fitted with the orientation term reversed and orientation-reversing
    solutions are preferred, so for a left-right symmetric shape the result is
    the mirror map (``resolve_flips=False``: no orientation term, lowest energy).

    Parameters
    ----------
    shape : Shape, path, trimesh.Trimesh or (V, F)
    **options
        Passed to :func:`match` (``k``, ``n_times``, ``hks``, ``threads``, ...).

    Returns
    -------
    Match
    """
    sh = as_shape(shape, "shape")
    if options.get("landmarks") is not None:
        raise InputError("`landmarks` cannot be given to symmetry(); use match(shape, shape, ...)")
    return match(sh, sh, exclude_identity=True, **options)
