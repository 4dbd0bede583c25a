"""Flip and part-swap choice: which of the lowest-energy landmark sets to keep.

Step 6 of :func:`hkmatch.match`.  The heat kernel is intrinsic: a body and its
mirror image, or a body with its arms swapped, have (nearly) the same energy.  Each
set of the pool gets an orientation-aware functional map (:func:`hkmatch.fmap.fit`),
a vertex map and a coarse ZoomOut refinement, and is then judged by things the heat
kernel at the resolved scales does not see:

- the orientation test (:class:`OrientationTest`): +1 for a map that preserves the
  surface orientation, -1 for a mirror image, near 0 for part swaps;
- the mean-curvature error (:class:`CurvatureTest`, :func:`mean_curvature`): how
  well the map carries the shape of a face, of toes and of thumbs over, as an area
  integral over the source (the same at every resolution); a front/back-turned
  body preserves orientation but not that;
- for candidates whose curvature errors lie within ``NEAR_TIE`` of the best, the
  geodesic distortion (:func:`geodesic_distortion`): a swapped arm or pair of legs
  carries curvature almost as well as the right map, but not the distances between
  the part and the rest of the body.  Only a map that differs from the best on a
  part of the body (``SWAPPED_PART``) is judged so: a front/back-turned body keeps
  the distances as well as the right map;
- up to ``CONTESTED`` behind the best curvature, a landmark candidate with both a
  lower landmark energy and a lower geodesic distortion than the winner takes its
  place (:func:`_contest`; a swapped part again): at another resolution the coarse
  maps' noise puts a swapped arm 3 % ahead in curvature, and two signals that agree
  overrule it.

A candidate whose orientation score falls below the bar the choice sets (a
fraction ``ORIENTATION_BAR`` of the pool's best) is often right but for one region
its refinement turned over: ZoomOut keeps whatever its first, coarsest functional
map decided there.  Such a candidate is refined again with that first map
fitted only on the cells of the orientation test that preserve the orientation
(:func:`_repair`), up to ``REPAIR_ROUNDS`` times, each round from the cells the
previous one left oriented; it keeps the new map while that scores better, and
the final refinement then trusts the same cells.  Then once more by the
orientation-aware refinement (:func:`_reorient`: ZoomOut whose fits on the lower
half of the spectrum commute with the orientation operators of the shapes' wave
kernel signatures, :class:`hkmatch.refine.OrientationTerm`), which turns a locally
mirrored lower leg or head back where the trusted cells cannot; the better-oriented
map is kept.  A map that turns more of the body over than it keeps, but not most of
it (a score between ``-ORIENTATION_BAR`` of the best and 0), gets the trusted-cell
rounds too while the first takes it above 0: from the part it keeps oriented they
can rebuild the rest.  The bar stays where the unrepaired pool put it, so a repair
can only let a candidate in, never push another out.  A winner whose map the
orientation term made is refined with the same term in :func:`hkmatch.match`'s final
step.

A coarse map can stay below the bar where the final refinement would turn its region
back, and the geodesic distortion that decides a near-tie keeps the distances of a
front/back-turned body as well as the right map's.  The candidates the bar left out
although a repair raised them towards it (``Choice.excluded``), and those with a
lower curvature error than the winner's that the distortion overruled
(``Choice.overruled``), are therefore tried once more on their fully refined maps,
after the winner's (:func:`rescue`, called by
:func:`hkmatch.match` in step 8): one that reaches the bar there and carries the
curvature better than the winner's refined map by more than ``RESCUE_MARGIN`` wins.
A winner whose own refined map falls below the bar gives way to the candidate of
lowest refined curvature error among the others that reach it (``Choice.fallback``).

Beside the landmark sets the pool holds one landmark-free candidate: the
orientation-aware functional map that carries the shapes' wave kernel signatures
(:func:`hkmatch.fmap.wave_kernel_signature`) onto each other.  It fails in other
places than the landmark sets do (where two landmarks were placed on swapped parts
it often has the parts right, and the reverse), and it is judged by the same
orientation and curvature tests.

When the whole pool reverses the orientation more than it keeps it (every candidate
below ``ORIENTATION_BAR`` of the most reversing one's score turned over: two
landmarks on the wrong sides of a symmetric body, the landmark-free candidate
mirrored too), each candidate gets a mirror twin, its coarse map composed with the
target's intrinsic symmetry (:func:`hkmatch.symmetry`, computed then and kept with
the shape), judged like the rest.  The choice then chooses between twins instead of
among mirror images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from . import _threads, fmap
from .propagation import Problem, pointwise
from .refine import LastStep, OrientationTerm, _refine, _sample, read_rows
from .shape import Shape, Spectrum, _per_spectrum, outward_normals

__all__ = [
    "Candidate",
    "Choice",
    "CurvatureTest",
    "OrientationTest",
    "choose",
    "coarse_images",
    "evaluate_pool",
    "geodesic_distortion",
    "mean_curvature",
    "orientation_term",
    "rescue",
]

#: the index of a mirror twin (:func:`evaluate_pool`): neither a landmark set (>= 0) nor
#: the landmark-free candidate (-1)
TWIN_INDEX = -2
#: how far apart (in units of sqrt(target area)) two solutions' images must lie
#: on average to count as clearly different solutions for ``runner_up_ratio``
DIFFERENT_SOLUTION = 0.1
#: vertices per shape of the coarse refinement of the compared solutions (images on the
#: samples only, ``refine_map(polish=False)``: the bars below were measured so)
POOL_REFINE_VERTICES = 1000
#: a solution counts as orientation preserving when its orientation score is at
#: least this fraction of the best score in the pool
ORIENTATION_BAR = 0.7
#: ... or at least this fraction when its curvature error is below CURVATURE_OVERRIDE
#: times the best of those above the bar
ORIENTATION_FLOOR = 0.5
CURVATURE_OVERRIDE = 0.5
#: most repairs of a candidate below the orientation bar (each from the cells the
#: previous one left oriented; they stop as soon as one does not improve the score)
REPAIR_ROUNDS = 3
#: relative curvature error below which two solutions count as equally good
QUALITY_RESOLUTION = 0.05
#: diffusion time of the compared curvature, in units of 1 / λ_k (see curvature_time)
CURVATURE_TIME = 2.0
#: source vertices (at most; spread over the surface, weighted by their area) on which
#: the curvature error is integrated: its sampling error, about 1 / sqrt(n) of the
#: error's spread, stays near 1 %, below the 3-6 % margins between part swaps, at any
#: resolution
CURVATURE_SAMPLES = 8192
#: curvature errors within this fraction of the best count as a near-tie, decided by
#: the geodesic distortion (:func:`geodesic_distortion`): the coarse maps' own noise
#: moves the curvature error of one solution by up to about 3 % (a mesh against its
#: 4x subdivision), so closer calls than that are not decided by the curvature
NEAR_TIE = 0.03
#: points of the orientation test among which the geodesic distortion is measured
DISTORTION_POINTS = 64
#: the geodesic distortion may prefer to the curvature's choice only a candidate whose
#: map differs from it (images more than ``DIFFERENT_SOLUTION`` apart) on at most this
#: fraction of the orientation test's points: a swapped part.  A map that differs on
#: nearly all of the body is a front/back-turned body, which keeps the distances as
#: well as the right map (measured: the distortion's right calls on the four sets
#: differ from the curvature's choice on at most 0.33 of the points, an arm swap's
#: coarse map at 4x subdivision on 0.54; the turned bodies it picked on SCAPE with
#: small holes on 0.92-0.97)
SWAPPED_PART = 0.75
#: a landmark candidate up to this fraction behind the winner in curvature error (twice
#: the coarse maps' noise, ``NEAR_TIE``) takes its place when the two other signals
#: both prefer it: a lower landmark energy (the heat kernel's own criterion) and a lower
#: geodesic distortion.  A swapped arm passes the curvature test a few per cent better
#: than the right map at one resolution and a few per cent worse at the next; a
#: front/back-turned body keeps the distances as well as the right map but not the
#: heat kernel's energy, so neither signal alone may overrule the curvature here.  The
#: contender's distortion must also be lower by more than this fraction: coarse maps
#: that refine to one map differ by up to about 6 % in it
CONTESTED = 2 * NEAR_TIE
#: a candidate the orientation bar left out replaces the winner when its fully refined
#: map reaches the bar and carries the curvature better than the winner's refined map by
#: more than this fraction (:func:`rescue`): twice ``CONTESTED``, since the two refined
#: maps are compared in curvature alone, without the distortion or energy that confirm
#: a contested call
RESCUE_MARGIN = 2 * CONTESTED
#: faces (at most) on which the orientation term's operators are integrated: every face
#: up to about 50k vertices; beyond, faces spread over the surface, whose estimate of the
#: operators is within about 2 % (SCAPE mesh021 subdivided to 50k vertices: 1.8 % on half
#: of its faces, 4.5 % on 12.5k) at a tenth of the cost on a 500k-vertex mesh
TERM_FACES = 100_000


def orientation_term(pb: Problem, sign: int) -> OrientationTerm | None:
    """The orientation term of the pool's last repair (sign 0: None).

    The orientation operators of both shapes' wave kernel signatures
    (:func:`hkmatch.fmap.wave_kernel_signature`, the landmark-free candidate's
    descriptors: intrinsic, defined everywhere, varying along every limb) on the lower
    half of the spectrum, ``k // 2`` eigenpairs, integrated on at most ``TERM_FACES``
    faces of each shape; each column pair scaled by the source column's M-norm, as
    :func:`hkmatch.fmap.fit_descriptors` scales them.  The operators are linear in the
    descriptor, so each shape's are computed once (shape-only: a batch pays for them
    once per shape, not per pair) and only scaled per pair.
    """
    if not sign:
        return None
    half = max(2, min(pb.ss.k, pb.ts.k) // 2)
    ws = _shape_wks(pb.src, pb.ss)
    norm = fmap._m_norms(pb.src.laplacian()[1].diagonal(), ws)[:, None, None]
    Os = _shape_operators(pb.src, pb.ss, half) / norm
    Ot = _shape_operators(pb.tgt, pb.ts, half) / norm
    return OrientationTerm(Os, Ot, 1 if sign > 0 else -1)


def _shape_operators(shape: Shape, spectrum: Spectrum, k: int) -> np.ndarray:
    """The orientation operators of ``shape``'s own wave kernel signatures (cached)."""
    return _per_spectrum(
        shape,
        spectrum,
        f"wks_operators:{spectrum.k}:{k}:{TERM_FACES}",
        lambda: fmap.orientation_operators(
            shape, spectrum, _shape_wks(shape, spectrum), k, max_faces=TERM_FACES
        ),
    )


def _wks(pb: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Both shapes' wave kernel signatures, once per shape and spectrum (0.9 s at 500k)."""
    return _shape_wks(pb.src, pb.ss), _shape_wks(pb.tgt, pb.ts)


def _shape_wks(shape: Shape, spectrum: Spectrum) -> np.ndarray:
    return _per_spectrum(
        shape, spectrum, f"wks:{spectrum.k}", lambda: fmap.wave_kernel_signature(spectrum)
    )


def _fps(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Euclidean farthest-point sampling (deterministic, ties to the lowest index).

    The distances per coordinate column, ``sqrt((dx² + dy²) + dz²)``: the operations
    of ``norm(points - points[c], axis=1)`` in the same order (bit for bit), 2.5x
    faster on 500k points.
    """
    n = min(n, len(points))
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = start
    X, Y, Z = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)

    def dist(c: int) -> np.ndarray:
        dx, dy, dz = X - X[c], Y - Y[c], Z - Z[c]
        return np.sqrt(dx * dx + dy * dy + dz * dz)  # type: ignore[no-any-return]

    d = dist(start)
    for i in range(1, n):
        c = int(np.argmax(d))
        chosen[i] = c
        np.minimum(d, dist(c), out=d)
    return chosen


def _geodesic_cells(shape: Shape, centres: np.ndarray) -> np.ndarray:
    """Cell of every vertex: its nearest centre along the surface (edge-graph Dijkstra).

    Vertices that no centre reaches (a component without one) take the nearest centre
    in 3-D.
    """
    V = shape.V_normalized
    A = shape.adjacency().tocoo()
    w = np.linalg.norm(V[A.row] - V[A.col], axis=1)
    # zero-length edges (coincident vertices) still connect: csgraph drops explicit zeros
    G = sp.csr_matrix((np.maximum(w, 1e-300), (A.row, A.col)), shape=A.shape)
    _, _, src = dijkstra(G, indices=centres, min_only=True, return_predecessors=True)
    pos = np.full(shape.n_vertices, -1, dtype=np.int64)
    pos[centres] = np.arange(len(centres))
    label = np.where(src >= 0, pos[np.maximum(src, 0)], -1)
    lost = label < 0
    if lost.any():
        label[lost] = cKDTree(V[centres]).query(V[lost])[1]
    return label


def _adjacent_cells(shape: Shape, cell: np.ndarray, centres: np.ndarray, n: int) -> np.ndarray:
    """``(n_cells, n)``: for every cell the ``n`` cells sharing an edge with it, nearest first.

    A cell with fewer adjacent cells (a small component) is padded with the nearest
    other centres in 3-D.
    """
    nc = len(centres)
    n = min(n, nc - 1)
    A = shape.adjacency().tocoo()
    a, b = cell[A.row], cell[A.col]
    keep = a != b
    adj = sp.csr_matrix((np.ones(int(keep.sum())), (a[keep], b[keep])), shape=(nc, nc))
    adj.sum_duplicates()
    _, near = cKDTree(centres).query(centres, k=min(nc, 2 * n + 1))
    near = np.atleast_2d(near)[:, 1:]
    out = np.empty((nc, n), dtype=np.int64)
    for c in range(nc):
        nbrs = adj.indices[adj.indptr[c] : adj.indptr[c + 1]]
        d = np.linalg.norm(centres[nbrs] - centres[c], axis=1)
        pick = list(nbrs[np.argsort(d, kind="stable")][:n])
        pick += [int(j) for j in near[c] if j not in pick][: n - len(pick)]
        out[c] = pick
    return out


class OrientationTest:
    """Coarse-scale orientation test of a map.

    The source is cut into ``n_cells`` cells around farthest-point samples (each
    vertex in the cell of its nearest sample along the surface); a
    map is evaluated on up to ``per_cell`` vertices of every cell and each cell
    is represented by the mean position and mean normal of its images, which
    averages out the vertex-level noise of a heat-kernel map.  For triples of
    neighbouring cells (a cell and two of the cells it shares an edge with) the
    sign of ``n · (a - x) × (b - x)`` on the source is compared with the same on
    the target: +1 everywhere for an orientation preserving map, -1 for a mirror
    image.
    """

    #: the source-side arrays, kept per source shape (shape-only)
    _SOURCE_SIDE = ("labels", "query", "cell", "counts", "x", "a", "b", "src_sign")

    def __init__(
        self, src: Shape, tgt: Shape, n_cells: int = 100, per_cell: int = 16, n_neighbors: int = 4
    ) -> None:
        # the cells, their triples and the source's signs depend on the source only: a
        # shape matched to several others (a batch, the run back's judgement, the
        # mirror twins' self-match) builds them once (1.5 s at 500k vertices)
        key = f"orientation_cells:{n_cells}:{per_cell}:{n_neighbors}"
        kept = src._derived.get(key)
        if kept is None:
            self._build_source_side(src, n_cells, per_cell, n_neighbors)
            kept = tuple(getattr(self, name) for name in self._SOURCE_SIDE)
            for arr in kept:
                arr.setflags(write=False)
            src._derived[key] = kept
        for name, arr in zip(self._SOURCE_SIDE, kept):
            setattr(self, name, arr)
        self.Vt = tgt.V_normalized
        self.Nt = outward_normals(tgt)

    def _build_source_side(self, src: Shape, n_cells: int, per_cell: int, n_neighbors: int) -> None:
        ids = np.flatnonzero(src.referenced)
        Vs = src.V_normalized
        centres = ids[_fps(Vs[ids], n_cells)]
        nc = len(centres)
        # cells and their neighbours along the surface, not through space: where two
        # parts touch (a hand on a thigh), a cell or a triple across the contact would
        # compare unrelated surfaces
        cell = _geodesic_cells(src, centres)
        self.labels = cell
        label = cell[ids]
        order = np.random.default_rng(0).permutation(len(ids))
        order = order[np.argsort(label[order], kind="stable")]
        lab = label[order]
        rank = np.arange(len(order)) - np.searchsorted(lab, lab)
        keep = rank < per_cell
        self.query = np.ascontiguousarray(ids[order[keep]])
        self.cell = lab[keep]
        self.counts = np.bincount(self.cell, minlength=nc).astype(np.float64)
        nb = _adjacent_cells(src, cell, Vs[centres], n_neighbors)
        ii, jj = np.triu_indices(nb.shape[1], 1)
        self.x = np.repeat(np.arange(nc), len(ii))
        self.a = nb[:, ii].ravel()
        self.b = nb[:, jj].ravel()
        self.src_sign = self._signed(Vs, outward_normals(src), self.query)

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

    def oriented(self, image: np.ndarray, sign: int = 1) -> np.ndarray:
        """``(n_source,)`` bool: the vertices of the cells whose orientation agrees with ``sign``.

        ``image`` is a vertex map indexed by source vertex id (read on ``query``).
        """
        return (sign * self.cell_scores(image[self.query]))[self.labels] > 0

    def cell_scores(self, image: np.ndarray) -> np.ndarray:
        """Orientation consistency in [-1, 1] of every cell (over the triples it centres)."""
        prod = self.src_sign * self._signed(self.Vt, self.Nt, image)
        nc = len(self.counts)
        num = np.bincount(self.x, weights=prod, minlength=nc)
        den = np.bincount(self.x, weights=np.abs(prod), minlength=nc)
        return np.divide(num, den, out=np.zeros(nc), where=den > 0)


def curvature_time(spectrum: Spectrum) -> float:
    """Diffusion time ``CURVATURE_TIME / λ_k`` of the curvature compared by the choice.

    Just below the finest scale the truncated spectrum resolves (the heat-kernel map
    starts at ``4 ln 10 / λ_k``): the scale of a foot, a face or a thumb, large
    against the vertex-level noise of a coarsely refined map and small against the
    limbs that an intrinsic symmetry exchanges.
    """
    lam = float(spectrum.evals[-1])
    return CURVATURE_TIME / lam if lam > 0 else 0.0


def _spd_solve(A: sp.spmatrix, b: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """``A⁻¹ b`` for a sparse symmetric positive definite ``A``.

    The Rust core's sparse Cholesky (``_core.Cholesky``); conjugate gradients (Jacobi
    preconditioned, relative residual 1e-6, from ``x0``) when the factorisation fails.
    At 500k vertices the factor and solve took 1.6 s where conjugate gradients took
    600 iterations and 9 s.  The unknowns are factored in reverse Cuthill–McKee order
    (as :func:`hkmatch._eigen.fast_eigensolve` does), so a mesh stored in random order
    costs what a local one does (the 500k pair's permuted target: 2.9 s -> 1.7 s).
    """
    from ._eigen import _cholesky, _local_order

    order, A_local = _local_order(A)
    try:
        fac = _cholesky(A_local)
    except ValueError:
        x, _ = spla.cg(A, b, x0=x0, rtol=1e-6, maxiter=2000, M=sp.diags(1.0 / A.diagonal()))
        return np.asarray(x)
    x = np.empty(A.shape[0])
    x[order] = fac.solve(np.asarray(b, dtype=np.float64)[order][:, None])[:, 0]
    return x


def mean_curvature(shape: Shape, t: float = 0.0) -> np.ndarray:
    """Signed mean curvature per vertex of the area-normalised shape, smoothed, (n,) float64.

    ``H = ½ ⟨M⁻¹ L x, n⟩`` with outward normals, diffused for time ``t`` by one
    implicit heat step ``(M + t L) H_t = M H`` (a sparse Cholesky solve, see
    :func:`_spd_solve`; ``t = 0``: unsmoothed).  Intrinsic time on the area-normalised
    shape, so the same at every resolution.
    """
    key = f"mean_curvature_{float(t)!r}"
    if key not in shape._derived:
        L, M = shape.laplacian()
        m = M.diagonal()
        lx = L @ shape.V_normalized
        inv = np.divide(1.0, m, out=np.zeros_like(m), where=m > 0)
        H = 0.5 * np.einsum("ij,ij->i", lx * inv[:, None], outward_normals(shape))
        if t > 0:
            # welded copies and unreferenced vertices have empty rows: keep them fixed
            A = (M + t * L).tocsr()
            d = A.diagonal()
            empty = d <= 0
            A = A + sp.diags(empty.astype(np.float64))
            H = _spd_solve(A, m * H, x0=H)
        shape._derived[key] = H[shape.representative]
    return shape._derived[key]  # type: ignore[no-any-return]


class CurvatureTest:
    """Relative error of the mean curvature that a map carries over, as an area integral.

    ``∫ |H_s(x) − H_t(T(x))| dA / ∫ |H_s − mean H_s| dA`` over the source, with the
    curvatures of :func:`mean_curvature` smoothed for :func:`curvature_time`, each
    shape's for the time of its own spectrum (``spectra``: the source's and the
    target's), estimated on ``points``: up to ``n_samples`` referenced source vertices
    spread over the surface (every vertex when there are fewer), each weighted by its
    lumped area.  A shape's smoothed curvature is then shape-only: the two directions
    of a pair (the two-way check) and every pair of a batch that meets the shape again
    read the one :func:`mean_curvature` kept on it.  Near-isometric shapes scaled to
    area 1 have nearly the same ``λ_k``, so the two times nearly agree.
    """

    def __init__(
        self,
        src: Shape,
        tgt: Shape,
        spectra: tuple[Spectrum, Spectrum],
        n_samples: int = CURVATURE_SAMPLES,
    ) -> None:
        self.points = _sample(src, np.flatnonzero(src.referenced), n_samples)
        self.c_src = mean_curvature(src, curvature_time(spectra[0]))[self.points]
        self.c_tgt = mean_curvature(tgt, curvature_time(spectra[1]))
        w = src.laplacian()[1].diagonal()[self.points]
        total = float(w.sum())
        self.w = w / total if total > 0 else np.full(w.size, 1.0 / max(w.size, 1))
        self.scale = float(self.w @ np.abs(self.c_src - self.w @ self.c_src)) or 1.0

    def score(self, image: np.ndarray) -> float:
        """The relative error of a vertex map (``image`` indexed by source vertex id)."""
        return float(self.w @ np.abs(self.c_src - self.c_tgt[image[self.points]])) / self.scale


class Candidate:
    """One solution of the pool: its functional map, coarse refinement and scores.

    ``index`` is the landmark set's index into the search's sets, or -1 for the
    landmark-free (wave kernel signature) candidate; ``energy`` is the set's ``E``
    (inf for the landmark-free one, which has none).
    """

    def __init__(self, index: int, fmap: np.ndarray, refined: np.ndarray) -> None:
        self.index = index
        self.fmap = fmap
        self.refined = refined
        self.orientation = 0.0
        self.curvature_error = 0.0
        self.energy = float("inf")
        #: the orientation score before a repair (see evaluate_pool), else orientation
        self.first_orientation = 0.0
        #: source vertices whose initial images the refinements fit first (None: all)
        self.trusted: np.ndarray | None = None
        #: geodesic distortion of the coarse map, measured for near-ties only (else nan)
        self.distortion = float("nan")
        #: the orientation term its coarse map was refined with (:func:`_reorient`; the
        #: final refinement then carries it too), else None
        self.term: OrientationTerm | None = None
        #: the last step of the refinement that made ``refined``: its images of more
        #: vertices (:func:`coarse_images`)
        self.last: LastStep | _MirroredStep | None = None
        #: the mirror twin of a pool candidate (:func:`evaluate_pool`): its coarse map
        #: composed with the target's intrinsic symmetry
        self.twin = False

    @property
    def from_landmarks(self) -> bool:
        """Whether the candidate is a landmark set (not the descriptor candidate)."""
        return self.index >= 0


def evaluate_pool(
    pb: Problem,
    sets: np.ndarray,
    pool: list[int],
    orient: OrientationTest,
    *,
    orientation: int,
    descriptors: bool = False,
    mirror: Callable[[], np.ndarray | None] | None = None,
) -> list[Candidate]:
    """Fit, coarsely refine and score every landmark set of ``pool``.

    Each set's orientation-aware functional map (:func:`hkmatch.fmap.fit`) gives a
    vertex map, refined by ZoomOut on ``POOL_REFINE_VERTICES`` samples; it is scored
    by its orientation and by the relative error of the mean curvature it carries
    over (:class:`CurvatureTest`).  With
    ``descriptors`` (and an orientation term), the landmark-free candidate fitted
    to the wave kernel signatures comes last, with index -1.

    When the pool turns the orientation over more than it keeps it (:func:`_needs_twins`:
    every candidate scores below ``ORIENTATION_BAR`` of the most reversing one's mirror
    image), ``mirror()`` gives the target's intrinsic symmetry (a self-map, or None) and
    every candidate gets a mirror twin: its coarse map (and its initial map, for the
    repairs) composed with the symmetry, scored in the same way (index ``TWIN_INDEX``,
    ``twin`` set).  Composed with the refined map, not refined again: the refinement
    on samples of the two shapes is not exactly symmetric, and the twin of a mixed
    map refined anew need not be the mixed map turned over.
    A pool of mirror images (two landmarks on the wrong sides of a symmetric body, and
    the landmark-free candidate mirrored too) then holds the orientation-preserving
    maps as well, instead of leaving the choice to the best of the mirror images.
    """
    curv = CurvatureTest(pb.src, pb.tgt, (pb.ss, pb.ts))
    # the vertices whose refined images are read: the two tests'
    need = np.union1d(orient.query, curv.points)
    t_desc = fmap.descriptor_times(pb.times)
    # the coarse refinement reads the initial map on its samples only (every iteration
    # but the last; the last starts from the samples' images): map just those
    rows = read_rows(pb.src, pb.s_ids, len(pb.t_ids), POOL_REFINE_VERTICES)
    Cs = fmap.fit_sets(
        pb.src, pb.tgt, pb.ss, pb.ts, [sets[r] for r in pool], t_desc, orientation=orientation
    )
    fits = list(zip(pool, Cs))
    if descriptors and orientation:
        ws, wt = _wks(pb)
        C = fmap.fit_descriptors(pb.src, pb.tgt, pb.ss, pb.ts, ws, wt, orientation=orientation)
        fits.append((-1, C))
    out, initials = [], []
    for r, C in fits:
        initials.append(pointwise(pb, C, rows))
        ref, last = _coarse(pb, initials[-1], need)
        c = Candidate(r, C, ref)
        c.last = last
        c.orientation = c.first_orientation = orient.score(ref[orient.query])
        c.curvature_error = curv.score(ref)
        out.append(c)
    sym = None
    if orientation and mirror is not None and _needs_twins(out, orientation):
        sym = mirror()
    if sym is not None:
        S = _symmetry_fmap(pb, sym, out[0].fmap.shape[0])  # every fit has the same k
        for c0, initial in zip(list(out), list(initials)):
            ref = _composed(sym, c0.refined)
            c = Candidate(TWIN_INDEX, c0.fmap @ S, ref)
            c.twin = True
            c.last = None if c0.last is None else _MirroredStep(c0.last, sym)
            c.orientation = c.first_orientation = orient.score(ref[orient.query])
            c.curvature_error = curv.score(ref)
            out.append(c)
            initials.append(_composed(sym, initial))
    if orientation:
        _second_chances(pb, out, initials, orient, curv, need, orientation)
    return out


def _needs_twins(cands: list[Candidate], sign: int) -> bool:
    """Whether the pool needs mirror twins: it reverses ``sign`` more than it keeps it.

    True when the most reversing candidate's mirror image would set a bar
    (``ORIENTATION_BAR`` of its score turned over) that no candidate of the pool reaches.
    """
    scores = [sign * c.orientation for c in cands]
    lo, hi = min(scores), max(scores)
    return lo < 0 and hi < ORIENTATION_BAR * -lo


def _composed(sym: np.ndarray, image: np.ndarray) -> np.ndarray:
    """The map ``sym ∘ image`` (``-1`` stays ``-1``)."""
    return np.where(image >= 0, sym[np.maximum(image, 0)], -1)


class _MirroredStep:
    """A coarse refinement's last step followed by the target's symmetry (a twin's).

    Read like a :class:`hkmatch.refine.LastStep`: through :meth:`images` only.
    """

    def __init__(self, step: LastStep | _MirroredStep, sym: np.ndarray) -> None:
        self.step, self.sym = step, sym

    def images(self, points: np.ndarray) -> np.ndarray:
        """``sym`` of the images the mirrored candidate's last step gives ``points``."""
        return _composed(self.sym, self.step.images(points))


def _symmetry_fmap(pb: Problem, sym: np.ndarray, k: int) -> np.ndarray:
    """The target's symmetry ``sym`` as a functional map (k x k): ``Φt S ≈ Φt[sym]``.

    A candidate's map ``C`` composed with it, ``C S``, is its twin's functional map.
    """
    phi = pb.ts.evecs[:, :k]
    m = pb.tgt.laplacian()[1].diagonal()
    ok = np.flatnonzero(sym >= 0)
    return phi[ok].T @ (m[ok, None] * phi[sym[ok]])  # type: ignore[no-any-return]


def _second_chances(
    pb: Problem,
    cands: list[Candidate],
    initials: list[np.ndarray],
    orient: OrientationTest,
    curv: CurvatureTest,
    need: np.ndarray,
    sign: int,
) -> None:
    """The repairs of the pool's candidates that the choice would reject for orientation.

    A candidate scoring below ``ORIENTATION_BAR`` of the pool's best (for ``sign``)
    but above 0 is refined again from the regions where it does preserve the
    orientation (:func:`_repair`, up to ``REPAIR_ROUNDS`` rounds while they help),
    then with the orientation term (:func:`_reorient`).  One between
    ``-ORIENTATION_BAR`` of the best and 0 turns more of the body over than it keeps,
    but not most of it: it gets the trusted-cell rounds too, which can rebuild it from
    the part it keeps (SCAPE mesh007 -> mesh019: -0.06 -> 0.11 -> 0.76 in two rounds,
    the pair's right map, 0.074 -> 0.035).  When the first round does not take it
    above 0 it is a mirror image with a region right: no more rounds, and no term.
    """
    top = max(sign * c.orientation for c in cands)
    term = None  # the orientation term, built when a candidate first needs it
    for c, initial in zip(cands, initials):
        score = sign * c.orientation
        if not -ORIENTATION_BAR * top < score < ORIENTATION_BAR * top:
            continue
        for _ in range(REPAIR_ROUNDS):
            if not _repair(pb, c, initial, orient, curv, need, sign) or sign * c.orientation <= 0:
                break
        if sign * c.orientation <= 0:
            continue  # still turns more over than it keeps: a mirror image, a region right
        if term is None:
            term = orientation_term(pb, sign)
        assert term is not None  # sign is non-zero here
        _reorient(pb, c, initial, orient, curv, need, term)


def _coarse(
    pb: Problem, initial: np.ndarray, need: np.ndarray, **kwargs: object
) -> tuple[np.ndarray, LastStep | None]:
    """The pool's coarse refinement of ``initial``, with ``refine_map``'s other ``kwargs``.

    On ``POOL_REFINE_VERTICES`` samples, images of ``need`` only, unpolished; with its
    last step (:class:`hkmatch.refine.LastStep`).
    """
    return _refine(
        pb.src,
        pb.tgt,
        initial,
        k=pb.ss.k,
        max_vertices=POOL_REFINE_VERTICES,
        points=need,
        polish=False,
        orthogonal_last=False,
        **kwargs,  # type: ignore[arg-type]
    )


def coarse_images(pb: Problem, c: Candidate, points: np.ndarray) -> np.ndarray:
    """``c``'s coarse map as the choice judged it, with refined images on ``points`` too.

    The last step of the candidate's coarse refinement (plain, from its trusted cells
    after a repair, or with its orientation term after a reorientation) maps each
    vertex on its own, from the same functional map and samples: the images the
    tests read stay as they were, and ``points`` get the ones that refinement would
    have given them.  :func:`hkmatch.match`'s final refinement starts from this map.
    """
    if c.last is None:
        raise ValueError("the candidate has no coarse refinement (it was not made by the pool)")
    out = c.refined.copy()
    pts = np.unique(np.asarray(points, dtype=np.int64))
    pts = pts[pb.src.referenced[pts]]
    if pts.size:
        out[pts] = c.last.images(pts)
    return out


def _repair(
    pb: Problem,
    c: Candidate,
    initial: np.ndarray,
    orient: OrientationTest,
    curv: CurvatureTest,
    need: np.ndarray,
    sign: int,
) -> bool:
    """Refine ``c`` again, its first functional map fitted where it keeps the orientation.

    ZoomOut keeps whatever a map's first functional map decides, so a map that turned
    one region over (an arm, a side of the torso) keeps it turned over.  The cells of
    the orientation test that agree with ``sign`` (:meth:`OrientationTest.oriented`)
    are trusted: the first, coarsest functional map is fitted to ``initial`` on them
    only (:func:`hkmatch.refine.refine_map`'s ``trusted``), which maps the turned-over
    region from the rest of the body.  The candidate takes the new map, its scores and
    the trusted vertices (which the final refinement then trusts too) when its
    orientation score improved, and the result says whether it did; otherwise it is
    left as it was.  A repaired map trusts more cells, so a second round can
    repair what the first could not (a region that was half of the body).
    """
    trusted = orient.oriented(c.refined, sign)
    if trusted.all():
        return False
    ref, last = _coarse(pb, initial, need, trusted=trusted)
    return _adopt(c, ref, last, orient, curv, sign, trusted=trusted, term=c.term, gated=False)


def _reorient(
    pb: Problem,
    c: Candidate,
    initial: np.ndarray,
    orient: OrientationTest,
    curv: CurvatureTest,
    need: np.ndarray,
    term: OrientationTerm,
) -> bool:
    """Refine ``c`` again from its whole initial map, orientation-aware (``term``).

    Where a lower leg or the head came out mirrored front to back, the trusted cells of
    :func:`_repair` leave too little around it to fit the part from the rest; the
    orientation term turns it back (SCAPE mesh021 -> mesh045 at 4x subdivision: the
    right candidate's score 0.59 -> 0.85, past the bar of 0.64).  The candidate takes the
    new map (trusting every vertex again, and the term for its final refinement) when
    its orientation score is better than the best so far and its curvature error is no
    worse, and the result says whether it did.  Orientation alone would let a wrong map
    in that the term merely pushed over the bar (tosca_r cat10 -> cat3: a part swap at
    0.63 -> 0.70 against a bar of 0.69, its curvature error 0.239 -> 0.254, and chosen:
    0.042 -> 0.165); a part that was turned over carries the curvature better once
    turned back (mesh021 -> mesh045 at 50k: 0.391 -> 0.380).
    """
    ref, last = _coarse(pb, initial, need, orientation=term)
    return _adopt(c, ref, last, orient, curv, term.sign, trusted=None, term=term, gated=True)


def _adopt(
    c: Candidate,
    ref: np.ndarray,
    last: LastStep | None,
    orient: OrientationTest,
    curv: CurvatureTest,
    sign: int,
    *,
    trusted: np.ndarray | None,
    term: OrientationTerm | None,
    gated: bool,
) -> bool:
    """Give ``c`` the repaired map ``ref`` if it is better oriented (for ``sign``).

    ``gated``: and only if its curvature error is no worse.  The candidate then takes
    the map, its scores, the cells it was fitted on (``trusted``) and the orientation
    term it was refined with (``term``) and that refinement's last step (``last``); the
    result says whether it did.
    """
    score = orient.score(ref[orient.query])
    if sign * score <= sign * c.orientation:
        return False
    error = curv.score(ref)
    if gated and error > c.curvature_error:
        return False
    c.refined, c.orientation, c.trusted, c.term, c.last = ref, score, trusted, term, last
    c.curvature_error = error
    return True


def geodesic_distortion(
    source: Shape, target: Shape, image: np.ndarray, points: np.ndarray
) -> float:
    """Mean ``|d_S(x, y) − d_T(T x, T y)|`` over all pairs of ``points``, in sqrt(area).

    ``image`` is a vertex map indexed by source vertex id (read on ``points``).
    Edge-graph geodesics (:func:`hkmatch.evaluate.pair_geodesic`, one Dijkstra per
    point and shape), each shape's in units of the square root of its area.  An
    isometry has none; a map with an arm or a pair of legs swapped stretches the
    distances between the swapped part and the rest, which the curvature the part
    carries does not show.  A mirror image or a front/back-turned body keeps the
    distances, so this only decides between candidates the orientation test and the
    curvature already found alike.
    """
    return _distortions(source, target, [image], points)[0]


def _distortions(
    source: Shape, target: Shape, images: list[np.ndarray], points: np.ndarray
) -> list[float]:
    """:func:`geodesic_distortion` of every map of ``images``, the source's distances once."""
    from .evaluate import pair_geodesic

    P = len(points)
    # each unordered pair once (i < j): edge-graph distances are symmetric and the
    # diagonal is 0 on both shapes, so the mean over all P² ordered pairs is twice the
    # sum over these over P² (each Dijkstra stops at its last point j > i: about a
    # third fewer vertices settled on a 500k-vertex mesh)
    ii, jj = np.triu_indices(P, 1)
    a, b = points[ii], points[jj]
    threads = _threads.current()
    ds = pair_geodesic(source, a, b, threads=threads) / np.sqrt(source.area)
    out = []
    for image in images:
        dt = pair_geodesic(target, image[a], image[b], threads=threads) / np.sqrt(target.area)
        ok = np.isfinite(ds) & np.isfinite(dt)
        n_ok = P + 2 * int(ok.sum())  # ordered pairs with both distances finite
        total = 2.0 * float(np.abs(ds[ok] - dt[ok]).sum())
        out.append(total / n_ok if P else float("inf"))
    return out


def _distortion_points(orient: OrientationTest) -> np.ndarray:
    """The ``DISTORTION_POINTS`` points of the orientation test the distortion reads."""
    query = orient.query
    at = np.linspace(0, len(query) - 1, DISTORTION_POINTS).round().astype(np.int64)
    return query[at]  # type: ignore[no-any-return]


def _measure_distortions(pb: Problem, orient: OrientationTest, cands: list[Candidate]) -> None:
    """Set the geodesic distortion of every candidate of ``cands`` that has none yet."""
    todo = [c for c in cands if np.isnan(c.distortion)]
    if todo:
        dist = _distortions(pb.src, pb.tgt, [c.refined for c in todo], _distortion_points(orient))
        for c, d in zip(todo, dist):
            c.distortion = d


def _image_gaps(pb: Problem, orient: OrientationTest, a: Candidate, b: Candidate) -> np.ndarray:
    """How far apart the coarse maps of ``a`` and ``b`` put each orientation-test point.

    Euclidean distances between the two images on the area-normalised target (in units
    of sqrt(target area)), one per point of ``orient.query``.
    """
    Vt = pb.tgt.V_normalized
    gap = Vt[a.refined[orient.query]] - Vt[b.refined[orient.query]]
    return np.linalg.norm(gap, axis=1)


def _swapped_part(pb: Problem, orient: OrientationTest, c: Candidate, lead: Candidate) -> bool:
    """Whether ``c``'s map differs from ``lead``'s on a part of the body, not on most of it.

    At most ``SWAPPED_PART`` of the orientation test's points have images more than
    ``DIFFERENT_SOLUTION`` apart (:func:`_image_gaps`).
    """
    apart = _image_gaps(pb, orient, c, lead) > DIFFERENT_SOLUTION
    return bool(np.mean(apart) <= SWAPPED_PART)


def _to_front(
    ranked: list[Candidate], qual: np.ndarray, i: int
) -> tuple[list[Candidate], np.ndarray]:
    """``ranked`` and its scores ``qual`` with entry ``i`` moved first."""
    order = [i] + [j for j in range(len(ranked)) if j != i]
    return [ranked[j] for j in order], qual[order]


def _contest(
    pb: Problem,
    orient: OrientationTest,
    ranked: list[Candidate],
    qual: np.ndarray,
    implied: Callable[[Candidate], float] | None = None,
) -> tuple[list[Candidate], np.ndarray]:
    """The winner ``ranked[0]`` replaced by a contender that energy and distortion prefer.

    Contenders: landmark candidates within ``CONTESTED`` of the best curvature score
    whose landmark energy is below the winner's and whose map differs from the
    winner's on a part of the body (:func:`_swapped_part`); the one of lowest geodesic distortion
    takes first place when that is below the winner's by more than ``CONTESTED`` (two
    coarse maps of one solution differ by a few per cent in it: TOSCA horse6 -> horse14
    at 4x subdivision, a part swap the energy prefers, 1.0 % below the right map).  The
    descriptor candidate has no landmarks: its energy is that of the landmarks its
    coarse map implies
    (``implied(candidate)``: the search's source landmarks and their images, on the
    search sample like the sets' energies), and without ``implied`` it is not
    contested.  Distortions are measured only when there is a contender, for it and
    the winner (and kept from a near-tie).
    """
    lead = ranked[0]
    if lead.from_landmarks:
        lead_energy = lead.energy
    elif implied is not None:
        lead_energy = implied(lead)
    else:
        return ranked, qual
    rival = [
        i
        for i in range(1, len(ranked))
        if ranked[i].from_landmarks
        and qual[i] <= 1.0 + CONTESTED
        and ranked[i].energy < lead_energy
        and _swapped_part(pb, orient, ranked[i], lead)
    ]
    if not rival:
        return ranked, qual
    _measure_distortions(pb, orient, [lead] + [ranked[i] for i in rival])
    win = min(rival, key=lambda i: (ranked[i].distortion, i))
    if not (1.0 + CONTESTED) * ranked[win].distortion < lead.distortion:
        return ranked, qual
    return _to_front(ranked, qual, win)


def _quality(cands: list[Candidate]) -> np.ndarray:
    """Score of each candidate, lower is better: its curvature error over the best.

    Errors below ``QUALITY_RESOLUTION`` count as equal to it, so that two (nearly)
    exact solutions, e.g. of a symmetric shape, score alike.
    """
    cu = np.maximum([c.curvature_error for c in cands], QUALITY_RESOLUTION)
    return cu / cu.min()


@dataclass(frozen=True)
class Choice:
    """The chosen candidate, how clearly it won, and the orientation of every one scored.

    ``sign``: the orientation the choice preferred (+1 preserving, -1 reversing for
    :func:`hkmatch.symmetry`, 0 without ``resolve_flips``).
    """

    best: Candidate
    runner_up_ratio: float
    evaluated: list[Candidate]
    sign: int
    #: candidates the orientation bar left out although a repair raised their orientation
    #: score (:func:`rescue` tries them on their refined maps); empty for symmetry()
    excluded: list[Candidate] = field(default_factory=list)
    #: the orientation bar (``ORIENTATION_BAR`` of the pool's best first score)
    bar: float = 0.0
    #: candidates the bar let in with a lower curvature error than the winner's, which
    #: the geodesic distortion overruled (a near-tie or a contested call); blind to a
    #: front/back-turned body, it is checked on the refined maps (:func:`rescue`)
    overruled: list[Candidate] = field(default_factory=list)
    #: when the landmark-free candidate won: the landmark candidate above the bar with the
    #: lowest curvature error (:func:`rescue` compares it refined); else empty
    rival: list[Candidate] = field(default_factory=list)
    #: every other candidate evaluated, which :func:`rescue` refines when the winner's
    #: own refined map falls below the bar; empty for symmetry()
    fallback: list[Candidate] = field(default_factory=list)


def choose(
    pb: Problem,
    sets: np.ndarray,
    energies: np.ndarray,
    pool: list[int],
    orient: OrientationTest,
    *,
    resolve_flips: bool,
    exclude_identity: bool,
    implied: Callable[[Candidate], float] | None = None,
    mirror: Callable[[], np.ndarray | None] | None = None,
) -> Choice:
    """Evaluate the pool and choose (see the module docs and :func:`hkmatch.match`, step 6).

    ``implied(candidate)``: the landmark energy of the descriptor candidate's coarse
    map, by which a landmark candidate may contest its win (:func:`_contest`).
    ``mirror()``: the target's intrinsic symmetry, asked for only when the pool needs
    mirror twins (:func:`evaluate_pool`; never for :func:`hkmatch.symmetry`).
    """
    # symmetry(): the self-map wanted is the mirror, orientation reversing
    sign = (-1 if exclude_identity else 1) if resolve_flips else 0
    excluded: list[Candidate] = []
    overruled: list[Candidate] = []
    rival: list[Candidate] = []
    fallback: list[Candidate] = []
    top = 0.0
    # the landmark-free candidate needs the orientation term (it has no energy to
    # rank by) and is left out of symmetry(), whose self-map it would not find
    with _threads.serial_blas():  # small products between the core's parallel kernels
        evaluated = evaluate_pool(
            pb,
            sets,
            pool,
            orient,
            orientation=sign,
            descriptors=not exclude_identity,
            mirror=None if exclude_identity else mirror,
        )
    for c in evaluated:
        if c.from_landmarks:
            c.energy = float(energies[c.index])
    if exclude_identity:
        same = [float(np.mean(c.refined[orient.query] == orient.query)) for c in evaluated]
        evaluated = [c for c, f in zip(evaluated, same) if f < 0.5] or evaluated
    if resolve_flips:
        # keep the candidates whose orientation agrees with the fit's sign, at
        # least ORIENTATION_BAR of the best agreement (part swaps score near 0); the
        # bar is set before the repairs, which raise only candidates below it
        top = max(sign * c.first_orientation for c in evaluated)
        above_bar = [
            c
            for c in evaluated
            if sign * c.orientation > 0 and sign * c.orientation >= ORIENTATION_BAR * top
        ]
        agree = list(above_bar) or list(evaluated)
        # a clearly better curvature overrides a smaller orientation deficit (a coarse
        # refinement at small k leaves the right map less clean than a wrong one)
        floor = QUALITY_RESOLUTION
        best_cu = min(max(c.curvature_error, floor) for c in agree)
        agree += [
            c
            for c in evaluated
            if c not in agree
            and sign * c.orientation >= ORIENTATION_FLOOR * top
            and sign * c.orientation > 0
            and max(c.curvature_error, floor) < CURVATURE_OVERRIDE * best_cu
        ]
        q = _quality(agree)
        e_agree = np.array([c.energy for c in agree])
        order_q = np.lexsort((np.arange(len(agree)), e_agree, q))
        ranked = [agree[i] for i in order_q]
        qual = q[order_q]
        # a near-tie in curvature: the candidate that keeps the distances wins it, among
        # the maps that differ from the curvature's choice on a part of the body (the
        # distortion does not see a front/back-turned one); ``ranked`` is in order of
        # ``qual``, so the tied candidates lead it
        tied = [
            i
            for i, qv in enumerate(qual)
            if qv <= 1.0 + NEAR_TIE and (i == 0 or _swapped_part(pb, orient, ranked[i], ranked[0]))
        ]
        if len(tied) > 1:
            _measure_distortions(pb, orient, [ranked[i] for i in tied])
            win = min(tied, key=lambda i: (ranked[i].distortion, i))
            ranked, qual = _to_front(ranked, qual, win)
        ranked, qual = _contest(pb, orient, ranked, qual, implied)
        if not exclude_identity:
            # the distortion's call against a lower curvature error, best curvature first
            lower = sorted((qv, i) for i, qv in enumerate(qual) if i and qv < qual[0])
            overruled = [ranked[i] for _, i in lower]
            # the ones a repair raised towards the bar: right maps with a region turned
            # over; a candidate no repair moved is a part swap the refinement keeps
            excluded = [
                c
                for c in evaluated
                if c not in agree and sign * c.orientation > max(0.0, sign * c.first_orientation)
            ]
            if not ranked[0].from_landmarks:
                # the landmark-free winner's coarse map is the coarsest of the pool: the
                # best landmark candidate above the bar is compared with it refined too
                others = [c for c in above_bar if c.from_landmarks and c not in overruled]
                rival = sorted(others, key=lambda c: (c.curvature_error, c.index))[:1]
            fallback = [c for c in evaluated if c is not ranked[0]]
    else:
        ranked = sorted(evaluated, key=lambda c: (c.energy, c.index))
        qual = np.array([c.energy for c in ranked])
    best = ranked[0]
    # runner-up: the best-scored candidate whose map is clearly different; after a
    # near-tie the ratio of the two curvature errors (>= 1 whichever won)
    ratio = float("nan")
    if resolve_flips and qual[0] > qual.min():
        # the distortion overruled the curvature (a near-tie or a contested call): the
        # ratio to the curvature's choice, however close the two maps are (a swapped
        # leg moves too few points to count as clearly different)
        ratio = float(qual[0] / qual.min())
    else:
        for c, qv in zip(ranked[1:], qual[1:]):
            if float(_image_gaps(pb, orient, c, best).mean()) > DIFFERENT_SOLUTION:
                lo, hi = sorted((float(qual[0]), float(qv)))
                ratio = hi / lo if lo > 0 else float("nan")
                break
    return Choice(
        best=best,
        runner_up_ratio=ratio,
        evaluated=evaluated,
        sign=sign,
        excluded=excluded,
        bar=ORIENTATION_BAR * top,
        overruled=overruled,
        rival=rival,
        fallback=fallback,
    )


def rescue(
    pb: Problem, ch: Choice, orient: OrientationTest, winner_map: np.ndarray, refine: Any
) -> tuple[Candidate, np.ndarray, float] | None:
    """A candidate the coarse maps' tests left out whose refined map beats the winner's.

    A coarse map can stay below the bar where the final refinement turns its region
    back (SCAPE mesh033 -> mesh064 at 4x subdivision: the right set's coarse map scores
    0.56 against a bar of 0.67 after its repairs, its refined map 0.94).  And the
    geodesic distortion that decides a near-tie cannot tell a front/back-turned body
    from the right one (both keep the distances; SCAPE mesh030 -> mesh049 with four
    small holes in each shape: the right set's coarse map is 0.6 % ahead in curvature
    and 70 % behind in distortion, its refined map 20 % ahead in curvature).  Every
    candidate of ``ch.excluded``, then of ``ch.overruled``, then ``ch.rival`` (the best
    landmark candidate when the landmark-free one won: its coarse map, the pool's
    coarsest, can lead in curvature while the set's refined map carries it 18-20 %
    better, TOSCA dog8 -> dog5, tosca_r dog6 -> dog8), is refined
    (``refine(candidate)`` gives its final map); one whose refined map reaches the bar
    (``ch.bar``) and carries the curvature better than ``winner_map`` (the winner's
    final map) by more than ``RESCUE_MARGIN`` takes its place, the best of them if
    several.  Returns the candidate, its refined map and the ratio of the two
    curvature errors (> 1), or None.

    A winner whose own refined map falls below the bar has lost the test it won by
    (SCAPE mesh059 -> mesh052 with small holes: 0.53 coarse, 0.24 refined, against a bar
    of 0.28; a part swap the fine samples turn over): then every other candidate
    (``ch.fallback``) is refined, and the one of lowest curvature error among those
    whose refined maps reach the bar takes its place, without the margin; the ratio is
    then of the larger curvature error to the smaller (>= 1 whichever is the winner's).
    """
    failed = bool(ch.fallback) and ch.sign * orient.score(winner_map[orient.query]) < ch.bar
    tries = ch.fallback if failed else ch.excluded + ch.overruled + ch.rival
    if not tries:
        return None
    curv = CurvatureTest(pb.src, pb.tgt, (pb.ss, pb.ts))  # the choice's (its curvatures are cached)
    base = curv.score(winner_map)
    found: tuple[Candidate, np.ndarray, float] | None = None
    for c in tries:
        fm = refine(c)
        if ch.sign * orient.score(fm[orient.query]) < ch.bar:
            continue
        cu = curv.score(fm)
        if (failed or cu < (1.0 - RESCUE_MARGIN) * base) and (found is None or cu < found[2]):
            found = (c, fm, cu)
    if found is None:
        return None
    c, fm, cu = found
    lo, hi = sorted((base, cu))
    return c, fm, (hi / lo if lo > 0 else float("inf"))
