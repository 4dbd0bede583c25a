"""Rust core of hkmatch (exact L∞ and L2 search, heat-kernel maps, landmark search, geodesics).

All array arguments must be C-contiguous numpy arrays of the stated dtype
(float64 or int64); anything else raises ``ValueError`` naming the argument.
``threads=None`` uses rayon's global pool, ``threads=n`` a dedicated pool of
``n >= 1`` threads. Results do not depend on the number of threads.
"""

from typing import Literal, final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Cholesky",
    "EdgeGraph",
    "__version__",
    "csr_matmul",
    "heat_kernel_map",
    "l2_descend",
    "l2_groups",
    "l2_nearest",
    "l2_nearest_grouped",
    "landmark_energies",
    "linf_nearest",
    "orientation_operators",
    "pair_geodesic",
    "propagate",
]

__version__: str

def linf_nearest(
    query: NDArray[np.float64],
    data: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
    threads: int | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Exact L∞ nearest neighbour of each row of ``query`` (n, d) among ``data`` (m, d).

    With ``weights`` (d,), distances are ``max_j |w_j q_j - w_j x_j|``.
    Returns ``(index (n,) int64, distance (n,) float64)``; ties go to the lowest index.
    """

def l2_nearest(
    query: NDArray[np.float64],
    data: NDArray[np.float64],
    threads: int | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Euclidean nearest neighbour of each row of ``query`` (n, d) among ``data`` (m, d).

    Returns ``(index (n,) int64, distance (n,) float64)``; ties go to the lowest index
    (exact up to near-ties within single-precision rounding of more than four rows).
    """

def l2_groups(
    data: NDArray[np.float64],
    groups: int,
) -> NDArray[np.int64]:
    """Group of every row of ``data`` (m, d): greedy farthest-point centres, nearest centre."""

def l2_nearest_grouped(
    query: NDArray[np.float64],
    data: NDArray[np.float64],
    starts: NDArray[np.int64],
    threads: int | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Exact nearest row of ``data`` (m, d; group k is rows ``starts[k]:starts[k+1]``).

    Returns ``(index (n,) int64, distance (n,) float64)``, exact in double precision,
    ties to the lowest index; groups are skipped by a centroid-radius bound.
    """

def l2_descend(
    query: NDArray[np.float64],
    data: NDArray[np.float64],
    nbr: NDArray[np.int64],
    start: NDArray[np.int64],
    threads: int | None = None,
) -> NDArray[np.int64]:
    """Greedy descent from ``start`` (n,) on the graph ``nbr`` (m, w) towards the nearest row.

    Each query (n, d) moves to the closest of ``nbr[cur]`` while strictly closer (ties to
    the earlier id in the row); returns where each stopped.  ``data`` (m, D) may have
    more columns than the queries: only its first d are compared.
    """

def heat_kernel_map(
    evecs: NDArray[np.float64],
    evals: NDArray[np.float64],
    times: NDArray[np.float64],
    landmarks: NDArray[np.int64],
    hks: bool = False,
    threads: int | None = None,
) -> NDArray[np.float64]:
    """Heat-kernel map, shape (n, L*T + (T if hks else 0)).

    Column ``l*T + j``: ``t_j * sum_i exp(-t_j λ_i) φ_i(p_l) φ_i(x)``; with ``hks``
    a last block ``t_j * sum_i exp(-t_j λ_i) φ_i(x)**2``.
    """

def landmark_energies(
    src_evecs: NDArray[np.float64],
    src_evals: NDArray[np.float64],
    tgt_evecs: NDArray[np.float64],
    tgt_evals: NDArray[np.float64],
    times: NDArray[np.float64],
    candidates: NDArray[np.int64],
    sample: NDArray[np.int64] | None = None,
    hks: bool = False,
    threads: int | None = None,
) -> NDArray[np.float64]:
    """Energies ``E_r = sum_{x in sample} min_y ||Φ_src(x) - Φ_tgt(y)||_∞**2``, shape (c,).

    ``candidates`` (c, L, 2): ``[r, l] = (source vertex, target vertex)``. Both shapes
    use their first ``min(k, k2)`` eigenpairs.
    """

def propagate(
    src_evecs: NDArray[np.float64],
    src_evals: NDArray[np.float64],
    tgt_evecs: NDArray[np.float64],
    tgt_evals: NDArray[np.float64],
    times: NDArray[np.float64],
    landmarks: NDArray[np.int64],
    hks: bool = False,
    query: NDArray[np.int64] | None = None,
    threads: int | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Dense map: L∞-nearest target vertex of each source vertex (or of each ``query`` id).

    ``landmarks`` (L, 2) ``(source, target)`` pairs; returns ``(index, distance)``.
    """

def pair_geodesic(
    V: NDArray[np.float64],
    F: NDArray[np.int64],
    sources: NDArray[np.int64],
    targets: NDArray[np.int64],
    threads: int | None = None,
) -> NDArray[np.float64]:
    """Edge-graph shortest-path distance from ``sources[r]`` to ``targets[r]`` (inf if none)."""

@final
class EdgeGraph:
    """A mesh's edge graph (V (n, 3) float64, F (m, 3) int64), built once for many calls.

    ``ValueError`` for malformed or non-finite input, as :func:`pair_geodesic`.
    """

    def __new__(cls, V: NDArray[np.float64], F: NDArray[np.int64]) -> EdgeGraph: ...
    @property
    def n_vertices(self) -> int:
        """Number of vertices."""
    def distances(
        self,
        sources: NDArray[np.int64],
        targets: NDArray[np.int64],
        threads: int | None = None,
    ) -> NDArray[np.float64]:
        """:func:`pair_geodesic` on this graph, the same bits."""

@final
class Cholesky:
    """Sparse Cholesky factor of a symmetric positive definite matrix (supernodal).

    Built from the compressed sparse column arrays ``indptr`` (n + 1,), ``indices``
    (nnz,) int64 (strictly increasing within a column) and ``data`` (nnz,) float64;
    only the lower triangle is read. ``ordering``: "amd" (approximate minimum
    degree), "nested-dissection" (breadth-first rings) or "auto" (nested dissection
    from 30,000 unknowns on). ``ValueError`` for malformed or non-finite input, an
    unknown ordering and a matrix that is not positive definite.
    """

    def __new__(
        cls,
        indptr: NDArray[np.int64],
        indices: NDArray[np.int64],
        data: NDArray[np.float64],
        *,
        ordering: Literal["auto", "amd", "nested-dissection"] = "auto",
    ) -> Cholesky: ...
    @property
    def n(self) -> int:
        """Order of the matrix."""
    @property
    def factor_len(self) -> int:
        """Stored values of the factor (float64 words)."""
    def solve_in_place(self, b: NDArray[np.float64], threads: int | None = None) -> None:
        """Overwrite each row of ``b`` (r, n), writeable and C-contiguous, with ``A⁻¹`` of it."""
    def filter_step(
        self,
        mass: NDArray[np.float64],
        y1: NDArray[np.float64],
        y0: NDArray[np.float64] | None,
        out: NDArray[np.float64],
        a: float,
        b: float,
        c: float,
        threads: int | None = None,
    ) -> None:
        """``out = a · A⁻¹ (mass · y1) + b · y1 + c · y0`` row by row, blocks (r, n)."""

def orientation_operators(
    faces: NDArray[np.int64],
    evecs: NDArray[np.float64],
    descriptors: NDArray[np.float64],
    k: int,
    threads: int | None = None,
) -> NDArray[np.float64]:
    """Reduced orientation operators ``(d, k, k)`` of descriptor columns.

    ``(1/6) Σ_faces u_f ⊗ Σ_c (f(v_{c−1}) − f(v_{c+1})) φ(v_c)`` with ``u_f = Σ_c φ(v_c)``,
    faces wound along their outward normals; the same for any thread count.
    """

def csr_matmul(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int64],
    data: NDArray[np.float64],
    ncols: int,
    y: NDArray[np.float64],
    out: NDArray[np.float64],
    threads: int | None = None,
) -> None:
    """``out = A y`` for a CSR ``A`` (nrows, ncols), blocks stored by rows.

    ``y`` is (r, ncols), ``out`` (r, nrows) writeable.
    """
