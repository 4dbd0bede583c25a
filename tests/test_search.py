"""The candidate search's pool: which landmark sets the choice judges."""

from __future__ import annotations

import numpy as np
from hkmatch.search import Search


def _search(images: list[list[int]], energies: list[float]) -> Search:
    """A search whose sets send source landmarks 10, 20, 30 to ``images``."""
    src = np.array([10, 20, 30])
    sets = np.array([np.stack([src, im], axis=1) for im in images], dtype=np.int64)
    e = np.asarray(energies, dtype=np.float64)
    rank = np.lexsort((np.arange(len(e)), e))
    return Search(candidates=np.zeros(0), sets=sets, energies=e, rank=rank, sample=np.arange(5))


def test_pool_adds_the_best_other_image_of_each_landmark():
    # the three lowest sets combine the two images of the first two landmarks (a pair
    # of feet, each to either foot) and all send the third landmark to 300; the set
    # that sends it elsewhere (301) is fifth by energy
    found = _search(
        [
            [100, 200, 300],  # 0: lowest
            [200, 100, 300],  # 1: feet swapped
            [100, 201, 300],  # 2
            [201, 100, 300],  # 3
            [100, 200, 301],  # 4: the third landmark elsewhere
            [200, 100, 301],  # 5: its twin, above it
        ],
        [1.0, 1.1, 1.5, 1.6, 2.5, 2.6],
    )
    # n = 3: the three lowest; landmark 0's and 1's other images are set 1, already
    # in; landmark 2's first other image is set 4 (not its twin 5, nor set 3)
    assert found.pool(3) == [0, 1, 2, 4]
    # n = 5: the five lowest hold every landmark's other image already
    assert found.pool(5) == [0, 1, 2, 3, 4]
    assert found.pool(1) == [0, 1, 4]


def test_pool_of_sets_that_agree_on_every_image_is_by_energy_alone():
    found = _search([[100, 200, 300], [100, 200, 300], [100, 200, 300]], [2.0, 1.0, 3.0])
    # duplicates count once: set 1 (lowest) only
    assert found.pool(4) == [1]


def test_pool_skips_a_duplicate_of_a_pooled_set():
    # set 2 duplicates set 0 (lowest); landmark 0's other image is in set 1 only
    found = _search([[100, 200, 300], [101, 200, 300], [100, 200, 300]], [1.0, 3.0, 2.0])
    assert found.pool(1) == [0, 1]
    assert found.pool(2) == [0, 1]


def test_residuals_in_blocks_are_the_whole_maxima(monkeypatch, figure_source, figure_target):
    """``propagation.residuals`` works in blocks of rows: against the one-expression oracle."""
    from conftest import K_FIGURE
    from hkmatch import _core, propagation
    from hkmatch.propagation import Problem

    pb = Problem(figure_source, figure_target, K_FIGURE, 16, None)
    lm = np.array([[0, 5], [40, 90], [200, 17]], dtype=np.int64)
    image = np.random.default_rng(3).choice(pb.t_ids, pb.s_ids.size)
    c = pb.compact(lm)
    phi = _core.heat_kernel_map(pb.s_evecs, pb.ss.evals, pb.times, np.ascontiguousarray(c[:, 0]))
    psi = _core.heat_kernel_map(pb.t_evecs, pb.ts.evals, pb.times, np.ascontiguousarray(c[:, 1]))
    want = np.max(np.abs(phi - psi[pb.t_pos[image]]), axis=1)
    assert want.shape == (pb.s_ids.size,) and want.max() > 0
    monkeypatch.setattr(propagation, "RESIDUAL_BLOCK", 7)  # many blocks, a short last one
    np.testing.assert_array_equal(propagation.residuals(pb, lm, False, image, None), want)
