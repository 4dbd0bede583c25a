"""hkmatch: dense correspondences between near-isometric meshes from the heat kernel.

After Ovsjanikov, Mérigot, Mémoli and Guibas, "One Point Isometric Matching with
the Heat Kernel" (SGP 2010). Python owns mesh I/O, the Laplacian and the
eigensolve; a multithreaded Rust core (``hkmatch._core``) runs the landmark
search and the exact L∞ nearest-neighbour propagation.
"""

from . import _core, datasets, evaluate, fmap, landmarks, plot
from ._core import __version__
from ._core import linf_nearest as _linf_nearest
from .evaluate import geodesic_error
from .features import features
from .heat import default_times, heat_kernel, heat_kernel_map, hks
from .matching import Match, MatchOptions, match, symmetry
from .shape import InputError, Shape, ShapeWarning, Spectrum, as_shape

__all__ = [
    "InputError",
    "Match",
    "MatchOptions",
    "Shape",
    "ShapeWarning",
    "Spectrum",
    "__version__",
    "as_shape",
    "datasets",
    "default_times",
    "evaluate",
    "features",
    "fmap",
    "geodesic_error",
    "heat_kernel",
    "heat_kernel_map",
    "hks",
    "landmarks",
    "linf_nearest",
    "match",
    "plot",
    "symmetry",
]


def _warn_if_stale_core() -> None:
    """Warn when a newer build of ``_core`` sits beside the one Python loaded.

    In a source tree (``pip install -e .``) a version-specific ``_core.cpython-3XY-*.so``
    left from an earlier build is preferred by Python to a newer ``_core.abi3.so``.
    """
    import glob
    import os
    import warnings

    here = os.path.dirname(os.path.abspath(__file__))
    builds = glob.glob(os.path.join(here, "_core.*.so")) + glob.glob(
        os.path.join(here, "_core*.pyd")
    )
    loaded = os.path.abspath(getattr(_core, "__file__", "") or "")
    if len(builds) > 1 and loaded in builds:
        newest = max(builds, key=os.path.getmtime)
        if os.path.getmtime(newest) > os.path.getmtime(loaded):
            warnings.warn(
                f"hkmatch: Python loaded {os.path.basename(loaded)} but the newer build "
                f"{os.path.basename(newest)} is beside it; delete the stale file",
                RuntimeWarning,
                stacklevel=2,
            )


_warn_if_stale_core()


def linf_nearest(query, data, weights=None, threads=None):  # type: ignore[no-untyped-def]
    """Exact nearest neighbour under the (weighted) L∞ norm, by the Rust core.

    Parameters
    ----------
    query : (n, d) float64
        Query points.
    data : (m, d) float64
        Data points.
    weights : (d,) float64, optional
        Positive per-coordinate weights: distance ``max_j |w_j q_j - w_j x_j|``.
    threads : int, optional
        Worker threads (default: all cores). Results do not depend on it.

    Returns
    -------
    index : (n,) int64
        Nearest data row of each query (ties: the lowest index).
    distance : (n,) float64
        Its L∞ distance.
    """
    import numpy as np

    q = np.ascontiguousarray(query, dtype=np.float64)
    d = np.ascontiguousarray(data, dtype=np.float64)
    w = None if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
    try:
        return _linf_nearest(q, d, w, threads)
    except ValueError as exc:
        raise InputError(str(exc)) from None
