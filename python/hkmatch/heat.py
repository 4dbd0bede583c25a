"""Heat kernel, heat kernel signature, heat kernel maps and time samples."""

from __future__ import annotations

from typing import Any

import numpy as np

from .shape import InputError, Shape, Spectrum, as_shape

__all__ = ["default_times", "heat_kernel", "heat_kernel_map", "hks"]

LN10 = float(np.log(10.0))


def _spectrum(shape: Any, k: int | Spectrum) -> tuple[Shape, Spectrum]:
    shape = as_shape(shape)
    spec = k if isinstance(k, Spectrum) else shape.spectrum(k)
    return shape, spec


def default_times(spectrum: Spectrum, n_times: int = 16) -> np.ndarray:
    """Time samples ``geomspace(4 ln10 / λ_k, 4 ln10 / λ_1, T)``.

    ``λ_1`` is the first non-zero eigenvalue and ``λ_k`` the largest computed one,
    so the samples span the scales the truncated spectrum can resolve: at
    ``t = 4 ln10 / λ_k`` the last eigenpair is damped by ``10^-4``; at
    ``t = 4 ln10 / λ_1`` every non-constant eigenpair is.  Derived from the
    *source* spectrum and shared by both shapes of a match.

    Parameters
    ----------
    spectrum : Spectrum
    n_times : int
        Number of samples ``T`` (at least 1).

    Returns
    -------
    (T,) float64
    """
    if isinstance(n_times, bool) or not isinstance(n_times, (int, np.integer)) or n_times < 1:
        raise InputError(f"`n_times` must be a positive integer, got {n_times!r}")
    lam_max = float(spectrum.evals[-1])
    lam_min = spectrum.first_nonzero
    if n_times == 1:
        return np.array([4 * LN10 / np.sqrt(lam_min * lam_max)])
    return np.geomspace(4 * LN10 / lam_max, 4 * LN10 / lam_min, int(n_times))


def _check_times(times: Any) -> np.ndarray:
    t = np.ascontiguousarray(times, dtype=np.float64).reshape(-1)
    if t.size == 0 or not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise InputError("`times` must be a non-empty array of positive finite numbers")
    return t


def _check_ids(ids: Any, n: int, name: str) -> np.ndarray:
    a = np.asarray(ids)
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"`{name}` must hold integer vertex ids, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.int64).reshape(-1)
    if a.size and (a.min() < 0 or a.max() >= n):
        bad = int(a[(a < 0) | (a >= n)][0])
        raise InputError(f"`{name}` contains vertex id {bad}, outside [0, {n})")
    return a


def hks(shape: Any, times: Any, k: int | Spectrum = 100) -> np.ndarray:
    """Heat kernel signature ``k_t(x, x) = Σ_i exp(-t λ_i) φ_i(x)²``.

    Parameters
    ----------
    shape : Shape, path, trimesh.Trimesh or (V, F)
    times : (T,) float64
        Positive times (for the area-normalised shape).
    k : int or Spectrum
        Number of eigenpairs, or a spectrum to use.

    Returns
    -------
    (n, T) float64
    """
    _, spec = _spectrum(shape, k)
    t = _check_times(times)
    return (spec.evecs**2) @ np.exp(-np.outer(spec.evals, t))


def heat_kernel(shape: Any, x: Any, y: Any, times: Any, k: int | Spectrum = 100) -> np.ndarray:
    """Heat kernel ``k_t(x, y)`` between vertex sets.

    Parameters
    ----------
    shape : Shape, path, trimesh.Trimesh or (V, F)
    x : (a,) int64
    y : (b,) int64
    times : (T,) float64

    Returns
    -------
    (T, a, b) float64
    """
    sh, spec = _spectrum(shape, k)
    xi = _check_ids(x, sh.n_vertices, "x")
    yi = _check_ids(y, sh.n_vertices, "y")
    t = _check_times(times)
    w = np.exp(-np.outer(t, spec.evals))  # (T, k)
    px, py = spec.evecs[xi], spec.evecs[yi]
    # one GEMM: (T·a, k) @ (k, b)
    left = (w[:, None, :] * px[None, :, :]).reshape(-1, px.shape[1])
    return (left @ py.T).reshape(len(t), len(xi), len(yi))


def heat_kernel_map(
    shape: Any,
    landmarks: Any,
    times: Any,
    k: int | Spectrum = 100,
    *,
    hks: bool = False,
    threads: int | None = None,
) -> np.ndarray:
    """Heat kernel map ``Φ_p(x)_j = t_j k_{t_j}(p, x)`` for every vertex x.

    Scaling column ``j`` by ``t_j`` turns the paper's weighted sup-norm into the
    plain L∞ norm.  With several landmarks the blocks are concatenated; with
    ``hks=True`` a last block ``t_j k_{t_j}(x, x)`` is appended.

    Parameters
    ----------
    shape : Shape, path, trimesh.Trimesh or (V, F)
    landmarks : (L,) int64
        Landmark vertex ids.
    times : (T,) float64
    k : int or Spectrum
    hks : bool
        Append the heat kernel signature block.
    threads : int, optional
        Worker threads of the Rust core (default: all cores).

    Returns
    -------
    (n, L*T [+ T]) float64
    """
    from . import _core

    sh, spec = _spectrum(shape, k)
    lm = _check_ids(landmarks, sh.n_vertices, "landmarks")
    t = _check_times(times)
    evecs = np.ascontiguousarray(spec.evecs, dtype=np.float64)
    evals = np.ascontiguousarray(spec.evals, dtype=np.float64)
    return _core.heat_kernel_map(evecs, evals, t, lm, hks=hks, threads=threads)
