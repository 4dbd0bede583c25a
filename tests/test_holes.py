"""Small holes are closed for the Laplacian: loops found, Schur complement exact, spectrum kept."""

from __future__ import annotations

import warnings

import hkmatch
import numpy as np
import pytest
import scipy.linalg
from conftest import icosphere
from hkmatch.laplacian import (
    HOLE_PERIMETER,
    boundary_loops,
    cotangent_laplacian,
    filled_laplacian,
    hole_loops,
    mass_matrix,
)


def _punched(V, F, centre, radius):
    """``F`` without the faces whose centroid lies within ``radius`` of ``centre``."""
    keep = np.linalg.norm(V[F].mean(axis=1) - centre, axis=1) > radius
    return F[keep]


def _shape(V, F, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the hole's unreferenced vertices
        return hkmatch.Shape(V, F, **kwargs)


def test_the_boundary_loop_of_a_hole_runs_along_its_edge_in_order():
    V, F = icosphere(3)
    Fh = _punched(V, F, V[0], 0.25)
    (loop,) = boundary_loops(V, Fh)
    # consecutive loop vertices are joined by a boundary edge of a kept face
    edges = {tuple(e) for f in Fh for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    for a, b in zip(loop, np.roll(loop, -1)):
        assert (a, b) in edges and (b, a) not in edges
    removed = np.setdiff1d(np.arange(len(V)), np.unique(Fh))
    assert 0 in removed and not np.isin(loop, removed).any()
    assert boundary_loops(V, F) == []


def test_only_short_loops_are_holes():
    V, F = icosphere(3)
    small = _punched(V, F, V[0], 0.25)
    half = F[V[F].mean(axis=1)[:, 2] > 0]  # a hemisphere: its rim is the shape's boundary
    assert len(hole_loops(V, small)) == 1
    assert len(boundary_loops(V, half)) == 1 and hole_loops(V, half) == []
    # the rim is longer than HOLE_PERIMETER sqrt(area); the small hole is shorter
    rim = boundary_loops(V, half)[0]
    area = np.sqrt(hkmatch.laplacian.face_areas(V, half).sum())
    assert np.linalg.norm(V[rim] - V[np.roll(rim, -1)], axis=1).sum() > HOLE_PERIMETER * area


def test_filled_laplacian_is_the_schur_complement_of_the_fan():
    V, F = icosphere(3)
    Fh = _punched(V, F, V[0], 0.25)
    loops = hole_loops(V, Fh)
    L, M = filled_laplacian(V, Fh, loops)
    n = len(V)
    # the oracle: the mesh with the fan and its centroid vertex, eliminated densely
    (lp,) = loops
    Va = np.vstack([V, V[lp].mean(axis=0)])
    Fa = np.vstack([Fh, np.stack([np.roll(lp, -1), lp, np.full(len(lp), n)], axis=1)])
    La = cotangent_laplacian(Va, Fa)[0].toarray()
    schur = La[:n, :n] - np.outer(La[:n, n], La[n, :n]) / La[n, n]
    np.testing.assert_allclose(L.toarray(), schur, atol=1e-12)
    assert abs(L - L.T).max() < 1e-12 and np.abs(L.sum(axis=1)).max() < 1e-10
    # the centroid's mass goes to its loop: the total is the closed surface's
    ma = mass_matrix(Va, Fa).diagonal()
    np.testing.assert_allclose(M.diagonal().sum(), ma.sum(), rtol=1e-12)
    assert M.diagonal()[lp].sum() > mass_matrix(V, Fh).diagonal()[lp].sum()


def test_a_filled_hole_keeps_the_spectrum_of_the_closed_surface():
    V, F = icosphere(3)
    Fh = _punched(V, F, V[0], 0.25)
    ref = np.flatnonzero(np.isin(np.arange(len(V)), Fh))

    def evals(L, M):
        L, M = L.toarray()[np.ix_(ref, ref)], np.diag(M.diagonal()[ref])
        return scipy.linalg.eigh(L, M, eigvals_only=True)[:16]

    closed = scipy.linalg.eigh(
        cotangent_laplacian(V, F)[0].toarray(), mass_matrix(V, F).toarray(), eigvals_only=True
    )[:16]
    open_ = evals(cotangent_laplacian(V, Fh)[0], mass_matrix(V, Fh))
    filled = evals(*filled_laplacian(V, Fh, hole_loops(V, Fh)))
    err_open = np.abs(open_[1:] - closed[1:]) / closed[1:]
    err_filled = np.abs(filled[1:] - closed[1:]) / closed[1:]
    # measured (20 of 1280 faces removed): open 7.6 % at most, filled 0.7 %
    assert err_filled.max() < 0.02
    assert err_filled.max() < 0.25 * err_open.max()


def test_shape_closes_its_holes_and_keys_its_cache_apart():
    V, F = icosphere(3)
    Fh = _punched(V, F, V[0], 0.25)
    S = _shape(V, Fh)
    assert len(S.holes) == 1
    L, M = S.laplacian()
    L0, M0 = filled_laplacian(S.V_normalized, Fh, S.holes)
    np.testing.assert_allclose(L.toarray(), L0.toarray())
    open_key = hkmatch.Shape(V, F)._cache_key(10)
    assert S._cache_key(10) != open_key
    # a closed mesh has no holes and an unchanged Laplacian
    C = hkmatch.Shape(V, F)
    assert C.holes == []
    np.testing.assert_allclose(
        C.laplacian()[0].toarray(), cotangent_laplacian(C.V_normalized, F)[0].toarray()
    )


def test_close_holes_false_keeps_every_loop_open():
    V, F = icosphere(3)
    Fh = _punched(V, F, V[0], 0.25)
    S = _shape(V, Fh, close_holes=False)
    assert S.holes == []
    np.testing.assert_allclose(
        S.laplacian()[0].toarray(), cotangent_laplacian(S.V_normalized, Fh)[0].toarray()
    )
    # the plain computation: the key of the open surface, not of the closed one
    assert S._cache_key(10) != _shape(V, Fh)._cache_key(10)
    for bad in (0, "yes", None):
        with pytest.raises(hkmatch.InputError, match="`close_holes` must be True or False"):
            hkmatch.Shape(V, F, close_holes=bad)
