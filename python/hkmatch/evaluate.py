"""Evaluation under the Princeton benchmark protocol (Kim, Lipman and Funkhouser 2011).

The error of a matched point is the geodesic distance on the target mesh from the
predicted to the true vertex, divided by the square root of the target's surface area.
Geodesic distances are shortest paths on the mesh edge graph (edge length = Euclidean
length on the target's own coordinates), as the benchmark computes them.

Conventions
-----------
- A predicted id of ``-1`` (an unmatched source vertex) gets error ``inf``; so does a
  prediction in another connected component than the true vertex.  Such points are
  *unmatched*: they are excluded from :attr:`Score.mean` and counted in
  :attr:`Score.n_unmatched`; the median and the fractions below a threshold count them
  as failures.
- Errors against the mirrored ground truth are reported beside the direct errors and
  never replace them: :attr:`Score.mean` is always the direct error, and a map that is
  closer to the mirrored truth than to the truth by a clear margin is flagged
  :attr:`Score.flipped`.
"""

from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from .shape import InputError, Shape, ShapeWarning

__all__ = [
    "FLIP_RATIO",
    "THRESHOLDS",
    "Score",
    "farthest_point_sampling",
    "geodesic_error",
    "pair_geodesic",
    "score",
]

#: the error thresholds reported in :attr:`Score.frac_below`
THRESHOLDS = (0.05, 0.1, 0.25)
#: a map is *flipped* when its mean error against the mirrored truth is below
#: ``FLIP_RATIO`` times its direct mean error on the same points
FLIP_RATIO = 0.5
#: at most this many (sources x vertices) distances are held at once by the scipy path
_BLOCK = 1 << 24

_graphs: weakref.WeakKeyDictionary[Shape, sp.csr_matrix] = weakref.WeakKeyDictionary()
# evaluation points per source Shape: a benchmark scores each source against several targets
_samples: weakref.WeakKeyDictionary[Shape, dict[tuple, np.ndarray]] = weakref.WeakKeyDictionary()


# -- inputs ----------------------------------------------------------------------------
def _as_shape(obj: Any, name: str) -> Shape:
    if isinstance(obj, Shape):
        return obj
    if isinstance(obj, (tuple, list)) and len(obj) == 2:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShapeWarning)
            return Shape(obj[0], obj[1], name=name)
    raise InputError(
        f"`{name}` must be an hkmatch.Shape or a (V, F) pair, got {type(obj).__name__}"
    )


def _ids(x: Any, name: str, n: int, *, allow_unmatched: bool = False) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise InputError(f"`{name}` must be a 1-d array of vertex ids, got shape {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if (
            np.issubdtype(a.dtype, np.floating)
            and np.all(np.isfinite(a))
            and np.all(a == np.round(a))
        ):
            a = a.astype(np.int64)
        else:
            raise InputError(f"`{name}` must hold integer vertex ids, got dtype {a.dtype}")
    a = a.astype(np.int64, copy=False)
    if a.size:
        lo = -1 if allow_unmatched else 0
        bad = np.flatnonzero((a < lo) | (a >= n))
        if bad.size:
            i = int(bad[0])
            rng = f"-1 (unmatched) or 0..{n - 1}" if allow_unmatched else f"0..{n - 1}"
            raise InputError(
                f"`{name}` has vertex id {int(a[i])} at position {i}, outside {rng} "
                f"({bad.size} such entries)"
            )
    return a


def _edge_graph(shape: Shape) -> sp.csr_matrix:
    """Symmetric CSR edge graph weighted by Euclidean edge length (cached per Shape)."""
    G = _graphs.get(shape)
    if G is None:
        n = shape.n_vertices
        F = shape.F
        i = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
        j = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        key = np.unique(lo * n + hi)  # 1-d unique is much faster than unique(axis=0)
        e0, e1 = key // n, key % n
        keep = e0 != e1
        e0, e1 = e0[keep], e1[keep]
        w = np.linalg.norm(shape.V[e0] - shape.V[e1], axis=1)
        # csgraph drops explicit zeros: keep coincident vertices connected
        tiny = 1e-12 * (float(w.max()) if w.size else 1.0)
        w = np.maximum(w, tiny)
        G = sp.csr_matrix(
            (np.concatenate([w, w]), (np.concatenate([e0, e1]), np.concatenate([e1, e0]))),
            shape=(n, n),
        )
        _graphs[shape] = G
    return G


def _core_pair_geodesic() -> Any:
    try:
        from . import _core  # type: ignore[attr-defined]
    except ImportError:
        return None
    return getattr(_core, "pair_geodesic", None)


def _core_graph(shape: Shape) -> Any:
    """The Rust core's edge graph of ``shape`` (``_core.EdgeGraph``), built once per shape.

    Shape-only: every distance query of a pair (the choice's distortions, the two-way
    check's judgement, the scoring) reads the same graph (0.3 s to build at 500k
    vertices).  Only asked for when the core is there (:func:`_core_pair_geodesic`).
    """
    if "core_edge_graph" not in shape._derived:
        from . import _core  # type: ignore[attr-defined]

        shape._derived["core_edge_graph"] = _core.EdgeGraph(shape.V, shape.F)
    return shape._derived["core_edge_graph"]


# -- geodesic distances ----------------------------------------------------------------
def _pair_geodesic_scipy(shape: Shape, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact edge-graph distances between ``a[i]`` and ``b[i]`` with scipy's Dijkstra.

    Runs Dijkstra only from the unique vertices of the side with fewer unique ids, in
    rounds of growing search radius (``limit``): distances within the radius are exact,
    so most pairs of a good map are settled by a cheap first round; the last round
    has no limit.  The Euclidean distance is a lower bound, so a pair only enters a
    round whose radius can reach it.
    """
    out = np.full(a.shape[0], np.inf)
    if a.size == 0:
        return out
    if np.unique(b).size < np.unique(a).size:
        a, b = b, a
    G = _edge_graph(shape)
    n = shape.n_vertices
    same = a == b
    out[same] = 0.0
    pending = np.flatnonzero(~same)
    lower = np.linalg.norm(shape.V[a] - shape.V[b], axis=1)
    limit = 0.03 * np.sqrt(shape.area)
    block = max(1, _BLOCK // max(n, 1))
    for round_ in range(8):
        if pending.size == 0:
            break
        final = round_ == 7
        # few sources left: one unbounded search each is cheaper than more rounds
        final = final or np.unique(a[pending]).size <= 32
        lim = np.inf if final else limit
        todo = pending if final else pending[lower[pending] <= lim]
        if todo.size:
            src, inv = np.unique(a[todo], return_inverse=True)
            inv = inv.reshape(-1)
            for s0 in range(0, src.size, block):
                sel = (inv >= s0) & (inv < s0 + block)
                D = dijkstra(G, directed=True, indices=src[s0 : s0 + block], limit=lim)
                rows = todo[sel]
                out[rows] = D[inv[sel] - s0, b[rows]]
            pending = pending[~np.isfinite(out[pending])]
        if final:  # what is still infinite lies in another component
            break
        limit *= 2.5
    return out


def pair_geodesic(target: Any, a: Any, b: Any, *, threads: int | None = None) -> np.ndarray:
    """Edge-graph geodesic distance between ``a[i]`` and ``b[i]`` on ``target``.

    Parameters
    ----------
    target : Shape or (V, F)
        The mesh, in its own coordinates (not area-normalised).
    a, b : (m,) int64
        Vertex ids (``0 <= id < n``).
    threads : int, optional
        Threads of the Rust core (all cores by default); ignored by the scipy fallback.

    Returns
    -------
    (m,) float64
        Distances; ``inf`` between different connected components.
    """
    shape = _as_shape(target, "target")
    n = shape.n_vertices
    a = _ids(a, "a", n)
    b = _ids(b, "b", n)
    if a.shape != b.shape:
        raise InputError(
            f"`a` and `b` must have the same length, got {a.shape[0]} and {b.shape[0]}"
        )
    if _core_pair_geodesic() is not None and a.size:
        a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
        d = _core_graph(shape).distances(a, b, threads=threads)
        return np.asarray(d, dtype=np.float64)
    return _pair_geodesic_scipy(shape, a, b)


def geodesic_error(
    target: Any, predicted: Any, truth: Any, *, threads: int | None = None
) -> np.ndarray:
    """Benchmark error of predicted target vertices against the true ones.

    Parameters
    ----------
    target : Shape or (V, F)
        The target mesh in its original coordinates.
    predicted : (m,) int64
        Predicted target vertex ids; ``-1`` marks an unmatched point.
    truth : (m,) int64
        True target vertex ids.
    threads : int, optional
        Threads of the Rust core (default: all cores).

    Returns
    -------
    (m,) float64
        Geodesic distance on the target's edge graph divided by ``sqrt(target.area)``;
        ``inf`` for unmatched points and for predictions in another connected component.

    Raises
    ------
    InputError
        When an id is out of range or the arrays differ in length; the message names
        the argument.
    """
    shape = _as_shape(target, "target")
    n = shape.n_vertices
    p = _ids(predicted, "predicted", n, allow_unmatched=True)
    t = _ids(truth, "truth", n)
    if p.shape != t.shape:
        raise InputError(
            f"`predicted` and `truth` must have the same length, got {p.shape[0]} and {t.shape[0]}"
        )
    err = np.full(p.shape[0], np.inf)
    ok = p >= 0
    if ok.any():
        err[ok] = pair_geodesic(shape, p[ok], t[ok], threads=threads)
    return err / np.sqrt(shape.area)


# -- sampling --------------------------------------------------------------------------
def farthest_point_sampling(
    shape: Any, n: int = 1024, seed_vertex: int = 0, *, candidates: Any = None
) -> np.ndarray:
    """Deterministic geodesic farthest-point sampling on the mesh edge graph.

    The first sample is ``seed_vertex`` (or, when it is not a candidate, the lowest
    candidate id); each next sample is the candidate farthest, along mesh edges, from
    all samples so far, ties going to the lowest vertex id.  A vertex of a connected
    component without a sample is infinitely far, so every component is seeded before
    any is refined.  Each step runs one Dijkstra bounded by the current covering
    radius, which keeps 1024 samples on 12.5k vertices well under a second.

    Parameters
    ----------
    shape : Shape or (V, F)
    n : int
        Number of samples; at most the number of candidates.
    seed_vertex : int
        The first sample.
    candidates : (c,) int64, optional
        Vertices allowed as samples (default: every vertex referenced by a triangle).

    Returns
    -------
    (n,) int64
        Sampled vertex ids, in sampling order.
    """
    s = _as_shape(shape, "shape")
    nv = s.n_vertices
    if candidates is None:
        allowed = s.referenced.copy()
    else:
        allowed = np.zeros(nv, dtype=bool)
        allowed[_ids(candidates, "candidates", nv)] = True
    n_cand = int(allowed.sum())
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"`n` must be a positive integer, got {n!r}")
    if n > n_cand:
        raise InputError(f"`n`={n} exceeds the number of candidate vertices ({n_cand})")
    if isinstance(seed_vertex, bool) or not isinstance(seed_vertex, (int, np.integer)):
        raise InputError(f"`seed_vertex` must be an integer vertex id, got {seed_vertex!r}")
    if not 0 <= seed_vertex < nv:
        raise InputError(f"`seed_vertex`={seed_vertex} is outside 0..{nv - 1}")
    cur = int(seed_vertex) if allowed[seed_vertex] else int(np.flatnonzero(allowed)[0])
    G = _edge_graph(s)
    # distance to the samples so far; -inf marks vertices that are never chosen
    score_ = np.where(allowed, np.inf, -np.inf)
    out = np.empty(n, dtype=np.int64)
    radius = np.inf
    for i in range(n):
        out[i] = cur
        # only candidates closer to `cur` than the covering radius change
        di = dijkstra(G, directed=True, indices=cur, limit=radius)
        np.minimum(score_, di, out=score_)
        score_[cur] = -np.inf
        if i + 1 < n:
            cur = int(np.argmax(score_))
            radius = float(score_[cur])
            if radius == -np.inf:  # pragma: no cover - guarded by n <= n_cand
                raise InputError("farthest_point_sampling ran out of candidates")
    return out


# -- scoring ---------------------------------------------------------------------------
def _finite_mean(x: np.ndarray) -> float:
    f = x[np.isfinite(x)]
    return float(f.mean()) if f.size else float("nan")


@dataclass(frozen=True)
class Score:
    """A map scored against ground truth.

    Attributes
    ----------
    points : (m,) int64
        Evaluated source vertices.
    truth : (m,) int64
        Their true target vertices.
    errors : (m,) float64
        Direct geodesic errors (``inf`` = unmatched).
    sym_points : (s,) int64 or None
        Source vertices evaluated against the mirrored truth: the same as ``points``
        when the mirrored truth is given per point (``.vts``), the feature points when
        it is known only there (Princeton ``.pid``/``.sym.info``).
    sym_errors : (s,) float64 or None
        Errors against the mirrored truth at ``sym_points``.
    sym_direct_errors : (s,) float64 or None
        Direct errors at ``sym_points`` (what ``sym_errors`` is compared with).
    mean : float
        Mean direct error over matched points (never forgiving flips).
    median : float
        Median direct error (unmatched points count as infinite).
    frac_below : dict[float, float]
        Fraction of points with error ``<=`` 0.05, 0.1 and 0.25.
    sym_mean : float or None
        Mean error against the mirrored truth.
    flipped : bool
        ``sym_mean < FLIP_RATIO * mean(sym_direct_errors)``.
    n_points : int
        Number of evaluated points.
    n_unmatched : int
        Points with infinite error.
    """

    points: np.ndarray
    truth: np.ndarray
    errors: np.ndarray
    mean: float
    median: float
    frac_below: dict[float, float]
    n_points: int
    n_unmatched: int
    sym_points: np.ndarray | None = None
    sym_errors: np.ndarray | None = None
    sym_direct_errors: np.ndarray | None = None
    sym_mean: float | None = None
    flipped: bool = False

    def curve(self, thresholds: Any) -> np.ndarray:
        """Fraction of points with error ``<=`` each threshold, same shape as ``thresholds``."""
        t = np.asarray(thresholds, dtype=np.float64)
        e = np.sort(self.errors)
        if e.size == 0:
            return np.zeros_like(t)
        return np.searchsorted(e, t, side="right") / e.size

    def summary(self) -> dict[str, Any]:
        """Return the scalar fields as a JSON-friendly dict (non-finite numbers become None)."""

        def num(x: float | None) -> float | None:
            return float(x) if x is not None and np.isfinite(x) else None

        return {
            "n_points": self.n_points,
            "n_unmatched": self.n_unmatched,
            "mean": num(self.mean),
            "median": num(self.median),
            "frac_below": {str(k): float(v) for k, v in self.frac_below.items()},
            "sym_mean": num(self.sym_mean),
            "flipped": bool(self.flipped),
        }


def _truth_rows(
    truth: Any, n_source: int, n_target: int, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """Normalise a ground truth to row-paired ``(source_ids, target_ids)``."""
    if hasattr(truth, "source_ids") and hasattr(truth, "target_ids"):
        src, tgt = truth.source_ids, truth.target_ids
    elif isinstance(truth, tuple) and len(truth) == 2:
        src, tgt = truth
    else:
        dense = _ids(truth, name, n_target, allow_unmatched=True)
        if dense.shape[0] != n_source:
            raise InputError(
                f"`{name}` as a per-source-vertex array must have length {n_source} "
                f"(the source's vertex count), got {dense.shape[0]}"
            )
        src = np.flatnonzero(dense >= 0)
        tgt = dense[src]
    src = _ids(src, f"{name} source ids", n_source)
    tgt = _ids(tgt, f"{name} target ids", n_target)
    if src.shape != tgt.shape:
        raise InputError(
            f"`{name}`: source and target ids differ in length ({src.shape[0]} vs {tgt.shape[0]})"
        )
    return src, tgt


def _first_rows(src: np.ndarray, want: np.ndarray, name: str) -> np.ndarray:
    """Index of the first row of ``src`` holding each vertex of ``want``."""
    uniq, first = np.unique(src, return_index=True)
    pos = np.searchsorted(uniq, want)
    pos = np.minimum(pos, uniq.size - 1)
    bad = np.flatnonzero(uniq[pos] != want) if uniq.size else np.arange(want.size)
    if bad.size:
        raise InputError(
            f"`{name}`: source vertex {int(want[bad[0]])} has no ground truth "
            f"({bad.size} such points)"
        )
    return first[pos]


def score(
    source: Any,
    target: Any,
    map: Any,
    truth: Any,
    *,
    sym_truth: Any = None,
    points: Any = None,
    n_samples: int = 1024,
    threads: int | None = None,
) -> Score:
    """Score a vertex map against ground truth, directly and against the mirrored truth.

    Parameters
    ----------
    source, target : Shape or (V, F)
        The matched meshes (original coordinates).
    map : (n_source,) int64
        Target vertex id of every source vertex (``-1`` = unmatched).
    truth : GroundTruth, (n_source,) int64 or (source_ids, target_ids)
        Ground truth: a :class:`hkmatch.groundtruth.GroundTruth`, a dense array (``-1``
        where unknown), or row-paired arrays (source vertex ``source_ids[k]``
        corresponds to target vertex ``target_ids[k]``; sparse truth is allowed).
    sym_truth : same forms, optional
        The mirrored ground truth.  Defaults to the ``GroundTruth``'s own.  Row-paired
        mirrored truth on the same source ids as ``truth`` is evaluated on the same
        points; otherwise on all of its own source ids (e.g. feature points).
    points : None, "fps", "all" or (p,) int64
        Evaluation points.  ``None``/``"fps"``: ``n_samples`` geodesic farthest-point
        samples among the source vertices with a known counterpart (all of them when
        there are no more than ``n_samples``), seeded at the lowest such vertex;
        ``"all"``: every row of the truth; an array: those source vertices (each must
        have a known counterpart).
    n_samples : int
        Number of farthest-point samples (the benchmark uses 1024).
    threads : int, optional
        Threads for the geodesic computation.

    Returns
    -------
    Score
    """
    src_shape = _as_shape(source, "source")
    tgt_shape = _as_shape(target, "target")
    ns, nt = src_shape.n_vertices, tgt_shape.n_vertices
    f = _ids(map, "map", nt, allow_unmatched=True)
    if f.shape[0] != ns:
        raise InputError(f"`map` must have one entry per source vertex ({ns}), got {f.shape[0]}")
    t_src, t_tgt = _truth_rows(truth, ns, nt, "truth")
    if t_src.size == 0:
        raise InputError("`truth` has no known correspondence")

    gt_sym = sym_truth
    gt_sym_src = None
    if gt_sym is None and getattr(truth, "sym_target_ids", None) is not None:
        gt_sym = truth.sym_target_ids
        gt_sym_src = getattr(truth, "sym_source_ids", None)
        gt_sym = (t_src if gt_sym_src is None else gt_sym_src, gt_sym)

    # evaluation rows
    if isinstance(points, str):
        if points not in ("fps", "all"):
            raise InputError(
                f"`points` must be None, 'fps', 'all' or an array of ids, got {points!r}"
            )
    if points is None or (isinstance(points, str) and points == "fps"):
        cand = np.unique(t_src)
        if cand.size <= n_samples:
            rows = np.arange(t_src.size)
        else:
            key = (int(n_samples), int(cand.size), hash(cand.tobytes()))
            cache = _samples.setdefault(src_shape, {})
            if key not in cache:
                cache[key] = farthest_point_sampling(
                    src_shape, n_samples, int(cand[0]), candidates=cand
                )
            pts = cache[key]
            rows = _first_rows(t_src, pts, "points")
    elif isinstance(points, str):
        rows = np.arange(t_src.size)
    else:
        rows = _first_rows(t_src, _ids(points, "points", ns), "points")
    pts, tru = t_src[rows], t_tgt[rows]

    # mirrored truth
    sym_pts = sym_tru = sym_dir_tru = None
    if gt_sym is not None:
        s_src, s_tgt = _truth_rows(gt_sym, ns, nt, "sym_truth")
        if s_src.shape == t_src.shape and np.array_equal(s_src, t_src):
            sym_pts, sym_tru, sym_dir_tru = pts, s_tgt[rows], tru
        else:
            # direct truth at the mirrored truth's own points, where known
            uniq, first = np.unique(t_src, return_index=True)
            pos = np.minimum(np.searchsorted(uniq, s_src), uniq.size - 1)
            known = uniq[pos] == s_src
            sym_pts, sym_tru = s_src[known], s_tgt[known]
            sym_dir_tru = t_tgt[first[pos[known]]]

    # all geodesics in one call
    parts_p = [f[pts]]
    parts_t = [tru]
    if sym_pts is not None and sym_tru is not None and sym_dir_tru is not None:
        parts_p += [f[sym_pts], f[sym_pts]]
        parts_t += [sym_tru, sym_dir_tru]
    err_all = geodesic_error(
        tgt_shape, np.concatenate(parts_p), np.concatenate(parts_t), threads=threads
    )
    m = pts.size
    errors = err_all[:m]
    n_unmatched = int(np.count_nonzero(~np.isfinite(errors)))
    frac = {th: float(np.mean(errors <= th)) for th in THRESHOLDS}
    sym_errors = sym_direct = None
    sym_mean = None
    flipped = False
    if sym_pts is not None:
        k = sym_pts.size
        sym_errors = err_all[m : m + k]
        sym_direct = err_all[m + k :]
        if k:
            sym_mean = _finite_mean(sym_errors)
            ref = _finite_mean(sym_direct)
            flipped = bool(
                np.isfinite(sym_mean) and np.isfinite(ref) and sym_mean < FLIP_RATIO * ref
            )
    return Score(
        points=pts,
        truth=tru,
        errors=errors,
        mean=_finite_mean(errors),
        median=float(np.median(errors)),
        frac_below=frac,
        n_points=int(m),
        n_unmatched=n_unmatched,
        sym_points=sym_pts,
        sym_errors=sym_errors,
        sym_direct_errors=sym_direct,
        sym_mean=sym_mean,
        flipped=flipped,
    )
