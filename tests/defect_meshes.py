"""Generated defective copies of a clean mesh (for tests/test_defects.py and benchmarks).

Every builder takes a clean ``(V, F)`` with ``n`` vertices and returns ``(V2, F2)``
whose first ``n`` vertices are the originals, at the same ids, so a map to a
permuted copy of the clean mesh can be scored against the known truth.  Extra
vertices (copies, floating pieces) come after them; a copy of vertex ``i`` is
vertex ``n + i`` where the builder says so.
"""

from __future__ import annotations

import numpy as np


def duplicated_seam(V: np.ndarray, F: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two coincident copies of the vertex set; the faces beyond a plane use the copy.

    As exporters do along texture seams: the file has ``2n`` vertices, vertex
    ``n + i`` coincides with vertex ``i``, and the faces whose centroid lies beyond
    the median plane along ``axis`` use the copies, so the surface is cut in two
    along that plane (and the copies of vertices the cut does not touch are unused).
    """
    n = len(V)
    c = V[F].mean(axis=1)[:, axis]
    beyond = c > np.median(c)
    F2 = F.copy()
    F2[beyond] += n
    return np.vstack([V, V]), F2


def duplicated_random(V: np.ndarray, F: np.ndarray, seed: int = 0):
    """Two coincident copies of the vertex set; every face picks one at random."""
    n = len(V)
    rng = np.random.default_rng(seed)
    F2 = F + n * rng.integers(0, 2, len(F))[:, None]
    return np.vstack([V, V]), F2


def floating_tetrahedron(V: np.ndarray, F: np.ndarray, size: float = 0.01, offset: float = 3.0):
    """A 4-triangle tetrahedron (``size`` × the bounding box) far from the mesh."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    d = float(np.max(hi - lo))
    T = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64) * size * d
    T += hi + offset * d
    n = len(V)
    tf = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]) + n
    return np.vstack([V, T]), np.vstack([F, tf])


def duplicate_faces(V: np.ndarray, F: np.ndarray, fraction: float = 0.1, seed: int = 0):
    """A tenth of the faces written twice (half of those with reversed winding)."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(F), int(fraction * len(F)), replace=False)
    extra = F[pick].copy()
    extra[::2] = extra[::2, ::-1]
    return V, np.vstack([F, extra])


def flipped_winding(V: np.ndarray, F: np.ndarray, fraction: float = 0.3, seed: int = 0):
    """30 % of the faces with reversed winding (inconsistent orientation)."""
    rng = np.random.default_rng(seed)
    F2 = F.copy()
    pick = rng.random(len(F)) < fraction
    F2[pick] = F2[pick, ::-1]
    return V, F2


def nonmanifold_fin(V: np.ndarray, F: np.ndarray):
    """A fin: one extra triangle on an existing edge (3 faces on it), apex off the surface."""
    a, b = int(F[0, 0]), int(F[0, 1])
    e = np.linalg.norm(V[a] - V[b])
    normal = np.cross(V[F[0, 1]] - V[F[0, 0]], V[F[0, 2]] - V[F[0, 0]])
    normal /= np.linalg.norm(normal)
    apex = (V[a] + V[b]) / 2 + e * normal
    n = len(V)
    return np.vstack([V, apex]), np.vstack([F, [[a, b, n]]])


def bowtie(V: np.ndarray, F: np.ndarray):
    """A small triangle pair touching the mesh at one vertex only (non-manifold vertex)."""
    a = int(F[0, 0])
    e = float(np.linalg.norm(V[F[0, 1]] - V[a]))
    n = len(V)
    P = V[a] + e * np.array([[1.0, 1.0, 2.0], [1.0, -1.0, 2.0]])
    return np.vstack([V, P]), np.vstack([F, [[a, n, n + 1]]])


def flip_edges(V: np.ndarray, F: np.ndarray, fraction: float = 0.2, seed: int = 0) -> np.ndarray:
    """Flip a random ``fraction`` of the interior edges (no two in one triangle)."""
    rng = np.random.default_rng(seed)
    F = F.copy()
    he = {}
    for f, tri in enumerate(F.tolist()):
        for c in range(3):
            a, b = tri[c], tri[(c + 1) % 3]
            he.setdefault((min(a, b), max(a, b)), []).append((f, c))
    edges = {e for e in he}
    interior = [e for e, v in he.items() if len(v) == 2]
    order = rng.permutation(len(interior))[: int(fraction * len(interior)) * 2]
    used = np.zeros(len(F), dtype=bool)
    done = 0
    for i in order:
        if done >= fraction * len(interior):
            break
        (f, cf), (g, cg) = he[interior[i]]
        if used[f] or used[g]:
            continue
        a, b = F[f, cf], F[f, (cf + 1) % 3]
        c = F[f, (cf + 2) % 3]  # apex of f
        d = F[g, (cg + 2) % 3]  # apex of g
        if c == d or (min(c, d), max(c, d)) in edges:
            continue
        F[f] = (a, d, c)  # f was (a, b, c); g was (b, a, d)
        F[g] = (b, c, d)
        edges.add((min(c, d), max(c, d)))
        used[f] = used[g] = True
        done += 1
    return F


VARIANTS = {
    "clean": lambda V, F: (V, F),
    "dup-seam": duplicated_seam,
    "dup-random": duplicated_random,
    "floating-tet": floating_tetrahedron,
    "dup-faces": duplicate_faces,
    "flipped-30%": flipped_winding,
    "fin": nonmanifold_fin,
    "bowtie": bowtie,
}
