"""Feature points: local maxima of the heat kernel signature over the 2-ring."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from .heat import default_times, hks
from .shape import InputError, Shape, Spectrum, _per_spectrum, as_shape

__all__ = ["feature_time", "features", "two_ring"]

#: position of the feature time on the log scale between t_min and t_max of the
#: default samples: large enough that the signature is smooth and its maxima are
#: the shape's extremities, small enough that more than the first eigenfunction counts
FEATURE_TIME_FRACTION = 2.0 / 3.0


def feature_time(spectrum: Spectrum) -> float:
    """The "large time" of the feature detector, derived from the spectrum.

    ``t = t_min^(1/3) t_max^(2/3)`` with ``t_min = 4 ln10/λ_k`` and
    ``t_max = 4 ln10/λ_1`` (see :func:`hkmatch.default_times`).
    """
    t_min, t_max = default_times(spectrum, 2)
    return float(t_min ** (1 - FEATURE_TIME_FRACTION) * t_max**FEATURE_TIME_FRACTION)


def two_ring(shape: Shape) -> sp.csr_matrix:
    """Boolean (n, n) matrix of 2-ring neighbourhoods, without the diagonal."""
    if "two_ring" not in shape._derived:
        A = shape.adjacency().astype(np.int32)
        R = ((A @ A) + A).tocsr()
        R.setdiag(0)
        R.eliminate_zeros()
        shape._derived["two_ring"] = R.astype(bool)
    return shape._derived["two_ring"]


def features(
    shape: Any,
    *,
    k: int | Spectrum = 100,
    time: float | None = None,
    max_features: int | None = None,
) -> np.ndarray:
    """Vertices whose HKS at a large time exceeds that of every vertex of their 2-ring.

    Parameters
    ----------
    shape : Shape, path, trimesh.Trimesh or (V, F)
    k : int or Spectrum
        Eigenpairs used for the signature.
    time : float, optional
        The time (for the area-normalised shape); default :func:`feature_time`.
    max_features : int, optional
        Keep only this many, those with the largest signature.

    Returns
    -------
    (f,) int64
        Feature vertex ids, by decreasing signature.
    """
    sh = as_shape(shape)
    spec = k if isinstance(k, Spectrum) else sh.spectrum(k)
    t = feature_time(spec) if time is None else float(time)
    if not (np.isfinite(t) and t > 0):
        raise InputError(f"`time` must be a positive finite number, got {time!r}")
    # shape-only: kept per shape, spectrum and time (a pair's run back and every pair
    # of a batch ask again; 0.6 s at 500k vertices)
    ids = _per_spectrum(sh, spec, f"features:{t!r}", lambda: _maxima(sh, hks(sh, [t], spec)[:, 0]))
    if max_features is not None:
        ids = ids[: int(max_features)]
    return ids.copy()


def _maxima(sh: Shape, h: np.ndarray) -> np.ndarray:
    """The vertices whose ``h`` exceeds their 2-ring's, by decreasing ``h`` (int64)."""
    R = two_ring(sh).tocoo()
    # welded copies of a vertex (same position, same signature) do not compete with
    # it, and are never features themselves
    own = sh.representative == np.arange(sh.n_vertices)
    keep = own[R.col]
    ring_max = np.full(sh.n_vertices, -np.inf)
    np.maximum.at(ring_max, R.row[keep], h[R.col[keep]])
    is_max = (h > ring_max) & sh.referenced & own
    ids = np.flatnonzero(is_max)
    return ids[np.argsort(-h[ids], kind="stable")].astype(np.int64)
