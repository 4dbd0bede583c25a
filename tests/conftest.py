"""Shared fixtures and mesh builders for the shape, pipeline and CLI tests.

Meshes are small (icospheres of 162-2562 vertices, the built-in articulated
figure at 2000 vertices) and the expensive ones are session-scoped: a Shape
caches its spectrum, so tests that reuse a fixture pay the eigensolve once.
"""

from __future__ import annotations

import os

# Dense eigensolves (Shape.spectrum below 1200 vertices) through a multithreaded
# OpenBLAS are pathological on a busy 2-core machine: spectrum(30) of a 642-vertex
# icosphere took 6-8 s with OPENBLAS_NUM_THREADS=2 and 0.08 s with 1 (measured here).
# The Rust core does the parallel work; BLAS runs single-threaded in the tests.
# Must be set before numpy is imported; an explicit setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import hkmatch  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402
from hkmatch.datasets import ShapePair, articulated_pair  # noqa: E402

DATA = Path(
    os.environ.get("HKMATCH_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)
#: vertices of the articulated test figure, and the eigenpairs used on it
N_FIGURE = 2000
K_FIGURE = 50


def icosphere(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere as float64 / int64 arrays (exactly symmetric under x, y, z sign flips)."""
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.array(ico.vertices, dtype=np.float64), np.array(ico.faces, dtype=np.int64)


def bumpy_sphere(
    directions, heights, *, subdivisions: int = 3, axes=(1.0, 1.0, 1.0), width: float = 0.3
) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere (optionally scaled per axis) with Gaussian bumps along ``directions``."""
    V, F = icosphere(subdivisions)
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    r = np.ones(len(V))
    for di, h in zip(d, heights):
        ang = np.arccos(np.clip(V @ di, -1.0, 1.0))
        r += h * np.exp(-((ang / width) ** 2))
    return V * r[:, None] * np.asarray(axes, dtype=np.float64), F


def permuted_copy(V: np.ndarray, F: np.ndarray, seed: int = 1):
    """A copy with randomly permuted vertex ids and shuffled faces.

    Returns ``(V2, F2, truth)`` with ``V2[truth[i]] == V[i]``.
    """
    rng = np.random.default_rng(seed)
    n = len(V)
    truth = rng.permutation(n).astype(np.int64)
    V2 = np.empty_like(V)
    V2[truth] = V
    F2 = truth[F][rng.permutation(len(F))]
    return V2, np.ascontiguousarray(F2), truth


def mirror_ids(V: np.ndarray, axis: int) -> np.ndarray:
    """The vertex nearest to every vertex's mirror image across the median plane of ``axis``."""
    from scipy.spatial import cKDTree

    R = V.copy()
    R[:, axis] = 2 * np.median(V[:, axis]) - R[:, axis]
    return cKDTree(V).query(R)[1]


def folded_map(V: np.ndarray, truth: np.ndarray, axis: int):
    """A true map with one half folded over: ``(map, kept)``.

    Vertices with ``V[:, axis]`` below its median keep ``truth`` (``kept``); the others
    take the image of their mirror across that median plane (:func:`mirror_ids`), a
    locally orientation-reversing, consistently wrong map.
    """
    kept = V[:, axis] < np.median(V[:, axis])
    return np.where(kept, truth, truth[mirror_ids(V, axis)]), kept


def random_rotation(seed: int = 0) -> np.ndarray:
    """A proper rotation matrix (det +1)."""
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def quiet_shape(V, F, **kwargs) -> hkmatch.Shape:
    """A Shape built with ShapeWarnings silenced (for fixtures of deliberately odd meshes)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hkmatch.ShapeWarning)
        return hkmatch.Shape(V, F, **kwargs)


# -- fixtures -------------------------------------------------------------------------
@pytest.fixture(scope="session")
def figure_pair() -> ShapePair:
    """The built-in articulated pair (two poses, target permuted, moved and scaled)."""
    return articulated_pair(N_FIGURE, seed=0)


@pytest.fixture(scope="session")
def figure_source(figure_pair) -> hkmatch.Shape:
    """Source Shape of the articulated pair (its spectrum is cached across tests)."""
    return hkmatch.Shape(*figure_pair.source, name="source")


@pytest.fixture(scope="session")
def figure_target(figure_pair) -> hkmatch.Shape:
    """Target Shape of the articulated pair."""
    return hkmatch.Shape(*figure_pair.target, name="target")


@pytest.fixture(scope="session")
def figure_permuted(figure_pair):
    """``(Shape, truth)``: the source figure with randomly permuted vertex ids."""
    V2, F2, truth = permuted_copy(*figure_pair.source, seed=7)
    return hkmatch.Shape(V2, F2, name="permuted"), truth


@pytest.fixture(scope="session")
def figure_match(figure_source, figure_permuted) -> hkmatch.Match:
    """The automatic match from the source figure to its permuted copy."""
    return hkmatch.match(figure_source, figure_permuted[0], k=K_FIGURE)


@pytest.fixture(scope="session")
def mirror_shape() -> hkmatch.Shape:
    """A bumpy ellipsoid whose only symmetry is the reflection x -> -x."""
    V, F = bumpy_sphere(
        [[0.6, 0.6, 0.3], [-0.6, 0.6, 0.3], [0.0, -0.5, 0.8]],
        [0.5, 0.5, 0.35],
        axes=(1.0, 0.8, 0.6),
    )
    return hkmatch.Shape(V, F, name="mirror")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The benchmark data folder (HKMATCH_DATA); skips the test when it is absent."""
    if not DATA.is_dir():
        pytest.skip(f"benchmark data not at {DATA}")
    return DATA
