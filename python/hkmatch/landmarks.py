"""Candidate landmark sets: several feature pairs at once, consistent with each other.

One landmark pair leaves a human body's left/right, and two leave its legs, free
(an arm landmark says nothing about which leg is which).  So the automatic search
proposes *sets* of ``m`` pairs: ``m`` source features spread over the shape
(farthest-point order in biharmonic distance, starting from the feature whose best
single-landmark energy is lowest — one per extremity on a body or an animal), for
each of them the few target features of lowest single-landmark energy that are
not near one another, and every injective combination of those, ranked by how
well it preserves the biharmonic distances between the landmarks.  The best
combinations are then scored with the paper's heat-kernel-map energy on all their
landmarks (:func:`hkmatch.matching.match`, step 5).

The biharmonic distance (Lipman, Rustamov and Funkhouser 2010),
``d(x, y)² = Σ_i (φ_i(x) − φ_i(y))² / λ_i²``, comes from the spectrum already
computed, is smooth, insensitive to the triangulation and nearly geodesic at the
scale of a body's extremities; on shapes scaled to area 1 it is comparable
between shapes.
"""

from __future__ import annotations

import itertools

import numpy as np

from .shape import Spectrum

__all__ = ["biharmonic_distances", "landmark_sets"]

#: source landmarks per candidate set (one per extremity of a body: 2 hands, 2 feet)
SET_SIZE = 4
#: target candidates per source landmark
PER_LANDMARK = 4
#: combinations kept (by distance consistency) for the energy of all their landmarks
MAX_SETS = 64


def biharmonic_distances(spectrum: Spectrum, ids: np.ndarray) -> np.ndarray:
    """Biharmonic distances between the vertices ``ids``, ``(a, a)`` float64.

    Zero eigenvalues (one per connected component) are left out.
    """
    lam = spectrum.evals
    nz = lam > lam.max() * 1e-9 if lam.size else lam > 0
    X = spectrum.evecs[np.asarray(ids, dtype=np.int64)][:, nz] / lam[nz]
    sq = np.einsum("ij,ij->i", X, X)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (X @ X.T)
    return np.sqrt(np.maximum(d2, 0.0))


def _spread(dist: np.ndarray, first: int, m: int) -> tuple[list[int], float]:
    """Farthest-point order from ``first``; the last spacing (inf for a single point)."""
    chosen = [first]
    dmin = dist[first].copy()
    spacing = np.inf
    while len(chosen) < min(m, len(dist)):
        j = int(np.argmax(dmin))
        if dmin[j] <= 0:
            break
        spacing = float(dmin[j])
        chosen.append(j)
        dmin = np.minimum(dmin, dist[j])
    return chosen, spacing


def landmark_sets(
    e1: np.ndarray,
    P: np.ndarray,
    Q: np.ndarray,
    Bs: np.ndarray,
    Bt: np.ndarray,
    *,
    set_size: int = SET_SIZE,
    per_landmark: int = PER_LANDMARK,
    max_sets: int = MAX_SETS,
    exclude_identity: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate sets of landmark pairs, most distance-consistent first.

    Parameters
    ----------
    e1 : (|P|, |Q|) float64
        Single-landmark energies ``E(p, q)`` (inf for excluded pairs).
    P, Q : (|P|,), (|Q|,) int64
        Source and target feature vertex ids.
    Bs, Bt : (|P|, |P|), (|Q|, |Q|) float64
        Biharmonic distances between the features of each shape.
    set_size, per_landmark, max_sets : int
        Landmarks per set, target candidates per source landmark, sets returned.
    exclude_identity : bool
        Drop sets whose every pair is ``(p, p)`` (a shape matched to itself).

    Returns
    -------
    sets : (s, m, 2) int64
        Landmark pairs (source, target vertex ids) of each candidate set.
    inconsistency : (s,) float64
        Sum over landmark pairs of the relative biharmonic distance discrepancy.
    """
    best = np.min(e1, axis=1)
    first = int(np.argmin(best))
    # no more landmarks than the target has features: an injective set of more does not
    # exist (a target with 3 features against a source with 4 would give no set)
    src, spacing = _spread(Bs, first, min(set_size, len(Q)))
    # target candidates of one source landmark must be at least half the spacing
    # of the source landmarks apart, so that they stand for different parts
    radius = 0.5 * spacing if np.isfinite(spacing) else 0.0
    options = []
    for a in src:
        picks: list[int] = []
        for c in np.argsort(e1[a], kind="stable").tolist():
            if not np.isfinite(e1[a, c]):
                break
            if all(Bt[c, d] >= radius for d in picks):
                picks.append(int(c))
            if len(picks) >= per_landmark:
                break
        options.append(picks or [int(np.argmin(e1[a]))])
    ds = Bs[np.ix_(src, src)]
    iu = np.triu_indices(len(src), 1)
    scored = []
    for qs in itertools.product(*options):
        if len(set(qs)) < len(qs):
            continue
        if exclude_identity and all(P[a] == Q[c] for a, c in zip(src, qs)):
            continue
        dt = Bt[np.ix_(qs, qs)]
        den = np.maximum(np.maximum(ds[iu], dt[iu]), 1e-300)
        scored.append((float(np.sum(np.abs(ds[iu] - dt[iu]) / den)), qs))
    scored.sort(key=lambda x: x[0])  # stable: ties keep the product order
    scored = scored[:max_sets]
    # pairs of a set in the order of their source ids: a set does not depend on the
    # order the spread produced (which near-equal energies can change)
    by_id = np.argsort(P[src], kind="stable")
    sets = np.array(
        [[[P[src[i]], Q[qs[i]]] for i in by_id] for _, qs in scored], dtype=np.int64
    ).reshape(len(scored), len(src), 2)
    return sets, np.array([s for s, _ in scored], dtype=np.float64)
