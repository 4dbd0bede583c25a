"""Isometric matching with the heat kernel: landmark search, flip choice, propagation."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from . import fmap
from ._threads import bounded as _bounded_threads
from .features import features
from .heat import _check_ids, _check_times, default_times
from .landmarks import biharmonic_distances, landmark_sets
from .refine import refine_map
from .shape import InputError, Shape, Spectrum, as_shape, outward_normals

__all__ = ["Match", "match", "symmetry"]

CANDIDATE_DTYPE = np.dtype([("p", np.int64), ("q", np.int64), ("energy", np.float64)])


def _solution_dtype(m: int) -> np.dtype:
    """Row type of :attr:`Match.solutions` for landmark sets of ``m`` pairs."""
    return np.dtype(
        [("landmarks", np.int64, (m, 2)), ("energy", np.float64), ("orientation", np.float64)]
    )


#: how far apart (in units of sqrt(target area)) two solutions' images must lie
#: on average to count as clearly different solutions for ``runner_up_ratio``
DIFFERENT_SOLUTION = 0.1
#: landmark sets of lowest energy that are fitted, refined and compared
N_POOL = 4
#: vertices per shape of the coarse refinement of the compared solutions
POOL_REFINE_VERTICES = 1000
#: a solution counts as orientation preserving when its orientation score is at
#: least this fraction of the best score in the pool
ORIENTATION_BAR = 0.5
#: relative curvature error below which two solutions count as equally good
QUALITY_RESOLUTION = 0.05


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
        Mean-curvature error (see :func:`match`, step 6) of the best clearly
        different orientation-preserving solution over the chosen one's, >= 1;
        with ``resolve_flips=False`` the ratio of their energies.  Close to 1:
        an ambiguous match (a mirror image or a front/back turn fits almost as
        well).  NaN when there was no
        alternative (landmarks given).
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


def _pointwise(pb: _Problem, C: np.ndarray) -> np.ndarray:
    """Vertex map (file ids, -1 where unreferenced) of the functional map ``C``."""
    from .refine import _nearest

    kf = C.shape[0]
    full = np.full(pb.src.n_vertices, -1, dtype=np.int64)
    full[pb.s_ids] = pb.t_ids[_nearest(pb.ss.evecs[pb.s_ids, :kf] @ C, pb.ts.evecs[pb.t_ids, :kf])]
    return full


class _Candidate:
    """One landmark set of the pool: its fitted map, coarse refinement and scores."""

    def __init__(self, index: int, initial: np.ndarray, refined: np.ndarray) -> None:
        self.index = index
        self.initial = initial
        self.refined = refined
        self.orientation = 0.0
        self.curvature_error = 0.0


def _mean_curvature(shape: Shape) -> np.ndarray:
    """Signed mean curvature per vertex of the area-normalised shape, (n,) float64.

    ``H = ½ ⟨M⁻¹ L x, n⟩`` with outward normals, averaged twice over the 1-ring: a
    local descriptor at the scale of a few edges (a nose, toes, a thumb), finer
    than the truncated spectrum resolves, and unchanged by bending elsewhere.
    """
    if "mean_curvature" not in shape._derived:
        L, M = shape.laplacian()
        m = M.diagonal()
        lx = L @ shape.V_normalized
        inv = np.divide(1.0, m, out=np.zeros_like(m), where=m > 0)
        H = 0.5 * np.einsum("ij,ij->i", lx * inv[:, None], outward_normals(shape))
        A = shape.adjacency().tocsr().astype(np.float64)
        A = A + sp.identity(A.shape[0], format="csr")
        deg = np.asarray(A.sum(axis=1)).ravel()
        rep = shape.representative  # welded copies have no Laplacian row of their own
        H = H[rep]
        for _ in range(2):
            H = ((A @ H) / np.maximum(deg, 1.0))[rep]
        shape._derived["mean_curvature"] = H
    return shape._derived["mean_curvature"]  # type: ignore[no-any-return]


def _evaluate_pool(
    pb: _Problem,
    sets: np.ndarray,
    pool: list[int],
    orient: _Orientation,
    *,
    orientation: int,
) -> list[_Candidate]:
    """Fit, coarsely refine and score every landmark set of ``pool``.

    Each set's orientation-aware functional map (:func:`hkmatch.fmap.fit`) gives a
    vertex map, refined by ZoomOut on ``POOL_REFINE_VERTICES`` samples; it is scored
    by its orientation and by the relative error of the mean curvature it carries
    over (:func:`_mean_curvature`) at the orientation test's vertices.  The heat
    kernel at the resolved scales cannot tell a body from its front/back-turned
    mirror image (orientation preserving, hands and feet swapped); the shape of a
    face, of toes and of thumbs can.
    """
    need = np.union1d(orient.query, sets[pool].reshape(-1, 2)[:, 0])
    c_src = _mean_curvature(pb.src)[need]
    c_tgt = _mean_curvature(pb.tgt)
    c_scale = float(np.mean(np.abs(c_src))) or 1.0
    t_desc = fmap.descriptor_times(pb.times)
    out = []
    for r in pool:
        C = fmap.fit(pb.src, pb.tgt, pb.ss, pb.ts, sets[r], t_desc, orientation=orientation)
        initial = _pointwise(pb, C)
        ref = refine_map(
            pb.src, pb.tgt, initial, k=pb.ss.k, max_vertices=POOL_REFINE_VERTICES, points=need
        )
        c = _Candidate(r, initial, ref)
        c.orientation = orient.score(ref[orient.query])
        c.curvature_error = float(np.mean(np.abs(c_src - c_tgt[ref[need]]))) / c_scale
        out.append(c)
    return out


def _quality(cands: list[_Candidate]) -> np.ndarray:
    """Score of each candidate, lower is better: its curvature error over the best.

    Errors below ``QUALITY_RESOLUTION`` count as equal to it, so that two (nearly)
    exact solutions, e.g. of a symmetric shape, score alike.
    """
    cu = np.maximum([c.curvature_error for c in cands], QUALITY_RESOLUTION)
    return cu / cu.min()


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


# ---------------------------------------------------------------------------------
@_bounded_threads  # threads= bounds BLAS/LAPACK as well as the Rust core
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
    n_pool: int = N_POOL,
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
       feature pair, on a seeded random sample of ``n_sample`` source vertices
       (the ``candidates`` table).
    5. Landmark sets (:mod:`hkmatch.landmarks`): 4 source features spread over
       the shape (farthest-point order in biharmonic distance from the feature
       with the lowest single energy), for each the 4 lowest-energy target
       features that are not close to one another, every injective combination
       ranked by how well it preserves the biharmonic distances between the
       landmarks; the best 64 are scored with the heat-kernel-map energy ``E``
       of all their landmarks on the sample (the ``solutions`` table).
    6. Flips and part swaps: the ``n_pool`` distinct sets of lowest ``E`` each
       give an orientation-aware functional map (:func:`hkmatch.fmap.fit`: the
       heat kernels of the landmarks as descriptors, commutativity with the
       Laplacians and with the orientation operators ``g ↦ ⟨n × ∇f, ∇g⟩``),
       converted to a vertex map, coarsely refined (ZoomOut on 1000 samples)
       and scored: the orientation test (100 farthest-point cells of the
       source, 16 vertices each, their images averaged; the sign of
       ``n · (a − x) × (b − x)`` for triples of neighbouring cells compared
       between source and target, in [-1, 1]) and the relative error of the
       mean curvature ``½⟨M⁻¹ L x, n⟩`` (averaged over two rings) that the
       map carries over at those vertices.  Among the orientation-preserving
       ones (score > 0 and at least half the pool's best) the lowest curvature
       error wins.  Without
       ``resolve_flips`` there is no orientation term and the lowest ``E``
       wins.
    7. Propagation: the winner's vertex map (``distance`` is its L∞ residual in
       the heat-kernel-map space of its landmarks, with the HKS block when
       ``hks``).
    8. Refinement (``refine``, beyond the paper): ZoomOut spectral upsampling
       (:func:`hkmatch.refine.refine_map`) from ``k // 5`` to ``k``
       eigenpairs, iterated on ``refine_vertices`` farthest-point samples of
       each shape and extended to all vertices at the end.  ``distance`` and
       ``orientation`` then describe the refined map.

    With ``landmarks=[(p, q), ...]`` steps 3-6 are skipped and the map is
    propagated from the given pairs: every source vertex takes its nearest
    target vertex under L∞ in their heat-kernel-map space (the paper's
    propagation), then step 8.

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
        Threads of the Rust core and of BLAS/LAPACK together (default: all cores).
        Results do not depend on it.
    seed : int
        Seed of the search sample.
    n_sample, n_pool, max_features : int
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
    n_pool = _int_option(n_pool, "n_pool", 1)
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
        n_pool=n_pool,
        max_features=max_features,
        resolve_flips=bool(resolve_flips),
        refine=bool(refine),
        refine_vertices=refine_vertices,
        landmarks_given=not auto,
    )
    cands = np.zeros(0, dtype=CANDIDATE_DTYPE)
    sols = np.zeros(0, dtype=_solution_dtype(2))
    ratio = float("nan")
    initial = None
    with prog.stage("orientation setup"):
        orient = _Orientation(src, tgt)
    if auto:
        chosen, energy, cands, sols, ratio, initial = _search(
            pb,
            prog,
            threads=threads,
            seed=int(seed),
            n_sample=n_sample,
            n_pool=n_pool,
            max_features=max_features,
            resolve_flips=resolve_flips,
            exclude_identity=exclude_identity,
            orient=orient,
        )
    else:
        assert lm_user is not None
        chosen = lm_user
        with prog.stage("energy"):
            energy = float(pb.energies(chosen[None], None, threads)[0])
    with prog.stage("propagation"):
        full_dist = np.full(src.n_vertices, np.inf)
        if initial is None:
            img, dist = pb.propagate_all(chosen, bool(hks), threads)
            full_map = np.full(src.n_vertices, -1, dtype=np.int64)
            full_map[pb.s_ids] = img
            full_dist[pb.s_ids] = dist
        else:
            full_map = initial
            full_dist[pb.s_ids] = _residuals(pb, chosen, bool(hks), initial[pb.s_ids], threads)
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
    n_pool: int,
    max_features: int,
    resolve_flips: bool,
    exclude_identity: bool,
    orient: _Orientation,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, float, np.ndarray]:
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
        e1 = pb.energies(pairs[:, None, :], sample, threads)
        if exclude_identity:
            e1 = np.where(pairs[:, 0] == pairs[:, 1], np.inf, e1)
            if not np.any(np.isfinite(e1)):
                raise InputError("no candidate landmark pairs other than the identity")
        order = np.lexsort((pairs[:, 1], pairs[:, 0], e1))
        keep = order[np.isfinite(e1[order])]
        cands = np.zeros(len(keep), dtype=CANDIDATE_DTYPE)
        cands["p"], cands["q"], cands["energy"] = pairs[keep, 0], pairs[keep, 1], e1[keep]
    with prog.stage("landmark sets"):
        sets, _ = landmark_sets(
            e1.reshape(len(P), len(Q)),
            P,
            Q,
            biharmonic_distances(pb.ss, P),
            biharmonic_distances(pb.ts, Q),
            exclude_identity=exclude_identity,
        )
        if len(sets) == 0:
            raise InputError("no candidate landmark sets other than the identity")
        e_sets = pb.energies(sets, sample, threads)
        rank = np.lexsort((np.arange(len(e_sets)), e_sets))
    with prog.stage("orientation"):
        pool: list[int] = []
        seen: set[tuple] = set()
        for r in rank.tolist():
            key = tuple(sorted(map(tuple, sets[r].tolist())))
            if key not in seen:
                seen.add(key)
                pool.append(r)
            if len(pool) >= n_pool:
                break
        # symmetry(): the self-map wanted is the mirror, orientation reversing
        sign = (-1 if exclude_identity else 1) if resolve_flips else 0
        evaluated = _evaluate_pool(pb, sets, pool, orient, orientation=sign)
        if exclude_identity:
            same = [float(np.mean(c.refined[orient.query] == orient.query)) for c in evaluated]
            evaluated = [c for c, f in zip(evaluated, same) if f < 0.5] or evaluated
        if resolve_flips:
            # keep the candidates whose orientation agrees with the fit's sign, at
            # least ORIENTATION_BAR of the best agreement (part swaps score near 0)
            top = max(sign * c.orientation for c in evaluated)
            agree = [
                c
                for c in evaluated
                if sign * c.orientation > 0 and sign * c.orientation >= ORIENTATION_BAR * top
            ] or evaluated
            q = _quality(agree)
            e_agree = np.array([e_sets[c.index] for c in agree])
            order_q = np.lexsort((np.arange(len(agree)), e_agree, q))
            ranked = [agree[i] for i in order_q]
            qual = q[order_q]
        else:
            ranked = sorted(evaluated, key=lambda c: (e_sets[c.index], c.index))
            qual = np.array([e_sets[c.index] for c in ranked])
        best = ranked[0]
        # runner-up: the best-scored candidate whose map is clearly different
        Vt = pb.tgt.V_normalized
        ratio = float("nan")
        for c, qv in zip(ranked[1:], qual[1:]):
            sep = float(
                np.linalg.norm(
                    Vt[c.refined[orient.query]] - Vt[best.refined[orient.query]], axis=1
                ).mean()
            )
            if sep > DIFFERENT_SOLUTION:
                ratio = float(qv / qual[0]) if qual[0] > 0 else float("nan")
                break
        scores = np.full(len(sets), np.nan)
        for c in evaluated:
            scores[c.index] = c.orientation
        sols = np.zeros(len(rank), dtype=_solution_dtype(sets.shape[1]))
        sols["landmarks"] = sets[rank]
        sols["energy"] = e_sets[rank]
        sols["orientation"] = scores[rank]
    initial = best.initial
    return sets[best.index], float(e_sets[best.index]), cands, sols, ratio, initial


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
