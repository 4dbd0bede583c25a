"""Accuracy refinement of a vertex map by spectral upsampling (ZoomOut).

After Melzi, Ren, Rodolà, Sharma, Wonka and Ovsjanikov, "ZoomOut: Spectral
Upsampling for Efficient Shape Correspondence" (SIGGRAPH Asia 2019).  A pointwise
map ``T`` (source vertex -> target vertex) and the M-orthonormal Laplace
eigenvectors ``Φs`` (n_s x k) and ``Φt`` (n_t x k) define the functional map

    C = Φs[:, :kᵢ]ᵀ Ms Φt[T, :kᵢ]            (kᵢ x kᵢ, target -> source coefficients)

so that ``Φs C ≈ Φt[T]``; the map is then recovered row by row as

    T(x) = argmin_y ‖Φs[x, :kᵢ] C − Φt[y, :kᵢ]‖₂.

Alternating the two steps while ``kᵢ`` grows from ``k0`` to ``k`` in steps of
``step`` removes the high-frequency noise of the initial map: at small ``kᵢ`` the
estimate of C averages the map over the whole shape, and each larger ``kᵢ`` only
adds detail consistent with the coarser map.  The first C (at ``k0``) is projected
onto the orthogonal matrices (Procrustes, through an SVD): the functional map of a
near-isometry is nearly orthogonal, and the projection keeps a noisy initial map
from shrinking the coarse coefficients.

For large meshes, ``max_vertices`` runs every iteration but the last on that many
vertices of each shape (spread along a Z-order curve; C is then a weighted least-squares
fit), and the last step starts every source vertex from the image of its nearest sample
and descends greedily on the target's edge graph, so no step costs ``n_s x n_t``.  In
the iterations too, each sample's image is first the nearest of the other shape's
samples (an exact search, which lets an image move anywhere) and then descends on that
shape's edge graph to a closer vertex (ends at least as close), so the next fit
reads images at full resolution: SCAPE every 10th pair, same initial maps, 0.0248 ->
0.0246 and mesh000 -> mesh037 0.0206 -> 0.0195, for one descent per search
(``polish``; the pool of :mod:`hkmatch.choice` refines without it: with it, its coarse
maps changed the choice of two SCAPE pairs, mesh021 -> mesh045 to a flip).
The searches of the iterations are exact and pruned: from ``GROUPED_FROM`` points
on, the points are grouped once per shape and a query skips every group whose
centroid and radius rule it out (:class:`_Rows`).  On the upper part of the spectrum
(from ``LOCAL_FROM`` of ``k`` on) two of every ``EXACT_EVERY`` polished iterations
skip that search: each image descends from the one the previous iteration found
(``local``).  There a step of ``kᵢ`` moves most images by an edge or two, and the
exact search of every third iteration lets a part that moved further catch up
(with no exact search at all, a hand of SCAPE mesh028 -> mesh018 stayed where an
early iteration put it, 0.026 -> 0.054).

Measured (SCAPE, 12 pairs, 12.5k vertices, k = 100, defaults k0 = 20, step = 4, one
BLAS thread on a busy 2-core machine): mean error 0.127 -> 0.081 with every vertex in
every iteration (7 s per pair), 0.083-0.090 with ``max_vertices`` 3000-6000 (0.7-1.1 s).

Bidirectional (default): the map back, ``T'`` (target vertex -> source vertex), is
recovered in every iteration as well, from ``Cᵀ`` (the functional map of a
near-isometry is nearly orthogonal, so ``Cᵀ`` is the map back), and the next ``C``
is the mean of the fit of ``T`` and the transpose of the fit of ``T'``.  A map that
sends two regions onto one keeps its fit of ``T`` but not that of ``T'``, which pulls
the estimate back towards a bijection (the bijectivity of Ren, Melzi, Wonka and
Ovsjanikov, "Discrete Optimization for Shape Matching", 2021, in its simplest
form).  Measured on correct maps (``benchmarks``-style scoring, 2000 points):
SCAPE mesh000 -> mesh037 0.028 -> 0.021, mesh020 -> mesh010 0.023 -> 0.018,
faust_r tr_reg_016 -> tr_reg_019 0.030 -> 0.022, tosca_r dog1 -> dog8 0.024 -> 0.017.

Nothing here can turn a correct map into its mirror image: the left/right choice
is carried by the signs of the antisymmetric eigenfunctions in C, which are
estimated from the initial map itself.  Refinement keeps whatever symmetry the
initial map has chosen, right or wrong.

Orientation-aware (``orientation``, an :class:`OrientationTerm`): in the iterations
on the lower half of the spectrum, each fitted ``C`` is pulled towards the maps that
commute with the orientation operators of corresponding descriptors (Ren, Poulenard,
Wonka and Ovsjanikov 2018, the term of :func:`hkmatch.fmap.fit`):

    C ← argmin_C' ‖C' − C‖² + μ Σ_d ‖C' Ot_d − s Os_d C'‖²

(conjugate gradients; μ = :data:`ORIENTATION_WEIGHT` over the operators' mean squared
Frobenius norm, ``s`` +1 for an orientation-preserving map).  The whole body's
orientation is settled by the initial map; what this corrects is a part that the
initial map turned over locally (a lower leg or a head mirrored front to back), which
plain ZoomOut keeps: SCAPE mesh021 -> mesh045 subdivided 4x (50k vertices), coarse map
orientation score 0.59 -> 0.85 and final error 0.519 (flipped) -> 0.048; on maps without
such a part (SCAPE every 10th pair) the final errors moved by less than 0.0003.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular
from scipy.sparse.linalg import LinearOperator, cg
from scipy.spatial import cKDTree

from . import _core, _threads
from .shape import InputError, Shape

__all__ = ["OrientationTerm", "refine_map"]

#: Rows per group of the pruned exact search (:class:`_Rows`).
GROUP_ROWS = 16
#: Data rows from which the pruned search beats the blocked brute force of
#: :func:`_nearest` (measured on SCAPE maps: 2.4-3.3x faster at 5000 rows and
#: k = 20-100, even at 2000, slower at 1000).
GROUPED_FROM = 2000
#: fraction of the last ``k`` from which polished ZoomOut iterations find most images
#: by descent from the previous iteration's (``refine_map(local=True)``) ...
LOCAL_FROM = 0.5
#: ... and every this many of them (the first, the fourth, ...) searches exactly
EXACT_EVERY = 3


#: weight of the orientation term of the refinement (relative to ``‖C' − C‖²``, the
#: operators normalised by their mean Frobenius norm): that of the coarse fit's
#: orientation term (:data:`hkmatch.fmap.W_ORIENTATION`).  Ten times more (0.1) made
#: the term dominate the fit where two poses' descriptors differ: the curvature error
#: of the right coarse map of SCAPE mesh021 -> mesh045 went 0.388 -> 0.477 and a
#: front/back turn won.
ORIENTATION_WEIGHT = 0.01


@dataclass(frozen=True)
class OrientationTerm:
    """Orientation operators of corresponding descriptors, for :func:`refine_map`.

    ``source``, ``target``: ``(d, K, K)`` reduced operators ``g ↦ ⟨n × ∇f, ∇g⟩`` of
    the ``d`` descriptors ``f`` on each shape (:func:`hkmatch.fmap.orientation_operators`,
    descriptor ``j`` of one corresponding to descriptor ``j`` of the other); ``sign``
    +1 for an orientation-preserving map, -1 for a mirror.  Every iteration at
    ``kᵢ ≤ K`` (but the last) uses their leading ``kᵢ x kᵢ`` blocks (the reduced
    operators at ``kᵢ``).
    """

    source: np.ndarray
    target: np.ndarray
    sign: int

    def __post_init__(self) -> None:
        if self.source.ndim != 3 or self.source.shape != self.target.shape:
            raise InputError(
                "`orientation` operators must be two (d, K, K) arrays of one shape, got "
                f"{self.source.shape} and {self.target.shape}"
            )
        if self.sign not in (1, -1):
            raise InputError(f"`orientation` sign must be +1 or -1, got {self.sign}")

    @property
    def k(self) -> int:
        """The largest ``kᵢ`` the term applies to."""
        return int(self.source.shape[1])

    def apply(self, C: np.ndarray) -> np.ndarray:
        """``argmin_C' ‖C' − C‖² + μ Σ_d ‖C' Ot_d − s Os_d C'‖²`` (see the module docs).

        Conjugate gradients on the normal equations ``(I + μ H) C' = C``, ``H`` applied
        as ``Σ_d R_d Otᵀ − s Osᵀ R_d`` with ``R_d = C' Ot_d − s Os_d C'`` (``d k³`` per
        product, never the ``k² x k²`` matrix; a dense solve is the tests' oracle).
        """
        ki = C.shape[0]
        Os, Ot = self.source[:, :ki, :ki], self.target[:, :ki, :ki]
        mu = _orientation_mu(Os)
        s = float(self.sign)
        OsT, OtT = Os.transpose(0, 2, 1), Ot.transpose(0, 2, 1)

        def normal(v: np.ndarray) -> np.ndarray:
            X = v.reshape(ki, ki)
            R = X @ Ot - s * (Os @ X)
            return (X + mu * (R @ OtT - s * (OsT @ R)).sum(axis=0)).ravel()

        op = LinearOperator((ki * ki, ki * ki), matvec=normal, dtype=np.float64)
        x, _ = cg(op, C.ravel(), x0=C.ravel(), rtol=1e-6, maxiter=200)
        return np.asarray(x).reshape(ki, ki)


def _orientation_mu(Os: np.ndarray) -> float:
    """μ of the orientation term: the weight over the operators' mean squared norm."""
    scale = float(np.mean([np.linalg.norm(o) for o in Os])) or 1.0
    return ORIENTATION_WEIGHT / scale**2


def _int_arg(value: Any, name: str, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"`{name}` must be an integer, got {type(value).__name__}")
    if int(value) < lo:
        raise InputError(f"`{name}` must be at least {lo}, got {int(value)}")
    return int(value)


def _nearest(query: np.ndarray, data: np.ndarray) -> np.ndarray:
    """Index of the Euclidean nearest row of ``data`` for every row of ``query``.

    The Rust core's blocked search (``_core.l2_nearest``: single-precision matrix
    products, candidates re-ranked in double precision, ties to the lowest index),
    on the thread budget of the enclosing ``match(threads=...)``.
    """
    if query.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    idx, _ = _core.l2_nearest(
        np.ascontiguousarray(query, dtype=np.float64),
        np.ascontiguousarray(data, dtype=np.float64),
        threads=_threads.current(),
    )
    return idx


def _per_rows(shape: Shape, kind: str, k: int, ids: np.ndarray, build: Any) -> Any:
    """``build()``, once per shape, ``kind``, row set ``ids`` and ``k`` (shape-only)."""
    key = f"{kind}:{k}:{hashlib.blake2b(ids.tobytes(), digest_size=16).hexdigest()}"
    if key not in shape._derived:
        shape._derived[key] = build()
    return shape._derived[key]


class _Rows:
    """Nearest-row searches among the rows ``ids`` of one shape's spectral embedding.

    From :data:`GROUPED_FROM` rows on, the rows are cut once into compact groups of
    about :data:`GROUP_ROWS` in the embedding's first ``k`` columns (the Rust core's
    ``l2_groups``: greedy farthest-point centres) and every search is the core's
    ``l2_nearest_grouped``, which reads only the groups whose centroid-radius bound
    lets them hold the nearest row: exact in double precision, for every prefix of
    the columns.  The groups are shape-only (built once per shape and row set).
    Fewer rows: :func:`_nearest`.
    """

    def __init__(self, shape: Shape, phi: np.ndarray, ids: np.ndarray, k: int) -> None:
        self.ids = ids
        self.ordered: np.ndarray | None = None
        if ids.size < GROUPED_FROM:
            self.rows = phi[ids, :k]  # gathered once; every search reads a prefix
            return

        def build() -> tuple[np.ndarray, np.ndarray]:
            rows = np.ascontiguousarray(phi[ids, :k])
            label = _core.l2_groups(rows, max(1, ids.size // GROUP_ROWS))
            order = np.argsort(label, kind="stable")
            starts = np.concatenate([[0], np.cumsum(np.bincount(label))]).astype(np.int64)
            return ids[order], starts

        self.ordered, self.starts = _per_rows(shape, "l2_groups", k, ids, build)
        self.rows = phi[self.ordered, :k]

    def nearest(self, query: np.ndarray, ki: int) -> np.ndarray:
        """The id (in ``ids``) of the row nearest to every row of ``query`` in ``ki`` columns."""
        if self.ordered is None:
            return self.ids[_nearest(query, self.rows[:, :ki])]
        if query.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        idx, _ = _core.l2_nearest_grouped(
            np.ascontiguousarray(query, dtype=np.float64),
            np.ascontiguousarray(self.rows[:, :ki]),
            self.starts,
            threads=_threads.current(),
        )
        return self.ordered[idx]  # type: ignore[no-any-return]


def _descend(query: np.ndarray, data: np.ndarray, nbr: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Greedy descent on a shape's edge graph towards the nearest row of ``data``.

    ``nbr`` is ``(n, d)`` int64: the neighbours of every vertex, padded with the vertex
    itself.  ``data`` may have more columns than ``query``: only its leading ones are
    compared (read in place, so a prefix of an embedding is not copied).  Each query
    moves from ``start`` to its closest neighbour while that is closer; at the last
    ``k`` the embedding varies slowly on the scale of an edge, so this finds the
    nearest neighbour that a full search finds, locally.  The
    Rust core's ``l2_descend`` (queries in parallel on the thread budget of the
    enclosing ``match(threads=...)``).
    """
    if query.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    return _core.l2_descend(
        np.ascontiguousarray(query, dtype=np.float64),
        np.ascontiguousarray(data, dtype=np.float64),  # no copy when it is already
        np.ascontiguousarray(nbr, dtype=np.int64),
        np.ascontiguousarray(start, dtype=np.int64),
        threads=_threads.current(),
    )


def _from_samples(
    source: Shape,
    target: Shape,
    phi_s: np.ndarray,
    phi_t: np.ndarray,
    C: np.ndarray,
    sample: np.ndarray,
    data: _Rows,
    final: np.ndarray,
) -> np.ndarray:
    """Images ``argmin_y ‖Φs[x] C − Φt[y]‖₂`` of the source vertices ``final``, in ``O(n)``.

    An exact search maps the source ``sample`` among the target vertices ``data``;
    every vertex of ``final`` then starts from the image of its nearest sample (in
    3-D) and descends on the target's edge graph (:func:`_descend`).
    """
    ki = C.shape[0]
    start = data.nearest(phi_s[sample, :ki] @ C, ki)[_nearest_sample(source, sample, final)]
    # every vertex: the embedding read in place, not gathered (a 400 MB copy at 500k)
    every = final.size == phi_s.shape[0] and np.array_equal(final, np.arange(final.size))
    rows = phi_s[:, :ki] if every else phi_s[final, :ki]
    return _descend(rows @ C, phi_t, _neighbours(target), start)


def _nearest_sample(source: Shape, sample: np.ndarray, final: np.ndarray) -> np.ndarray:
    """For every vertex of ``final``, the position in ``sample`` of its nearest sample in 3-D.

    Shape-only (kept per shape, sample and vertex set: the refinements of a pair's
    candidates and of its run back map the same vertices from the same samples).
    """

    def build() -> np.ndarray:
        workers = _threads.current() or -1
        _, near = cKDTree(source.V[sample]).query(source.V[final], workers=workers)
        near.setflags(write=False)
        return near  # type: ignore[no-any-return]

    key = np.concatenate([[sample.size], sample, final]).astype(np.int64)
    return _per_rows(source, "nearest_sample", 0, key, build)  # type: ignore[no-any-return]


def _neighbours(shape: Shape) -> np.ndarray:
    """Padded neighbour table ``(n, 1 + max degree)`` of referenced vertices (self first).

    Shape-only: built once per shape (every refinement of a pair and of a batch reads it).
    """
    if "neighbours" not in shape._derived:
        shape._derived["neighbours"] = _neighbour_table(shape)
    return shape._derived["neighbours"]  # type: ignore[no-any-return]


def _neighbour_table(shape: Shape) -> np.ndarray:
    A = shape.adjacency().tocsr()
    ref = shape.referenced
    A = A[:, ref] if not ref.all() else A
    idx_map = np.flatnonzero(ref)
    deg = np.diff(A.indptr)
    n = shape.n_vertices
    width = 1 + int(deg.max(initial=0))
    table = np.repeat(np.arange(n, dtype=np.int64)[:, None], width, axis=1)
    rows = np.repeat(np.arange(n), deg)
    cols = np.arange(A.indices.size) - np.repeat(A.indptr[:-1], deg) + 1
    table[rows, cols] = idx_map[A.indices] if not ref.all() else A.indices
    return table


#: distinct (candidate set, size) samples a shape keeps for :func:`_sample`, oldest dropped
SAMPLES_KEPT = 8


def _sample(shape: Shape, candidates: np.ndarray, m: int) -> np.ndarray:
    """:func:`_subsample` of ``shape.V``, cached per shape, candidate set and ``m``.

    Shape-only whenever the candidates are (most often every referenced vertex): the
    pool's refinements, the final refinement, the pointwise searches and the curvature
    test of a pair, and every pair of a batch, read the same few samples.  The result
    is read-only; at most :data:`SAMPLES_KEPT` are kept per shape.
    """
    if m >= candidates.size:
        return candidates
    c = np.ascontiguousarray(candidates, dtype=np.int64)
    key = (int(m), hashlib.blake2b(c.tobytes(), digest_size=16).digest())
    kept = shape._derived.setdefault("samples", {})
    hit = kept.get(key)
    if hit is None:
        # the Z-order of the candidates, once per candidate set (an argsort of every
        # vertex: 0.13 s at 500k, asked for at four or five sizes per shape)
        orders = shape._derived.setdefault("z_orders", {})
        order = orders.get(key[1])
        if order is None:
            order = _kept(orders, key[1], _z_order(shape.V, c))
        hit = _stratified(order, m)
        hit.setflags(write=False)
        _kept(kept, key, hit)
    return hit  # type: ignore[no-any-return]


def _kept(cache: dict[Any, Any], key: Any, value: Any) -> Any:
    """``cache[key] = value``, the oldest entries dropped beyond :data:`SAMPLES_KEPT`."""
    cache[key] = value
    for old in list(cache)[: max(0, len(cache) - SAMPLES_KEPT)]:
        cache.pop(old, None)
    return value


def _subsample(V: np.ndarray, candidates: np.ndarray, m: int) -> np.ndarray:
    """``m`` of ``candidates`` spread over the surface (stratified along a Z-order curve)."""
    if m >= candidates.size:
        return candidates
    # stratified along a Morton (Z-order) curve of the positions: every j-th vertex in
    # that order, O(n log n) where farthest-point sampling of 20k points would be slow
    return _stratified(_z_order(V, candidates), m)


def _z_order(V: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """``candidates`` in the order of a Morton (Z-order) curve of their positions."""
    P = V[candidates]
    lo = P.min(axis=0)
    span = float((P.max(axis=0) - lo).max()) or 1.0
    q = np.clip(((P - lo) / span * 1023).astype(np.int64), 0, 1023)
    code = np.zeros(len(P), dtype=np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return candidates[np.argsort(code, kind="stable")]  # type: ignore[no-any-return]


def _stratified(order: np.ndarray, m: int) -> np.ndarray:
    """Every ``(size / m)``-th entry of ``order``, ``m`` of them, sorted."""
    pick = np.linspace(0, order.size - 1, m).round().astype(np.int64)
    return np.sort(order[pick])


def _fit(A: np.ndarray, B: np.ndarray, w: np.ndarray, subsampled: bool) -> np.ndarray:
    """Functional map ``C`` with ``A C ≈ B`` (rows weighted by the lumped mass ``w``)."""
    if not subsampled:
        return A.T @ (w[:, None] * B)  # Φᵀ M Φ'[T]: M-orthonormal quadrature
    # least squares on the subsample: argmin_C ‖√w (A C − B)‖
    # (normal equations: A has far more rows than columns and is well conditioned)
    Aw = A * w[:, None]
    return np.linalg.solve(Aw.T @ A, Aw.T @ B)


def _fitted(
    lsq: _LeastSquares | None,
    phi_a: np.ndarray,
    ids: np.ndarray,
    phi_b: np.ndarray,
    images: np.ndarray,
    wa: np.ndarray,
    ok: np.ndarray,
    partial: bool,
    ki: int,
) -> np.ndarray:
    """One direction's functional map: rows ``ids`` of ``phi_a`` onto ``images``.

    The pairs ``ok`` only, weighted by ``wa``; ``images`` index ``phi_b``.
    """
    if lsq is not None and ok.all():
        return lsq.fit(phi_b[images, :ki])
    return _fit(phi_a[ids[ok], :ki], phi_b[images[ok], :ki], wa[ok], partial)


def _mapped(
    rows: np.ndarray,
    C: np.ndarray,
    rows_b: _Rows,
    phi_b: np.ndarray,
    nbr_b: np.ndarray | None,
    ki: int,
    start: np.ndarray | None = None,
) -> np.ndarray:
    """The images of ``rows`` under ``C`` among ``rows_b``, polished on ``nbr_b``.

    With ``start`` (and ``nbr_b``): the descent from these images alone, no search.
    """
    q = rows[:, :ki] @ C
    if start is not None and nbr_b is not None:
        return _descend(q, phi_b, nbr_b, start)
    images = rows_b.nearest(q, ki)
    if nbr_b is not None:  # from the samples' nearest onto the whole surface
        images = _descend(q, phi_b, nbr_b, images)
    return images


class _LeastSquares:
    """``argmin_C ‖√w (Φ[rows, :kᵢ] C − B)‖`` for every ``kᵢ ≤ k``, from one factor.

    The Gram matrix of ``Φ[rows, :kᵢ]`` is the leading block of the one at ``k``, so
    the Cholesky factor of the first is the leading block of the second's, and so is
    its inverse (the inverse of a triangular matrix's leading block is the leading
    block of its inverse): every fit is then ``Lᵢ⁻ᵀ Lᵢ⁻¹ (√w Φ[rows, :kᵢ])ᵀ √w B``,
    two small products, instead of a Gram matrix and a solve per iteration.
    Shape-only (built once per shape, row set and ``k``).  ``None`` from
    :meth:`of` when the Gram matrix is not numerically positive definite (the
    iterations then solve as :func:`_fit` does).
    """

    def __init__(self, A: np.ndarray, w: np.ndarray) -> None:
        self.Aw = A * w[:, None]
        L = np.linalg.cholesky(self.Aw.T @ A)
        self.Li = solve_triangular(L, np.eye(A.shape[1]), lower=True)

    @classmethod
    def of(cls, shape: Shape, phi: np.ndarray, ids: np.ndarray, k: int) -> _LeastSquares | None:

        def build() -> _LeastSquares | None:
            try:
                return cls(phi[ids, :k], shape.laplacian()[1].diagonal()[ids])
            except np.linalg.LinAlgError:
                return None

        return _per_rows(shape, "lsq", k, ids, build)  # type: ignore[no-any-return]

    def fit(self, B: np.ndarray) -> np.ndarray:
        """The map ``C`` (kᵢ x kᵢ, kᵢ the columns of ``B``) of the rows' images ``B``."""
        ki = B.shape[1]
        Li = self.Li[:ki, :ki]
        return Li.T @ (Li @ (self.Aw[:, :ki].T @ B))  # type: ignore[no-any-return]


class LastStep:
    """The last step of a refinement: the images of any source vertices under its last ``C``.

    Kept by the pool's coarse refinements (:func:`hkmatch.choice.coarse_images`) so that
    the winner's coarse map can be read on more vertices without running it again.  A
    vertex's image does not depend on which other vertices are mapped with it, so
    :meth:`images` of a vertex is what the refinement gave it (or would have).
    """

    def __init__(
        self,
        source: Shape,
        target: Shape,
        phi_s: np.ndarray,
        phi_t: np.ndarray,
        C: np.ndarray,
        sample: np.ndarray | None,
        data: _Rows,
    ) -> None:
        self.source, self.target, self.phi_s, self.phi_t = source, target, phi_s, phi_t
        self.C, self.sample, self.data = C, sample, data

    def images(self, points: np.ndarray) -> np.ndarray:
        """Target ids of the referenced source vertices ``points``."""
        C, ki = self.C, self.C.shape[0]
        if self.sample is None:  # every vertex in every iteration: the exact search
            return self.data.nearest(self.phi_s[points, :ki] @ C, ki)
        return _from_samples(
            self.source, self.target, self.phi_s, self.phi_t, C, self.sample, self.data, points
        )


def read_rows(
    source: Shape, query: np.ndarray, n_data: int, max_vertices: int | None
) -> np.ndarray | None:
    """The source vertices whose initial image :func:`refine_map` reads (None: all).

    ``query``: the matched referenced source vertices; ``n_data``: the referenced
    target vertices.  With ``max_vertices`` below either count, every iteration but
    the last runs on ``max_vertices`` samples of ``query`` and the last starts from
    their images, so a caller may map just these.
    """
    if max_vertices is None or max(query.size, n_data) <= max_vertices:
        return None
    return _sample(source, query, max_vertices)


def refine_map(
    source: Shape,
    target: Shape,
    initial: Any,
    *,
    k: int | None = None,
    k0: int | None = None,
    step: int | None = None,
    orthogonal_init: bool = True,
    orthogonal_last: bool = True,
    max_vertices: int | None = None,
    points: Any = None,
    bidirectional: bool = True,
    trusted: Any = None,
    polish: bool = True,
    orientation: OrientationTerm | None = None,
    local: bool = True,
) -> np.ndarray:
    """Refine a vertex map between near-isometric shapes with ZoomOut.

    Parameters
    ----------
    source, target : Shape
        The matched shapes; their Laplace spectra (``Shape.spectrum(k)``, cached)
        are computed when not yet known.
    initial : (n_source,) int64
        Target vertex id of every source vertex; ``-1`` marks an unmatched vertex.
    k : int, optional
        Largest number of eigenpairs used (default 100, as in :func:`hkmatch.match`,
        capped below the number of referenced vertices of either shape).
    k0 : int, optional
        Number of eigenpairs of the first, coarsest functional map (at least 2;
        default ``k // 5``, i.e. 20 for ``k = 100``).  On SCAPE, starting at 20 beat
        starting at 8 or 12: the coarsest maps of two poses disagree most.
    step : int, optional
        Increment of the number of eigenpairs between iterations (at least 1;
        default ``max(1, k // 25)``, i.e. 4 for ``k = 100``).
    orthogonal_init : bool
        Project the first functional map onto the orthogonal matrices (default).
    orthogonal_last : bool
        Replace the last functional map, the one that maps every vertex, by the
        nearest orthogonal matrix (its polar factor, ``U Vᵀ`` of its SVD; default).
        Near-isometric shapes of the same area have an orthogonal ``C``, but the fit
        to a noisy map shrinks its high-frequency part (on SCAPE mesh000 → mesh037
        the singular values of the last ``C`` fall to 0.81 at the 10th percentile),
        which pulls every image towards the centre of the target's embedding.
        :mod:`hkmatch.choice` keeps the fitted map for the pool's coarse refinements,
        whose maps its bars were measured on.
    max_vertices : int, optional
        When the source has more referenced vertices than this, the iterations
        below ``k`` run on ``max_vertices`` source vertices spread over the surface
        (the functional map is then a least-squares fit on them) and only the last
        step maps every source vertex.  Default: all vertices in every iteration.
    points : (p,) int64, optional
        Only these source vertices need a refined image (the last step maps just
        them; every other vertex keeps its initial image).  Default: all.
    bidirectional : bool
        Also recover the map back in every iteration and fit ``C`` to both
        directions (default; see the module docs).  False: plain ZoomOut.
    trusted : (n_source,) bool, optional
        The source vertices whose initial images the first (coarsest) functional
        map is fitted to, by least squares on them; the images of the others are
        never read (every later iteration reads only the maps the previous one
        recovered).  Default: all.  :mod:`hkmatch.choice` passes the regions where
        a map preserves the orientation, so that a limb or a side the initial map
        turned over is mapped from the rest of the body.
    polish : bool
        With ``max_vertices``: after each iteration's exact search among the other
        shape's samples, descend on its whole edge graph to a closer vertex (default;
        see the module docs).  :mod:`hkmatch.choice` turns it off for the pool's coarse
        refinements, whose maps its bars were measured on.
    orientation : OrientationTerm, optional
        Orientation-aware refinement: every iteration at ``kᵢ ≤ orientation.k`` (but the
        last) pulls its functional map towards the maps that commute with the
        descriptors' orientation operators (see the module docs).  Default: plain.
    local : bool
        With ``polish``: from ``kᵢ ≥ LOCAL_FROM · k`` on, two of every
        :data:`EXACT_EVERY` iterations find each image by descent on the whole edge
        graph from the image the previous iteration found, without the exact search
        among the samples (default; see the module docs).  False: every iteration
        searches (the oracle of the tests).

    Returns
    -------
    (n_source,) int64
        The refined map.  Entries that are ``-1`` in ``initial`` stay ``-1``; source
        vertices that no triangle references keep their initial value; no vertex is
        mapped to an unreferenced target vertex.

    Raises
    ------
    InputError
        When an argument has the wrong type, shape or range; the message names it.

    Notes
    -----
    Cost per iteration: the functional map is ``O(n_s k²)``; the map recovery is an
    exact nearest-neighbour search of ``n_s`` queries among ``n_t`` points in ``kᵢ``
    dimensions (``max_vertices`` bounds ``n_s`` for all iterations but the last).
    Below :data:`GROUPED_FROM` points it is the Rust core's blocked matrix-product
    search, ``O(n_s n_t kᵢ)``; from there on the points are cut once into compact
    groups (:class:`_Rows`) and a query reads only the groups that can hold its
    nearest point, a few per cent of them.  Bidirectional refinement doubles the
    work of every iteration but the last; its two directions (fit, then map) run side
    by side on half the thread budget each (:func:`hkmatch._threads.both`), so on two
    or more cores it costs about what one direction does with all of them.
    """
    return _refine(
        source,
        target,
        initial,
        k=k,
        k0=k0,
        step=step,
        orthogonal_init=orthogonal_init,
        orthogonal_last=orthogonal_last,
        max_vertices=max_vertices,
        points=points,
        bidirectional=bidirectional,
        trusted=trusted,
        polish=polish,
        orientation=orientation,
        local=local,
    )[0]


def _refine(
    source: Shape,
    target: Shape,
    initial: Any,
    *,
    k: int | None = None,
    k0: int | None = None,
    step: int | None = None,
    orthogonal_init: bool = True,
    orthogonal_last: bool = True,
    max_vertices: int | None = None,
    points: Any = None,
    bidirectional: bool = True,
    trusted: Any = None,
    polish: bool = True,
    orientation: OrientationTerm | None = None,
    local: bool = True,
) -> tuple[np.ndarray, LastStep | None]:
    """:func:`refine_map`, and its last step kept to map more points (None: nothing to map)."""
    if not isinstance(source, Shape):
        raise InputError(f"`source` must be an hkmatch.Shape, got {type(source).__name__}")
    if not isinstance(target, Shape):
        raise InputError(f"`target` must be an hkmatch.Shape, got {type(target).__name__}")
    n_s, n_t = source.n_vertices, target.n_vertices
    T0 = np.asarray(initial)
    if T0.ndim != 1 or T0.shape[0] != n_s:
        raise InputError(
            f"`initial` must have shape ({n_s},) (one target id per source vertex), got {T0.shape}"
        )
    integral_floats = (
        np.issubdtype(T0.dtype, np.floating)
        and bool(np.all(np.isfinite(T0)))
        and bool(np.all(T0 == np.round(T0)))
    )
    if not (np.issubdtype(T0.dtype, np.integer) or integral_floats):
        raise InputError(f"`initial` must hold integer vertex ids, got dtype {T0.dtype}")
    T0 = T0.astype(np.int64)
    bad = np.flatnonzero((T0 < -1) | (T0 >= n_t))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"`initial` has target id {int(T0[i])} at position {i}, outside -1..{n_t - 1} "
            f"({bad.size} such entries)"
        )
    n_ref = min(int(source.referenced.sum()), int(target.referenced.sum()))
    if k is None:
        k = min(100, n_ref - 1)
    k = _int_arg(k, "k", 2)
    if k >= n_ref:
        raise InputError(
            f"`k` must be smaller than the number of referenced vertices ({n_ref}), got {k}"
        )
    k0 = max(2, k // 5) if k0 is None else _int_arg(k0, "k0", 2)
    step = max(1, k // 25) if step is None else _int_arg(step, "step", 1)
    if k0 > k:
        raise InputError(f"`k0` ({k0}) must not exceed `k` ({k})")
    if max_vertices is not None:
        max_vertices = _int_arg(max_vertices, "max_vertices", k)
    if orientation is not None and not isinstance(orientation, OrientationTerm):
        raise InputError(
            "`orientation` must be an hkmatch.refine.OrientationTerm, got "
            f"{type(orientation).__name__}"
        )
    trust = None
    if trusted is not None:
        trust = np.asarray(trusted)
        if trust.dtype != bool or trust.shape != (n_s,):
            raise InputError(
                f"`trusted` must be a boolean array of shape ({n_s},), got {trust.dtype} "
                f"{trust.shape}"
            )
        if trust.all():
            trust = None

    # row-major: the descents read every prefix of the columns in place
    phi_s = np.ascontiguousarray(source.spectrum(k).evecs)
    phi_t = np.ascontiguousarray(target.spectrum(k).evecs)
    mass = source.laplacian()[1].diagonal()

    out = T0.copy()
    # source vertices that are refined: referenced and matched
    refined = source.referenced & (T0 >= 0)
    query = np.flatnonzero(refined)
    data = np.flatnonzero(target.referenced)  # never map to an unreferenced vertex
    if query.size == 0:
        return out, None
    final = query
    if points is not None:
        pts = np.asarray(points, dtype=np.int64).reshape(-1)
        if pts.size and (pts.min() < 0 or pts.max() >= n_s):
            raise InputError(f"`points` must be source vertex ids in [0, {n_s})")
        # the sorted distinct points among query (np.intersect1d(query, pts)), in O(|pts|)
        final = np.unique(pts)
        final = final[refined[final]]
    sample, data_it = query, data
    rows = read_rows(source, query, data.size, max_vertices)
    subsampled = rows is not None
    if rows is not None:
        assert max_vertices is not None  # read_rows samples only below max_vertices
        sample = rows
        data_it = _sample(target, data, max_vertices)
    w = mass[sample]
    T = T0[sample]
    # the rows the iterations push through C, gathered once (each reads a prefix)
    rows_s, rows_t = phi_s[sample], phi_t[data_it]
    # the searches of every iteration: among the target's rows, and back among the source's
    fwd = _Rows(target, phi_t, data_it, k)
    bwd = _Rows(source, phi_s, sample, k) if bidirectional else None
    # the map back: from the target's (sampled) vertices onto the source's
    w_back = target.laplacian()[1].diagonal()[data_it]
    T_back: np.ndarray | None = None
    # the least-squares fits on the samples, from one factor per shape
    lsq_s = _LeastSquares.of(source, phi_s, sample, k) if subsampled else None
    lsq_t = _LeastSquares.of(target, phi_t, data_it, k) if subsampled else None

    sizes = list(range(k0, k, step)) + [k]
    # the iterations' images polished on the whole edge graphs (subsampled only)
    polished = subsampled and polish
    nbr_s = _neighbours(source) if polished else None
    nbr_t = _neighbours(target) if polished else None
    # the first iteration that may descend from the previous images instead of searching
    first_local = len(sizes)
    if polished and local:
        first_local = next((i for i, ki in enumerate(sizes) if ki >= LOCAL_FROM * k), first_local)

    last_step: LastStep | None = None
    every_back = np.ones(data_it.size, dtype=bool)  # the map back lands on samples only
    # the iterations alternate small products with the core's searches: one BLAS
    # thread for them (the last step's large product gets the budget back); the two
    # directions of an iteration run at once, on half the threads each
    serial = contextlib.ExitStack()
    serial.enter_context(_threads.serial_blas())
    try:
        for it, ki in enumerate(sizes):
            last = it == len(sizes) - 1
            if last:
                serial.close()
            # only pairs that land on referenced target vertices inform C
            ok = target.referenced[T]
            partial = subsampled
            if it == 0 and trust is not None:
                # a part of the samples: a least-squares fit on them, not the quadrature
                # (unless too few of them are left to determine the kᵢ x kᵢ map)
                part = ok & trust[sample]
                if np.count_nonzero(part) >= 2 * ki:
                    ok, partial = part, True
            fit_fwd = functools.partial(_fitted, lsq_s, phi_s, sample, phi_t, T, w, ok, partial, ki)
            if T_back is None:
                C = fit_fwd()
            else:
                # Φt C' ≈ Φs[T'] and C' ≈ Cᵀ: the mean of both fits
                C, C_back = _threads.both(
                    fit_fwd,
                    functools.partial(
                        _fitted,
                        lsq_t,
                        phi_t,
                        data_it,
                        phi_s,
                        T_back,
                        w_back,
                        every_back,
                        subsampled,
                        ki,
                    ),
                )
                C = 0.5 * (C + C_back.T)
            if (it == 0 and orthogonal_init) or (last and orthogonal_last):
                U, _, Vt = np.linalg.svd(C)
                C = U @ Vt
            if orientation is not None and not last and ki <= orientation.k:
                C = orientation.apply(C)
            if not last:
                # the first local iteration and every EXACT_EVERY-th after it search
                near = it > first_local and (it - first_local) % EXACT_EVERY != 0
                go_fwd = functools.partial(
                    _mapped, rows_s, C, fwd, phi_t, nbr_t, ki, T if near else None
                )
                if bwd is None:
                    T = go_fwd()
                else:
                    back = T_back if near else None
                    T, T_back = _threads.both(
                        go_fwd,
                        functools.partial(_mapped, rows_t, C.T, bwd, phi_s, nbr_s, ki, back),
                    )
            else:
                last_step = LastStep(
                    source, target, phi_s, phi_t, C, sample if subsampled else None, fwd
                )
                out[final] = last_step.images(final)
    finally:
        serial.close()
    return out, last_step
