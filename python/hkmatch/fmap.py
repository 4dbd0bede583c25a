"""Orientation-aware functional map from landmark heat kernels.

Given landmark pairs ``(p_i, q_i)``, the heat kernels ``t k_t(p_i, ·)`` on the
source and ``t k_t(q_i, ·)`` on the target are corresponding functions (the
columns of the heat kernel map).  The functional map ``C`` (``k × k``, target
coefficients → source coefficients, ``Φs C ≈ Φt[T]`` for the vertex map ``T``)
is the least-squares solution of three conditions:

- descriptor preservation: ``C Ât ≈ Âs`` with ``Â = Φᵀ M D`` the coefficients of
  the heat kernels (each normalised to unit M-norm on the source, the same
  factor on the target);
- commutativity with the Laplacians: ``C Λt ≈ Λs C`` (weight ``W_LAPLACIAN``, on
  eigenvalues divided by the largest);
- orientation (Ren, Poulenard, Wonka and Ovsjanikov, "Continuous and
  Orientation-preserving Correspondences via Functional Maps", 2018): for each
  descriptor ``f`` the operator ``g ↦ ⟨n × ∇f, ∇g⟩`` must commute with the map,
  ``C Ot_f ≈ s · Os_f C`` with ``s = +1`` for an orientation-preserving map and
  ``-1`` for a mirror (weight ``W_ORIENTATION``).

Heat kernels from a few landmarks cannot tell the front of a body from its back
(at their scale both are alike), so without the orientation term a correct set of
landmarks can still give a map that is mirrored front-to-back; with it, every
candidate map preserves the orientation and the candidates differ by how well
they do so while preserving the heat kernel.

All terms are quadratic in ``C``; the normal equations (``k² × k²``) are solved
densely, which is cheap for the ``k`` of this coarse fit (``FIT_K``).
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import as_strided
from scipy.linalg import cho_factor, cho_solve

from . import _core, _threads
from .laplacian import face_normals
from .shape import Shape, Spectrum, outward_normals

__all__ = [
    "fit",
    "fit_descriptors",
    "fit_sets",
    "landmark_descriptors",
    "orientation_operators",
    "wave_kernel_signature",
]

#: eigenpairs of the coarse orientation-aware fit (ZoomOut refines from there)
FIT_K = 30
#: the fits' orientation operators are integrated on at most this many faces (every
#: face of a mesh up to about 100k vertices; a larger one, e.g. 500k vertices and 1M
#: faces, on this many spread over it: the integrand is smooth on the scale of the
#: FIT_K-th eigenfunction, and the operators cost O(faces · descriptors · FIT_K²))
FIT_FACES = 200_000
#: weight of the Laplacian commutativity term
W_LAPLACIAN = 0.1
#: weight of the orientation term (relative to the descriptor term, with the
#: operators normalised by their mean Frobenius norm)
W_ORIENTATION = 0.01
#: wave kernel signature (Aubry, Schlickewei and Cremers 2011): energies on a grid
#: of WKS_ENERGIES log-eigenvalues from log λ_1 to log λ_k, every WKS_EVERY-th kept
#: as a descriptor, bandwidth WKS_SIGMA grid steps (the paper's σ = 7 δ)
WKS_ENERGIES = 100
WKS_EVERY = 5
WKS_SIGMA = 7.0


def _face_frame(shape: Shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Outward-wound non-degenerate faces, their unit normals and areas (cached)."""
    if "fmap_faces" not in shape._derived:
        V = shape.V_normalized
        F = shape.oriented_faces()
        fn = face_normals(V, F)
        out = outward_normals(shape)
        s = np.sign(np.einsum("ij,ij->i", fn, out[F[:, 0]] + out[F[:, 1]] + out[F[:, 2]]))
        s[s == 0] = 1.0
        F = np.where(s[:, None] > 0, F, F[:, ::-1])
        fn = fn * s[:, None]
        dbl = np.linalg.norm(fn, axis=1)
        ok = dbl > 0
        shape._derived["fmap_faces"] = (
            np.ascontiguousarray(F[ok]),
            fn[ok] / dbl[ok, None],
            0.5 * dbl[ok],
        )
    return shape._derived["fmap_faces"]  # type: ignore[no-any-return]


def _face_sample(shape: Shape, m: int) -> tuple[np.ndarray, float]:
    """``m`` faces of :func:`_face_frame` spread over the surface, and the area ratio.

    Stratified along a Z-order curve of their centroids; the ratio is the total area
    over theirs.  Shape-only: computed once per shape and ``m``.
    """
    key = f"fmap_face_sample:{m}"
    if key not in shape._derived:
        from .refine import _subsample

        F, _, area = _face_frame(shape)
        pick = _subsample(shape.V_normalized[F].mean(axis=1), np.arange(len(F)), m)
        shape._derived[key] = (pick, float(area.sum() / area[pick].sum()))
    return shape._derived[key]  # type: ignore[no-any-return]


def orientation_operators(
    shape: Shape,
    spectrum: Spectrum,
    descriptors: np.ndarray,
    k: int,
    max_faces: int | None = None,
) -> np.ndarray:
    """Reduced operators ``Φᵀ M (g ↦ ⟨n × ∇f, ∇g⟩) Φ`` of each descriptor ``f``.

    With piecewise-linear ``f`` and ``g`` and the lumped face mass (a third of the face
    area at each corner), the face area cancels: on a face with corners ``v_0, v_1,
    v_2`` in the order of its outward normal, ``⟨n × ∇f, ∇g⟩ = Σ_c (f(v_{c−1}) −
    f(v_{c+1})) g(v_c) / (2A)``, so the operator is
    ``(1/6) Σ_faces u_f ⊗ Σ_c (f(v_{c−1}) − f(v_{c+1})) φ(v_c)`` with ``u_f = Σ_c φ(v_c)``:
    no gradients.  The Rust core (``_core.orientation_operators``) forms each face's
    two vectors from the gathered eigenvector rows and adds ``Uᵀ Y`` over fixed
    blocks of faces, in parallel on the thread budget of the enclosing
    ``match(threads=...)``, the same for any thread count.  (The per-face gradient
    computation is the test oracle.)

    Parameters
    ----------
    shape : Shape
    spectrum : Spectrum
        The shape's spectrum (its first ``k`` eigenvectors are the basis).
    descriptors : (n, d) float64
        Vertex functions ``f``.
    k : int
        Basis size.
    max_faces : int, optional
        On a mesh with more faces, the integral is estimated on this many faces
        spread over the surface (stratified along a Z-order curve of their centroids),
        scaled by the ratio of the total area to theirs: the integrand is smooth on
        the scale of the ``k``-th eigenfunction, so a 500k-vertex mesh does not need
        every one of its million faces (cost ``O(faces · d · k²)``).  Default: every face.

    Returns
    -------
    (d, k, k) float64
    """
    F = _face_frame(shape)[0]
    scale = 1.0
    if max_faces is not None and len(F) > max_faces:
        pick, scale = _face_sample(shape, int(max_faces))
        F = F[pick]
    ops = _core.orientation_operators(
        np.ascontiguousarray(F, dtype=np.int64),
        np.ascontiguousarray(spectrum.evecs, dtype=np.float64),
        np.ascontiguousarray(descriptors, dtype=np.float64),
        int(k),
        threads=_threads.current(),
    )
    return ops if scale == 1.0 else ops * scale


def landmark_descriptors(
    shape: Shape, spectrum: Spectrum, ids: np.ndarray, times: np.ndarray
) -> np.ndarray:
    """Heat kernel map columns ``t k_t(p, x)`` of every landmark and time, ``(n, L·T')``.

    Column ``j·L + l`` is time ``j`` of landmark ``l``: one GEMM ``Φ (n, k) @ (k, L·T')``.
    """
    ids = np.asarray(ids, dtype=np.int64).ravel()
    times = np.asarray(times, dtype=np.float64).ravel()
    w = np.exp(-np.outer(times, spectrum.evals)) * times[:, None]  # (T', k)
    px = spectrum.evecs[ids]  # (L, k)
    coef = (w[:, None, :] * px[None, :, :]).reshape(-1, px.shape[1])  # (T'·L, k)
    return spectrum.evecs @ coef.T


def descriptor_times(times: np.ndarray) -> np.ndarray:
    """Four of the heat-kernel-map times, spread over the inner part of the range."""
    T = len(times)
    if T <= 4:
        return np.asarray(times, dtype=np.float64)
    idx = np.unique(np.linspace(T / 5.0, T - 1 - T / 5.0, 4).round().astype(int))
    return np.asarray(times, dtype=np.float64)[idx]


def wave_kernel_signature(spectrum: Spectrum) -> np.ndarray:
    """Wave kernel signature of every vertex, ``(n, WKS_ENERGIES // WKS_EVERY)``.

    ``WKS(x, e) = Σ_j φ_j(x)² g_e(λ_j) / Σ_j g_e(λ_j)`` with log-normal band-pass
    filters ``g_e(λ) = exp(-(e − log λ)² / 2σ²)`` (Aubry, Schlickewei and Cremers,
    "The Wave Kernel Signature", 2011).  The energies ``e`` span the log-spectrum
    the spectrum resolves, ``[log λ_1, log λ_k]`` (``λ_1`` the first non-zero
    eigenvalue), and ``σ`` is ``WKS_SIGMA`` steps of the energy grid: every default
    comes from the spectrum, so the signature is the same at every resolution and
    does not depend on the shape's scale beyond its spectrum.
    """
    lam = np.asarray(spectrum.evals, dtype=np.float64)
    pos = lam > 1e-9 * max(float(lam.max()), 1e-300)
    if not np.any(pos):
        return np.zeros((spectrum.evecs.shape[0], 0))
    ll = np.log(lam[pos])
    e = np.linspace(ll.min(), ll.max(), WKS_ENERGIES)
    sigma = WKS_SIGMA * (e[1] - e[0]) if ll.max() > ll.min() else 1.0
    e = e[::WKS_EVERY]  # the kept energies (σ stays that of the full grid)
    g = np.exp(-((e[:, None] - ll[None, :]) ** 2) / (2.0 * sigma**2))  # (E', k')
    # squared in the copy the mask makes: one (n, k') temporary, not two (400 MB each
    # at 500k vertices); the same values into the same product, so the same bits
    sq = spectrum.evecs[:, pos]
    np.square(sq, out=sq)
    return sq @ (g / g.sum(axis=1, keepdims=True)).T


def fit(
    source: Shape,
    target: Shape,
    ss: Spectrum,
    ts: Spectrum,
    landmarks: np.ndarray,
    times: np.ndarray,
    *,
    k: int = FIT_K,
    orientation: int = 1,
) -> np.ndarray:
    """Functional map ``C`` (``k × k``) from landmark heat kernels, see the module docs.

    Parameters
    ----------
    source, target : Shape
    ss, ts : Spectrum
        Their spectra (at least ``k`` eigenpairs).
    landmarks : (L, 2) int64
        Landmark pairs (source, target vertex ids).
    times : (T',) float64
        Times of the heat kernel descriptors.
    k : int
        Size of the functional map.
    orientation : int
        +1: orientation preserving, -1: reversing (a mirror), 0: no orientation term.

    Returns
    -------
    (k, k) float64
        ``C`` with ``Φs[:, :k] C ≈ Φt[T, :k]``.
    """
    lm = np.asarray(landmarks, dtype=np.int64).reshape(-1, 2)
    Ds = landmark_descriptors(source, ss, lm[:, 0], times)
    Dt = landmark_descriptors(target, ts, lm[:, 1], times)
    return fit_descriptors(source, target, ss, ts, Ds, Dt, k=k, orientation=orientation)


def _m_norms(ms: np.ndarray, D: np.ndarray) -> np.ndarray:
    """M-norm of every column of ``D`` (lumped masses ``ms``); 1 for a zero column."""
    norm = np.sqrt(np.einsum("i,ij,ij->j", ms, D, D))
    norm[norm == 0] = 1.0
    return norm


def fit_sets(
    source: Shape,
    target: Shape,
    ss: Spectrum,
    ts: Spectrum,
    sets: list[np.ndarray],
    times: np.ndarray,
    *,
    k: int = FIT_K,
    orientation: int = 1,
) -> list[np.ndarray]:
    """:func:`fit` of every landmark set of ``sets``, the same maps at a fraction of the cost.

    Landmark sets of one pool share most of their landmarks.  Every quantity of the
    fit is linear in a descriptor column, the heat kernel of one landmark at one
    time, up to the column's scale (its source column's M-norm): so each distinct
    landmark's heat kernels, their M-norms, spectral coefficients and orientation
    operators are computed once per shape (the operators in one call per shape)
    and every set's fit only assembles its columns and solves.  The result equals
    :func:`fit`'s to rounding.
    """
    if not sets:
        return []
    kk = int(min(k, ss.k, ts.k))
    ms = source.laplacian()[1].diagonal()
    mt = target.laplacian()[1].diagonal()
    lms = [np.asarray(lm, dtype=np.int64).reshape(-1, 2) for lm in sets]
    ps = np.unique(np.concatenate([lm[:, 0] for lm in lms]))
    qs = np.unique(np.concatenate([lm[:, 1] for lm in lms]))
    nt = len(np.asarray(times).ravel())
    # column j·len(ps) + l: time j of landmark ps[l] (landmark_descriptors)
    Ds = landmark_descriptors(source, ss, ps, times)
    Dt = landmark_descriptors(target, ts, qs, times)
    norm = _m_norms(ms, Ds)
    As = ss.evecs[:, :kk].T @ (ms[:, None] * Ds)  # unscaled coefficients
    At = ts.evecs[:, :kk].T @ (mt[:, None] * Dt)
    Os = Ot = None
    if orientation:
        Os = orientation_operators(source, ss, Ds, kk, max_faces=FIT_FACES)
        Ot = orientation_operators(target, ts, Dt, kk, max_faces=FIT_FACES)
    fits = []
    for lm in lms:
        # the set's columns in fit()'s order: time j of landmark pair l at j·L + l
        cs = (np.searchsorted(ps, lm[:, 0])[None, :] + len(ps) * np.arange(nt)[:, None]).ravel()
        ct = (np.searchsorted(qs, lm[:, 1])[None, :] + len(qs) * np.arange(nt)[:, None]).ravel()
        scale = 1.0 / norm[cs]
        ops = None
        if Os is not None and Ot is not None:
            ops = (Os[cs] * scale[:, None, None], Ot[ct] * scale[:, None, None])
        fits.append(
            _solve(As[:, cs] * scale, At[:, ct] * scale, ss.evals, ts.evals, kk, orientation, ops)
        )
    return fits


def fit_descriptors(
    source: Shape,
    target: Shape,
    ss: Spectrum,
    ts: Spectrum,
    Ds: np.ndarray,
    Dt: np.ndarray,
    *,
    k: int = FIT_K,
    orientation: int = 1,
) -> np.ndarray:
    """Functional map ``C`` (``k × k``) carrying the descriptors ``Dt`` to ``Ds``.

    The least-squares problem of the module docs for any corresponding descriptor
    functions: ``Ds (n_s, d)`` on the source and ``Dt (n_t, d)`` on the target,
    column ``j`` of one corresponding to column ``j`` of the other (the heat
    kernels of landmark pairs in :func:`fit`; wave kernel signatures for the
    landmark-free candidate of the flip and part-swap choice).  Each column pair is
    scaled by the source column's M-norm.

    Returns
    -------
    (k, k) float64
        ``C`` with ``Φs[:, :k] C ≈ Φt[T, :k]``.
    """
    k = int(min(k, ss.k, ts.k))
    ms = source.laplacian()[1].diagonal()
    mt = target.laplacian()[1].diagonal()
    norm = _m_norms(ms, Ds)  # each column pair scaled by its source column's M-norm
    Ds, Dt = Ds / norm, Dt / norm
    As = ss.evecs[:, :k].T @ (ms[:, None] * Ds)  # (k, d)
    At = ts.evecs[:, :k].T @ (mt[:, None] * Dt)
    operators = None
    if orientation:
        operators = (
            orientation_operators(source, ss, Ds, k, max_faces=FIT_FACES),
            orientation_operators(target, ts, Dt, k, max_faces=FIT_FACES),
        )
    return _solve(As, At, ss.evals, ts.evals, k, orientation, operators)


def _solve(
    As: np.ndarray,
    At: np.ndarray,
    evals_s: np.ndarray,
    evals_t: np.ndarray,
    k: int,
    orientation: int,
    operators: tuple[np.ndarray, np.ndarray] | None,
) -> np.ndarray:
    """The least-squares ``C`` (k × k) of the module docs, from its ingredients.

    ``As``, ``At`` (k, d): the scaled descriptors' spectral coefficients; the two
    shapes' eigenvalues; with an orientation term, the operators (d, k, k) each.
    """
    kk = k * k
    # column-major vec: vec(C X) = (Xᵀ ⊗ I) vec(C), vec(Y C) = (I ⊗ Y) vec(C); the
    # Kronecker terms are added on strided views of H instead of being formed
    H = np.zeros((kk, kk))
    _add_kron_eye(H, At @ At.T, k)
    g = (As @ At.T).reshape(-1, order="F")
    ls, lt = evals_s[:k], evals_t[:k]
    top = max(float(ls.max()), float(lt.max()), 1e-300)
    lap = ((lt[None, :] - ls[:, None]) / top) ** 2  # (C Λt − Λs C)_ab = C_ab (lt_b − ls_a)
    diag = H.reshape(-1)[:: kk + 1]  # a view of H's diagonal
    diag += W_LAPLACIAN * As.shape[1] * lap.reshape(-1, order="F")
    if orientation and operators is not None:
        Os, Ot = operators
        scale = float(np.mean([np.linalg.norm(o) for o in Os])) or 1.0
        w = W_ORIENTATION / scale**2
        # ‖C Ot − s Os C‖²: (Ot Otᵀ ⊗ I) + (I ⊗ OsᵀOs) − s (Ot ⊗ Os + (Ot ⊗ Os)ᵀ)
        _add_kron_eye(H, w * np.einsum("dab,dcb->ac", Ot, Ot), k)
        _add_eye_kron(H, w * np.einsum("dba,dbc->ac", Os, Os), k)
        # X = Σ_d Ot_d ⊗ Os_d, (i k + j, l k + m) = Σ_d Ot_d[i, l] Os_d[j, m]: one product
        d = len(Ot)
        X = (Ot.reshape(d, kk).T @ Os.reshape(d, kk)).reshape(k, k, k, k)
        X = X.transpose(0, 2, 1, 3).reshape(kk, kk)
        ws = w * float(np.sign(orientation))
        H -= ws * X
        H -= ws * X.T
    diag += 1e-12 * diag.sum() / kk
    # H is a sum of Gram matrices and a positive diagonal: Cholesky (half an LU's work)
    try:
        c = cho_solve(cho_factor(H, check_finite=False), g, check_finite=False)
    except np.linalg.LinAlgError:  # not numerically positive definite: the general solve
        c = np.linalg.solve(H, g)
    return c.reshape(k, k, order="F")


def _add_kron_eye(H: np.ndarray, P: np.ndarray, k: int) -> None:
    """``H += P ⊗ I_k`` in place: ``H[i k + j, l k + j] += P[i, l]`` for every ``j``."""
    kk, e = k * k, H.itemsize
    view = as_strided(H, shape=(k, k, k), strides=((kk + 1) * e, k * kk * e, k * e))
    view += P[None, :, :]  # view[j, i, l] is H[i k + j, l k + j]


def _add_eye_kron(H: np.ndarray, S: np.ndarray, k: int) -> None:
    """``H += I_k ⊗ S`` in place: ``H[i k + j, i k + m] += S[j, m]`` for every ``i``."""
    kk, e = k * k, H.itemsize
    view = as_strided(H, shape=(k, k, k), strides=((kk + 1) * k * e, kk * e, e))
    view += S[None, :, :]  # view[i, j, m] is H[i k + j, i k + m]
