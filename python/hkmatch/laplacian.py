"""Cotangent Laplacian and lumped mass matrix of a triangle mesh (vectorised)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["cotangent_laplacian", "degenerate_faces", "face_areas", "face_normals", "mass_matrix"]


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area of every triangle.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions.
    F : (m, 3) int64
        Triangles as vertex ids.

    Returns
    -------
    (m,) float64
        Triangle areas (zero for degenerate triangles).
    """
    # the same operations in the same order as ``0.5 * norm(face_normals(V, F), axis=1)``,
    # 3x faster on the columns
    cx, cy, cz = _cross_columns(V, F)
    return 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz)


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``(V[j] − V[i]) × (V[k] − V[i])`` of every triangle ``(i, j, k)``, ``(m, 3)``.

    Not normalised: its length is twice the triangle's area (zero when degenerate).
    Bit for bit ``np.cross`` of the two edges.
    """
    return np.stack(_cross_columns(V, F), axis=1)


def _cross_columns(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three coordinates of :func:`face_normals`, from contiguous columns.

    The operations of ``np.cross`` of the two edges in the same order, without its copies.
    """
    X, Y, Z = np.ascontiguousarray(np.asarray(V, dtype=np.float64).T)
    i, j, k = np.ascontiguousarray(np.asarray(F).T)
    ax, ay, az = X[i], Y[i], Z[i]
    ux, uy, uz = X[j] - ax, Y[j] - ay, Z[j] - az
    vx, vy, vz = X[k] - ax, Y[k] - ay, Z[k] - az
    return uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx


def degenerate_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Triangles whose area is negligible against their squared longest edge.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    (m,) bool
        True for zero-area (collinear or coincident) triangles.
    """
    double_area = 2.0 * face_areas(V, F)
    edges_sq = [
        np.sum((V[F[:, (c + 2) % 3]] - V[F[:, (c + 1) % 3]]) ** 2, axis=1) for c in range(3)
    ]
    longest_sq = np.maximum.reduce(edges_sq)
    return ~(double_area > 1e-12 * longest_sq) | (longest_sq == 0)


def _cotangents(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, int]:
    """Cotangent of the angle at each corner, (m, 3); degenerate corners give 0.

    Returns the cotangents and the number of degenerate (zero-area) triangles.
    """
    cots = np.zeros((F.shape[0], 3))
    double_area = 2.0 * face_areas(V, F)
    degenerate = degenerate_faces(V, F)
    ok = ~degenerate
    for c in range(3):
        a = V[F[:, (c + 1) % 3]] - V[F[:, c]]
        b = V[F[:, (c + 2) % 3]] - V[F[:, c]]
        dot = np.einsum("ij,ij->i", a, b)
        cots[ok, c] = dot[ok] / double_area[ok]
    return cots, int(np.count_nonzero(degenerate))


def cotangent_laplacian(V: np.ndarray, F: np.ndarray) -> tuple[sp.csr_matrix, int]:
    """Cotangent stiffness matrix (positive semi-definite).

    ``L[i, j] = -(cot α_ij + cot β_ij) / 2`` for an edge ij, ``L[i, i] = -Σ_j L[i, j]``.
    Zero-area triangles contribute nothing (their cotangents are undefined), so
    the matrix never holds inf or NaN.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    L : (n, n) scipy.sparse.csr_matrix
        The stiffness matrix.
    n_degenerate : int
        How many triangles were degenerate and skipped.
    """
    n = V.shape[0]
    cots, n_bad = _cotangents(V, F)
    # the corner c is opposite the edge (c+1, c+2)
    i = np.concatenate([F[:, (c + 1) % 3] for c in range(3)])
    j = np.concatenate([F[:, (c + 2) % 3] for c in range(3)])
    w = 0.5 * np.concatenate([cots[:, c] for c in range(3)])
    off = sp.coo_matrix((-w, (i, j)), shape=(n, n))
    off = off + off.T
    diag = -np.asarray(off.sum(axis=1)).ravel()
    L = (off + sp.diags(diag)).tocsr()
    L.sum_duplicates()
    return L, n_bad


def mass_matrix(V: np.ndarray, F: np.ndarray) -> sp.dia_matrix:
    """Lumped (barycentric) mass matrix: a third of the incident triangle areas.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    (n, n) scipy.sparse.dia_matrix
        Diagonal mass matrix.
    """
    areas = face_areas(V, F)
    m = np.bincount(F.ravel(), weights=np.repeat(areas / 3.0, 3), minlength=V.shape[0])
    return sp.diags(m)


#: boundary loops at most this long (in units of sqrt(area)) are holes, and are closed
#: for the Laplacian (:func:`filled_laplacian`); longer ones are the shape's own
#: boundary.  A round hole of radius 0.08 sqrt(area) has this perimeter; TOSCA's cats
#: and dogs have two holes of 0.077 each.
HOLE_PERIMETER = 0.5


def boundary_loops(V: np.ndarray, F: np.ndarray) -> list[np.ndarray]:
    """The closed boundary loops of a triangle mesh, each in the faces' orientation.

    A boundary edge is an edge of exactly one face, directed as in that face.  Loops
    through a vertex with more than one outgoing boundary edge (a non-manifold
    boundary), or that do not close, are left out.
    """
    if len(F) == 0:
        return []
    n = len(V)
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64)
    und = np.minimum(E[:, 0], E[:, 1]) * n + np.maximum(E[:, 0], E[:, 1])
    order = np.argsort(und, kind="stable")
    srt = und[order]
    first = np.r_[True, srt[1:] != srt[:-1]]
    last = np.r_[srt[1:] != srt[:-1], True]
    bnd = E[order[first & last]]  # undirected edges used once
    if len(bnd) == 0:
        return []
    out_deg = np.bincount(bnd[:, 0], minlength=n)
    nxt = np.full(n, -1, dtype=np.int64)
    nxt[bnd[:, 0]] = bnd[:, 1]
    seen = np.zeros(n, dtype=bool)
    loops = []
    for s in np.unique(bnd[:, 0]):
        if seen[s]:
            continue
        loop, c, ok = [int(s)], int(nxt[s]), out_deg[s] == 1
        seen[s] = True
        while c != s and c >= 0 and not seen[c]:
            ok &= out_deg[c] == 1
            loop.append(c)
            seen[c] = True
            c = int(nxt[c])
        if ok and c == s and len(loop) >= 3:
            loops.append(np.array(loop, dtype=np.int64))
    return loops


def hole_loops(
    V: np.ndarray, F: np.ndarray, max_perimeter: float = HOLE_PERIMETER
) -> list[np.ndarray]:
    """The boundary loops of ``(V, F)`` no longer than ``max_perimeter`` sqrt(area)."""
    loops = boundary_loops(V, F)
    if not loops:
        return []
    scale = np.sqrt(face_areas(V, F).sum())
    if not scale > 0:
        return []
    length = [float(np.linalg.norm(V[lp] - V[np.roll(lp, -1)], axis=1).sum()) for lp in loops]
    return [lp for lp, n in zip(loops, length) if n <= max_perimeter * scale]


def filled_laplacian(
    V: np.ndarray, F: np.ndarray, loops: list[np.ndarray]
) -> tuple[sp.csr_matrix, sp.dia_matrix]:
    """Cotangent stiffness and lumped mass of the mesh with its hole ``loops`` closed.

    Each loop gets a fan of triangles to a new vertex at its centroid; the new vertices
    are then eliminated (the Schur complement of the stiffness, i.e. every new vertex
    takes the harmonic mean of its loop, and its mass goes to the loop by the same
    weights), so ``L`` and ``M`` stay ``n x n`` on the original vertices.  A hole then
    changes the spectrum by about the area it misses instead of by a free (Neumann)
    boundary through the middle of the surface: on SCAPE pairs with four holes of radius
    0.03 sqrt(area) punched into both shapes, mean error 0.0335 -> 0.0259 (0.0258
    without holes).  A loop whose fan has no positive total weight stays open.
    """
    n = len(V)
    if not loops:
        return cotangent_laplacian(V, F)[0], mass_matrix(V, F)
    fans, cents = [], []
    for j, lp in enumerate(loops):
        # the boundary edge a -> b is a face's; the fan's face runs b -> a
        fans.append(np.stack([np.roll(lp, -1), lp, np.full(len(lp), n + j)], axis=1))
        cents.append(V[lp].mean(axis=0))
    Va = np.concatenate([V, np.array(cents)])
    Fa = np.concatenate([F, *fans]).astype(np.int64)
    La, _ = cotangent_laplacian(Va, Fa)
    ma = mass_matrix(Va, Fa).diagonal()
    La = La.tocsc()
    A, B = La[:n, :n], La[:n, n:]  # B: loop vertices x new vertices (the fans' weights)
    d = La[n:, n:].diagonal()
    keep = d > 0
    if not keep.all():  # a fan without positive weight: that loop stays open
        return filled_laplacian(V, F, [lp for lp, k in zip(loops, keep) if k])
    Dinv = sp.diags(1.0 / d)
    L = (A - B @ Dinv @ B.T).tocsr()
    # the new vertices' mass, spread over their loops by the interpolation weights
    P = (-(B @ Dinv)).tocsr()  # n x h, every column sums to 1
    P.data = np.maximum(P.data, 0.0)
    colsum = np.asarray(P.sum(axis=0)).ravel()
    colsum[colsum == 0] = 1.0
    m = ma[:n] + P @ (ma[n:] / colsum)
    L.sum_duplicates()
    return L, sp.diags(m)
