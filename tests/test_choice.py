"""The flip and part-swap choice: its curvature descriptor and its scale."""

from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla
import trimesh
from conftest import bumpy_sphere, icosphere
from hkmatch import Shape
from hkmatch.choice import CURVATURE_TIME, curvature_time, mean_curvature
from hkmatch.shape import outward_normals


def test_sphere_curvature_is_one_over_the_radius():
    # area 1: r = 1 / sqrt(4 pi), H = 1 / r, smoothed or not, with outward normals
    V, F = icosphere(4)
    S = Shape(V * 7.0, F)  # the scale of the input does not matter
    want = np.sqrt(4 * np.pi)
    for t, worst in ((0.0, 0.2), (1e-3, 0.03), (1e-2, 0.005)):
        H = mean_curvature(S, t)
        assert abs(np.median(H) / want - 1) < 0.01, t
        # the 12 valence-5 vertices are 14 % off unsmoothed; diffusion evens them out
        assert np.max(np.abs(H / want - 1)) < worst, t
    # flipping every face does not change the sign: normals are outward either way
    H_flipped = mean_curvature(Shape(V * 7.0, F[:, ::-1]), 0.0)
    assert np.median(H_flipped) > 0


def test_smoothing_is_the_implicit_heat_step():
    # oracle: a direct sparse solve of (M + t L) H_t = M H
    V, F = bumpy_sphere([[1, 0, 0], [0, 1, 0], [0, 0, -1]], [0.4, -0.2, 0.3])
    S = Shape(V, F)
    L, M = S.laplacian()
    m = M.diagonal()
    H0 = 0.5 * np.einsum("ij,ij->i", (L @ S.V_normalized) / m[:, None], outward_normals(S))
    t = 2e-3
    want = spla.splu((M + t * L).tocsc()).solve(m * H0)
    got = mean_curvature(S, t)
    np.testing.assert_allclose(mean_curvature(S, 0.0), H0, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(got - want)) < 1e-4 * np.max(np.abs(want))
    # smoothing shrinks the spread of the bumps
    assert np.std(got) < 0.8 * np.std(H0)


def test_curvature_scale_does_not_depend_on_the_resolution():
    # the diffusion time is intrinsic (area-normalised): a mesh and its 4x subdivision
    # agree at the original vertices once smoothed; unsmoothed, the flat midpoints of
    # the subdivision take no curvature and the original vertices all of it
    V, F = bumpy_sphere([[1, 1, 0], [0, -1, 1]], [0.5, 0.3], width=0.5)
    S = Shape(V, F)
    V4, F4 = trimesh.remesh.subdivide(V, F)
    S4 = Shape(V4, F4)
    t = curvature_time(S.spectrum(40))
    assert t == CURVATURE_TIME / S.spectrum(40).evals[-1]
    n = len(V)
    a, b = mean_curvature(S, t), mean_curvature(S4, t)[:n]

    def rel(x: np.ndarray, y: np.ndarray) -> float:
        return float(np.mean(np.abs(x - y)) / np.mean(np.abs(x - x.mean())))

    assert rel(a, b) < 0.25
    assert rel(mean_curvature(S, 0.0), mean_curvature(S4, 0.0)[:n]) > 1.0
