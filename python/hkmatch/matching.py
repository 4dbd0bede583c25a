"""One-point (and two-point) isometric matching with the heat kernel."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .features import feature_time, features
from .heat import _check_ids, _check_times, default_times, heat_kernel
from .refine import refine_map
from .shape import InputError, Shape, Spectrum, as_shape, outward_normals

__all__ = ["Match", "match", "symmetry"]

CANDIDATE_DTYPE = np.dtype([("p", np.int64), ("q", np.int64), ("energy", np.float64)])
SOLUTION_DTYPE = np.dtype(
    [("landmarks", np.int64, (2, 2)), ("energy", np.float64), ("orientation", np.float64)]
)

#: how far apart (in units of sqrt(target area)) two solutions' images must lie
#: on average to count as clearly different solutions for ``runner_up_ratio``
DIFFERENT_SOLUTION = 0.1
#: a solution counts as orientation preserving when its orientation score is at
#: least this fraction of the best score among the scored solutions
ORIENTATION_BAR = 0.5
#: first-landmark candidates kept per source feature (a pair and its mirror twin)
PER_SOURCE = 3
#: solutions propagated at most to find the runner-up beyond those already mapped
MAX_RUNNER_UP_CHECKS = 16
#: this many distinct lowest-energy solutions are refined and compared
MAX_POOL = 8
#: vertices per shape of the coarse refinement of the compared solutions
POOL_REFINE_VERTICES = 1000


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
        The (source, target) landmark pairs the map was propagated from.
    energy : float
        ``E = Σ_x min_y ‖Φ(x) − Ψ(y)‖∞²`` of the chosen landmarks (without HKS
        columns; on the search sample in automatic mode, on all vertices otherwise).
    candidates : structured array (p int64, q int64, energy float64)
        The ranked single-landmark table of the automatic search (empty when the
        landmarks were given).
    runner_up_ratio : float
        Energy of the best clearly different solution over the chosen one's (>= 1
        unless flip resolution preferred a higher-energy orientation). Close to 1:
        an ambiguous, possibly mirrored, match. NaN when there was no alternative.
    orientation : float
        Orientation consistency of the map in [-1, 1]: +1 preserves the surface
        orientation everywhere, -1 is a mirror image.
    solutions : structured array (landmarks int64 (2, 2), energy float64, orientation float64)
        Every two-landmark combination the automatic search scored, by energy
        (empty when the landmarks were given); orientation is NaN where it was
        not needed (energy beyond the flip pool).
    times : (T,) float64
        The time samples (of the area-normalised shapes).
    timings : dict
        Seconds per stage.
    params : dict
        The options used.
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


def _threads(threads: Any) -> int | None:
    if threads is None:
        return None
    return _int_option(threads, "threads", 1)


def _fps(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Euclidean farthest-point sampling (deterministic)."""
    n = min(n, len(points))
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = start
    d = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, n):
        c = int(np.argmax(d))
        chosen[i] = c
        d = np.minimum(d, np.linalg.norm(points - points[c], axis=1))
    return chosen


class _Problem:
    """Both spectra restricted to referenced vertices, ready for the Rust core."""

    def __init__(self, src: Shape, tgt: Shape, k: int, n_times: int, times: Any) -> None:
        self.src, self.tgt = src, tgt
        self.ss: Spectrum = src.spectrum(k)
        self.ts: Spectrum = tgt.spectrum(k)
        if times is None:
            self.times = default_times(self.ss, n_times)
        else:
            self.times = _check_times(times)
        self._full: dict[tuple[bytes, bool], tuple[np.ndarray, np.ndarray]] = {}
        # compact ids: only vertices some triangle uses take part
        self.s_ids = np.flatnonzero(src.referenced)
        self.t_ids = np.flatnonzero(tgt.referenced)
        self.s_full = len(self.s_ids) == src.n_vertices
        self.t_full = len(self.t_ids) == tgt.n_vertices
        self.s_evecs = (
            self.ss.evecs if self.s_full else np.ascontiguousarray(self.ss.evecs[self.s_ids])
        )
        self.t_evecs = (
            self.ts.evecs if self.t_full else np.ascontiguousarray(self.ts.evecs[self.t_ids])
        )
        self.s_pos = np.full(src.n_vertices, -1, dtype=np.int64)
        self.s_pos[self.s_ids] = np.arange(len(self.s_ids))
        self.t_pos = np.full(tgt.n_vertices, -1, dtype=np.int64)
        self.t_pos[self.t_ids] = np.arange(len(self.t_ids))

    def compact(self, lm: np.ndarray) -> np.ndarray:
        """Landmark pairs (..., 2) in file ids → compact ids."""
        out = lm.copy()
        out[..., 0] = self.s_pos[lm[..., 0]]
        out[..., 1] = self.t_pos[lm[..., 1]]
        return np.ascontiguousarray(out, dtype=np.int64)

    def energies(
        self, cands: np.ndarray, sample: np.ndarray | None, threads: int | None
    ) -> np.ndarray:
        from . import _core

        s = None if sample is None else np.ascontiguousarray(self.s_pos[sample])
        return _core.landmark_energies(
            self.s_evecs,
            self.ss.evals,
            self.t_evecs,
            self.ts.evals,
            self.times,
            self.compact(cands),
            s,
            hks=False,
            threads=threads,
        )

    def propagate_all(
        self, lm: np.ndarray, hks: bool, threads: int | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`propagate` of every referenced source vertex, remembered per landmark set.

        The flip choice maps its candidates fully and the winner's map is the
        result, so it is computed once.
        """
        key = (np.asarray(lm, dtype=np.int64).tobytes(), bool(hks))
        if key not in self._full:
            self._full[key] = self.propagate(lm, hks, None if self.s_full else self.s_ids, threads)
        return self._full[key]

    def propagate(
        self, lm: np.ndarray, hks: bool, query: np.ndarray | None, threads: int | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Map source vertices (file ids; all when None) → target file ids and residuals."""
        from . import _core

        q = None if query is None else np.ascontiguousarray(self.s_pos[query])
        idx, dist = _core.propagate(
            self.s_evecs,
            self.ss.evals,
            self.t_evecs,
            self.ts.evals,
            self.times,
            self.compact(lm),
            hks=hks,
            query=q,
            threads=threads,
        )
        return self.t_ids[idx], dist


class _Orientation:
    """Coarse-scale orientation test of a map.

    The source is cut into ``n_cells`` cells around farthest-point samples; a
    map is evaluated on up to ``per_cell`` vertices of every cell and each cell
    is represented by the mean position and mean normal of its images, which
    averages out the vertex-level noise of a heat-kernel map.  For triples of
    neighbouring cells the sign of ``n · (a - x) × (b - x)`` on the source is
    compared with the same on the target: +1 everywhere for an orientation
    preserving map, -1 for a mirror image.
    """

    def __init__(
        self, src: Shape, tgt: Shape, n_cells: int = 100, per_cell: int = 16, n_neighbors: int = 4
    ) -> None:
        ids = np.flatnonzero(src.referenced)
        Vs = src.V_normalized
        centres = ids[_fps(Vs[ids], n_cells)]
        nc = len(centres)
        _, label = cKDTree(Vs[centres]).query(Vs[ids])
        order = np.random.default_rng(0).permutation(len(ids))
        order = order[np.argsort(label[order], kind="stable")]
        lab = label[order]
        rank = np.arange(len(order)) - np.searchsorted(lab, lab)
        keep = rank < per_cell
        self.query = np.ascontiguousarray(ids[order[keep]])
        self.cell = lab[keep]
        self.counts = np.bincount(self.cell, minlength=nc).astype(np.float64)
        kk = min(n_neighbors + 1, nc)
        _, nb = cKDTree(Vs[centres]).query(Vs[centres], k=kk)
        nb = np.atleast_2d(nb)[:, 1:]
        ii, jj = np.triu_indices(nb.shape[1], 1)
        self.x = np.repeat(np.arange(nc), len(ii))
        self.a = nb[:, ii].ravel()
        self.b = nb[:, jj].ravel()
        self.src_sign = self._signed(Vs, outward_normals(src), self.query)
        self.Vt = tgt.V_normalized
        self.Nt = outward_normals(tgt)

    def _mean(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros((len(self.counts), 3))
        np.add.at(out, self.cell, values)
        return out / np.maximum(self.counts, 1.0)[:, None]

    def _signed(self, V: np.ndarray, N: np.ndarray, pts: np.ndarray) -> np.ndarray:
        P, Nm = self._mean(V[pts]), self._mean(N[pts])
        u, w = P[self.a] - P[self.x], P[self.b] - P[self.x]
        c = np.einsum("ij,ij->i", Nm[self.x], np.cross(u, w))
        scale = np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1)
        return np.divide(c, scale, out=np.zeros_like(c), where=scale > 0)

    def score(self, image: np.ndarray) -> float:
        """Orientation consistency in [-1, 1] of a map given on ``self.query``."""
        t = self._signed(self.Vt, self.Nt, image)
        den = float(np.sum(np.abs(self.src_sign) * np.abs(t)))
        return float(np.sum(self.src_sign * t) / den) if den > 0 else 0.0


def _distortion_probe(pb: _Problem, n: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Farthest-point probe vertices, mid-range times and the source heat kernel there."""
    ids = pb.s_ids[_fps(pb.src.V_normalized[pb.s_ids], n)]
    T = len(pb.times)
    td = pb.times[np.unique(np.round(np.linspace(T / 4, 3 * T / 4, 5)).astype(int).clip(0, T - 1))]
    return ids, td, _scaled_kernel(pb.src, pb.ss, ids, td)


def _scaled_kernel(shape: Shape, spec: Spectrum, ids: np.ndarray, td: np.ndarray) -> np.ndarray:
    """``t k_t(a, b)`` for all probe pairs, (T', p, p)."""
    return heat_kernel(shape, ids, ids, td, spec) * td[:, None, None]


def _choose(
    pb: _Problem,
    combos: np.ndarray,
    e2: np.ndarray,
    rank: np.ndarray,
    orient: _Orientation,
    scores: np.ndarray,
    *,
    hks: bool,
    threads: int | None,
) -> int:
    """Pick a solution among the lowest-energy ones (mirror twins and part swaps).

    The ``MAX_POOL`` distinct solutions of lowest energy are propagated and coarsely
    refined (ZoomOut on ``POOL_REFINE_VERTICES`` samples), which makes their
    orientation test decisive; among the orientation-preserving ones (score > 0)
    the one whose refined map best preserves the heat kernel between probe
    vertices wins (relative distortion, intrinsic and independent of the
    landmarks).  Orientation scores of the pool go to ``scores``.
    """
    lowest = e2[rank[0]]
    if not np.isfinite(lowest):
        return int(rank[0])
    pool: list[int] = []
    seen: set[tuple] = set()
    for r in rank.tolist():
        if not np.isfinite(e2[r]) or len(pool) >= MAX_POOL:
            break
        key = tuple(sorted(map(tuple, combos[r].tolist())))
        if key not in seen:
            seen.add(key)
            pool.append(r)
    if len(pool) == 1:
        return pool[0]
    probe, td, k_src = _distortion_probe(pb)
    need = np.union1d(probe, orient.query)
    scale = float(np.mean(np.abs(k_src)))
    best, best_d = pool[0], np.inf
    for r in pool:
        img, _ = pb.propagate_all(combos[r], hks, threads)
        full = np.full(pb.src.n_vertices, -1, dtype=np.int64)
        full[pb.s_ids] = img
        ref = refine_map(
            pb.src, pb.tgt, full, k=pb.ss.k, max_vertices=POOL_REFINE_VERTICES, points=need
        )
        scores[r] = orient.score(ref[orient.query])
        d = float(np.mean(np.abs(k_src - _scaled_kernel(pb.tgt, pb.ts, ref[probe], td)))) / scale
        if scores[r] > 0 and d < best_d:
            best, best_d = r, d
    return best


def _residuals(
    pb: _Problem, lm: np.ndarray, hks: bool, image: np.ndarray, threads: int | None
) -> np.ndarray:
    """L∞ residual ``‖Φ(x) − Ψ(image[x])‖∞`` of every referenced source vertex."""
    from . import _core

    c = pb.compact(lm)
    phi = _core.heat_kernel_map(
        pb.s_evecs, pb.ss.evals, pb.times, np.ascontiguousarray(c[:, 0]), hks=hks, threads=threads
    )
    psi = _core.heat_kernel_map(
        pb.t_evecs, pb.ts.evals, pb.times, np.ascontiguousarray(c[:, 1]), hks=hks, threads=threads
    )
    return np.max(np.abs(phi - psi[pb.t_pos[image]]), axis=1)


def _farthest_feature(spec: Spectrum, feats: np.ndarray, p: int, t: float) -> int:
    """The feature with the least heat from ``p`` at time ``t`` (intrinsically farthest)."""
    others = feats[feats != p]
    if len(others) == 0:
        return -1
    w = np.exp(-t * spec.evals)
    heat = spec.evecs[others] @ (w * spec.evecs[p])
    return int(others[int(np.argmin(heat))])


# ---------------------------------------------------------------------------------
def match(
    source: Any,
    target: Any,
    *,
    k: int = 100,
    n_times: int = 16,
    times: Any = None,
    landmarks: Any = None,
    hks: bool = True,
    threads: int | None = None,
    seed: int = 0,
    n_sample: int = 1000,
    n_rescore: int = 12,
    n_second: int = 4,
    max_features: int = 30,
    resolve_flips: bool = True,
    exclude_identity: bool = False,
    refine: bool = True,
    refine_vertices: int | None = 5000,
    progress: bool = False,
) -> Match:
    """Dense correspondence from ``source`` to ``target`` with the heat kernel.

    Automatic mode (``landmarks=None``) does exactly this:

    1. Spectra: ``k`` smallest eigenpairs of the cotangent Laplacian of each
       shape scaled to area 1 (cached on the :class:`Shape`).
    2. Times: ``T = n_times`` samples ``geomspace(4 ln10/λ_k, 4 ln10/λ_1)`` of
       the source spectrum, shared by both shapes.
    3. Features: HKS maxima over the 2-ring at a large time, on each shape
       (at most ``max_features``, strongest first).
    4. Landmark search: ``E(p, q) = Σ_x min_y ‖Φ_p(x) − Ψ_q(y)‖∞²`` for every
       feature pair, on a seeded random sample of ``n_sample`` source vertices;
       the best pairs are re-scored on every source vertex: up to 3 target
       features for each source feature in order of its best energy (so a pair
       and its mirror twin stay together), ``n_rescore`` pairs in all.
    5. Second landmark: for each re-scored pair (p1, q1), ``p2`` is the source
       feature farthest from ``p1`` (least heat at the feature time) and ``q2``
       each of the ``n_second`` target features with the lowest ``E(p2, q2)``;
       every combination is scored with the two-landmark energy on the sample.
    6. Flips and part swaps: the heat kernel is intrinsic and cannot tell a
       map from its mirror image, and E ranks part swaps (an arm for the other
       arm) close to the truth.  So the 8 distinct combinations of lowest
       energy are each propagated (with the HKS block when ``hks``), coarsely
       refined (ZoomOut on 1000 samples) and tested for orientation: on 100
       farthest-point cells of the source (16 vertices each, their images
       averaged), the sign of ``n · (a − x) × (b − x)`` for triples of
       neighbouring cells is compared between source and target (outward
       normals), giving a score in [-1, 1].  Among the orientation-preserving
       ones (score > 0), the one whose refined map best preserves the heat
       kernel ``t k_t(a, b)`` between 300 probe vertices at mid-range times
       (intrinsic, and independent of the landmarks) wins; when none
       preserves orientation, or without ``resolve_flips``, the lowest energy
       wins.
    7. Propagation: every source vertex takes its nearest target vertex under
       L∞ in the two-landmark heat-kernel-map space, with the HKS block
       ``t_j k_{t_j}(x, x)`` appended when ``hks``.

    8. Refinement (``refine``, beyond the paper): ZoomOut spectral upsampling
       (:func:`hkmatch.refine.refine_map`) from ``k // 5`` to ``k``
       eigenpairs, iterated on ``refine_vertices`` farthest-point samples of
       each shape and extended to all vertices at the end; it removes the
       vertex-level noise of the heat-kernel map but keeps its left/right
       choice.  ``distance`` and ``orientation`` then describe the refined map.

    With ``landmarks=[(p, q), ...]`` steps 3-6 are skipped and the map is
    propagated from the given pairs.

    Parameters
    ----------
    source, target : Shape, path, trimesh.Trimesh or (V, F)
        The meshes; ids in and out are the files' own, 0-based.
    k : int
        Eigenpairs per shape.
    n_times : int
        Number of time samples ``T``.
    times : (T,) float64, optional
        Explicit time samples (for area-normalised shapes) instead of the default.
    landmarks : (L, 2) int64, optional
        Known (source, target) correspondences; skip the search.
    hks : bool
        Append the HKS block in the propagation.
    threads : int, optional
        Threads of the Rust core (default: all cores). Results do not depend on it.
    seed : int
        Seed of the search sample.
    n_sample, n_rescore, n_second, max_features : int
        Search sizes, see above.
    resolve_flips : bool
        Prefer orientation-preserving solutions (step 6).
    exclude_identity : bool
        Reject candidate pairs (p, p) and solutions close to the identity map
        (used by :func:`symmetry`).
    refine : bool
        Refine the propagated map (step 8).
    refine_vertices : int or None
        Vertices per shape the refinement iterates on (None: all).
    progress : bool
        Draw a stage progress bar on stderr.

    Returns
    -------
    Match
    """
    from ._progress import Progress

    t_start = time.perf_counter()
    auto = landmarks is None
    prog = Progress((8 if auto else 4) + bool(refine), enabled=progress)
    threads = _threads(threads)
    k = _int_option(k, "k", 2)
    n_times = _int_option(n_times, "n_times", 1)
    n_sample = _int_option(n_sample, "n_sample", 1)
    n_rescore = _int_option(n_rescore, "n_rescore", 1)
    n_second = _int_option(n_second, "n_second", 1)
    max_features = _int_option(max_features, "max_features", 1)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"`seed` must be an integer, got {seed!r}")
    with prog.stage("load"):
        src = as_shape(source, "source")
        tgt = target if target is source else as_shape(target, "target")
    lm_user = None
    if not auto:
        lm_user = np.asarray(landmarks)
        if lm_user.ndim == 1 and lm_user.size == 2:
            lm_user = lm_user.reshape(1, 2)
        if lm_user.ndim != 2 or lm_user.shape[1] != 2 or lm_user.shape[0] == 0:
            raise InputError(
                f"`landmarks` must be a non-empty list of (source, target) id pairs, got shape "
                f"{lm_user.shape}"
            )
        _check_ids(lm_user[:, 0], src.n_vertices, "landmarks (source ids)")
        _check_ids(lm_user[:, 1], tgt.n_vertices, "landmarks (target ids)")
        lm_user = lm_user.astype(np.int64)
        for col, sh, side in ((0, src, "source"), (1, tgt, "target")):
            unref = ~sh.referenced[lm_user[:, col]]
            if np.any(unref):
                raise InputError(
                    f"`landmarks` uses {side} vertex {int(lm_user[unref, col][0])}, which no "
                    "triangle references"
                )
    with prog.stage("spectrum"):
        pb = _Problem(src, tgt, k, n_times, times)
    params = dict(
        k=k,
        n_times=len(pb.times),
        hks=bool(hks),
        seed=int(seed),
        n_sample=n_sample,
        n_rescore=n_rescore,
        n_second=n_second,
        max_features=max_features,
        resolve_flips=bool(resolve_flips),
        refine=bool(refine),
        refine_vertices=refine_vertices,
        landmarks_given=not auto,
    )
    cands = np.zeros(0, dtype=CANDIDATE_DTYPE)
    sols = np.zeros(0, dtype=SOLUTION_DTYPE)
    ratio = float("nan")
    with prog.stage("orientation setup"):
        orient = _Orientation(src, tgt)
    if auto:
        chosen, energy, cands, sols, ratio = _search(
            pb,
            prog,
            threads=threads,
            seed=int(seed),
            n_sample=n_sample,
            n_rescore=n_rescore,
            n_second=n_second,
            max_features=max_features,
            resolve_flips=resolve_flips,
            exclude_identity=exclude_identity,
            orient=orient,
            hks=bool(hks),
        )
    else:
        assert lm_user is not None
        chosen = lm_user
        with prog.stage("energy"):
            energy = float(pb.energies(chosen[None], None, threads)[0])
    with prog.stage("propagation"):
        img, dist = pb.propagate_all(chosen, bool(hks), threads)
        full_map = np.full(src.n_vertices, -1, dtype=np.int64)
        full_dist = np.full(src.n_vertices, np.inf)
        full_map[pb.s_ids] = img
        full_dist[pb.s_ids] = dist
    if refine:
        with prog.stage("refinement"):
            full_map = refine_map(src, tgt, full_map, k=k, max_vertices=refine_vertices)
            full_dist[pb.s_ids] = _residuals(pb, chosen, bool(hks), full_map[pb.s_ids], threads)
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
        params=params,
    )


def _search(
    pb: _Problem,
    prog: Any,
    *,
    threads: int | None,
    seed: int,
    n_sample: int,
    n_rescore: int,
    n_second: int,
    max_features: int,
    resolve_flips: bool,
    exclude_identity: bool,
    orient: _Orientation,
    hks: bool,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, float]:
    src, tgt = pb.src, pb.tgt
    with prog.stage("features"):
        P = features(src, k=pb.ss, max_features=max_features)
        Q = features(tgt, k=pb.ts, max_features=max_features)
        if len(P) == 0 or len(Q) == 0:
            raise InputError(
                f"no feature points found on the {'source' if len(P) == 0 else 'target'}; "
                "give `landmarks` explicitly"
            )
    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(pb.s_ids, size=min(n_sample, len(pb.s_ids)), replace=False))
    with prog.stage("landmark search"):
        pp, qq = np.meshgrid(P, Q, indexing="ij")
        pairs = np.stack([pp.ravel(), qq.ravel()], axis=1)
        if exclude_identity:
            pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        if len(pairs) == 0:
            raise InputError("no candidate landmark pairs other than the identity")
        e1 = pb.energies(pairs[:, None, :], sample, threads)
        order = np.lexsort((pairs[:, 1], pairs[:, 0], e1))
        pairs, e1 = pairs[order], e1[order]
        cands = np.zeros(len(pairs), dtype=CANDIDATE_DTYPE)
        cands["p"], cands["q"], cands["energy"] = pairs[:, 0], pairs[:, 1], e1
        # the best few target features of each promising source feature, so that a
        # pair's mirror twin (nearly the same energy) is re-scored beside it
        picked: list[int] = []
        for p in dict.fromkeys(pairs[:, 0].tolist()):
            picked.extend(np.flatnonzero(pairs[:, 0] == p)[:PER_SOURCE].tolist())
            if len(picked) >= n_rescore:
                break
        top = pairs[np.sort(np.asarray(picked[:n_rescore], dtype=np.int64))]
        if len(sample) < len(pb.s_ids):
            full = pb.energies(top[:, None, :], None, threads)
            top = top[np.lexsort((top[:, 1], top[:, 0], full))]
    with prog.stage("second landmark"):
        t_feat = feature_time(pb.ss)
        e1_of = {(int(a), int(b)): float(e) for a, b, e in zip(pairs[:, 0], pairs[:, 1], e1)}
        combos = []
        for p1, q1 in top.tolist():
            p2 = _farthest_feature(pb.ss, P, p1, t_feat)
            if p2 < 0:
                combos.append([[p1, q1], [p1, q1]])
                continue
            q2s = sorted(
                (q for q in Q.tolist() if q != q1), key=lambda q: (e1_of.get((p2, q), np.inf), q)
            )
            for q2 in q2s[:n_second]:
                combos.append([[p1, q1], [p2, q2]])
        combos_a = np.asarray(combos, dtype=np.int64)
        e2 = pb.energies(combos_a, sample, threads)
    with prog.stage("orientation"):
        images: dict[int, np.ndarray] = {}
        scores = np.full(len(combos_a), np.nan)

        def image(r: int) -> np.ndarray:
            if r not in images:
                images[r] = pb.propagate(combos_a[r], hks, orient.query, threads)[0]
            return images[r]

        if exclude_identity:
            same = np.array([np.mean(image(r) == orient.query) for r in range(len(combos_a))])
            if np.any(same < 0.5):
                e2 = np.where(same < 0.5, e2, np.inf)
        rank = np.lexsort((np.arange(len(e2)), e2))
        best = int(rank[0])
        if resolve_flips:
            best = _choose(pb, combos_a, e2, rank, orient, scores, hks=hks, threads=threads)
        if np.isnan(scores[best]):
            scores[best] = orient.score(image(best))
        # runner-up: the lowest-energy solution whose map is clearly different
        Vt = pb.tgt.V_normalized
        ratio = float("nan")
        looked = 0
        for r in rank.tolist():
            if r == best or not np.isfinite(e2[r]):
                continue
            if r not in images and looked >= MAX_RUNNER_UP_CHECKS:
                break
            looked += 1
            sep = float(np.linalg.norm(Vt[image(r)] - Vt[image(best)], axis=1).mean())
            if sep > DIFFERENT_SOLUTION:
                ratio = float(e2[r] / e2[best]) if e2[best] > 0 else float("nan")
                break
        sols = np.zeros(len(rank), dtype=SOLUTION_DTYPE)
        sols["landmarks"] = combos_a[rank]
        sols["energy"] = e2[rank]
        sols["orientation"] = scores[rank]
    return combos_a[best], float(e2[best]), cands, sols, ratio


def symmetry(shape: Any, **options: Any) -> Match:
    """Intrinsic self-symmetry: the shape matched to itself, excluding the identity.

    Candidate pairs (p, p) are excluded and solutions that map most samples to
    themselves are rejected, so for a left-right symmetric shape the result is
    the mirror map.  Orientation is not enforced (a mirror symmetry reverses it).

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
    options.setdefault("resolve_flips", False)
    if options.get("landmarks") is not None:
        raise InputError("`landmarks` cannot be given to symmetry(); use match(shape, shape, ...)")
    return match(sh, sh, exclude_identity=True, **options)
