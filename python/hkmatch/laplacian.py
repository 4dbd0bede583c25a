"""Cotangent Laplacian and lumped mass matrix of a triangle mesh (vectorised)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["cotangent_laplacian", "degenerate_faces", "face_areas", "mass_matrix"]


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
    e1 = V[F[:, 1]] - V[F[:, 0]]
    e2 = V[F[:, 2]] - V[F[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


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
