"""One `threads=` budget for the Rust core and BLAS/LAPACK; results independent of it."""

from __future__ import annotations

import warnings

import hkmatch
import numpy as np
import pytest
import threadpoolctl
from hkmatch import _eigen, _threads
from hkmatch.datasets import articulated_pair


def _blas_threads() -> set[int]:
    return {
        int(info["num_threads"])
        for info in threadpoolctl.threadpool_info()
        if info.get("user_api") == "blas"
    }


def test_limit_bounds_blas_and_publishes_the_budget():
    assert _threads.current() is None
    with _threads.limit(1) as n:
        assert n == 1
        assert _threads.current() == 1
        assert _blas_threads() <= {1}
        with _threads.limit(4):  # nested: the smaller budget wins
            assert _threads.current() == 1
        assert _threads.current() == 1
    assert _threads.current() is None
    with _threads.limit(None):
        assert _threads.current() is None


def test_serial_blas_is_one_thread_inside_and_restored_after_an_error(monkeypatch):
    before = _blas_threads()
    with _threads.serial_blas():
        assert _blas_threads() <= {1}
        assert _threads.current() is None  # the Rust core keeps its budget
    assert _blas_threads() == before
    # refine_map runs its iterations under it and restores BLAS when one fails
    pair = articulated_pair(600, seed=2)
    s = hkmatch.Shape(pair.source_V, pair.source_F)
    t = hkmatch.Shape(pair.target_V, pair.target_F)
    seen: list[set[int]] = []

    def failing(query, data):
        seen.append(_blas_threads())
        raise RuntimeError("search failed")

    monkeypatch.setattr(hkmatch.refine, "_nearest", failing)
    with pytest.raises(RuntimeError, match="search failed"):
        hkmatch.refine.refine_map(s, t, pair.truth, k=20)
    assert seen and seen[0] <= {1}
    assert _blas_threads() == before


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "2"])
def test_limit_rejects_bad_budgets(bad):
    with pytest.raises(hkmatch.InputError, match=r"`threads` must be an integer >= 1, got"):
        with _threads.limit(bad):
            pass


def test_match_runs_everything_inside_its_budget(monkeypatch, figure_source, figure_target):
    seen = []
    real = hkmatch.matching.refine_map

    def spy(*args, **kwargs):
        seen.append((_threads.current(), _blas_threads()))
        return real(*args, **kwargs)

    monkeypatch.setattr(hkmatch.matching, "refine_map", spy)
    hkmatch.match(figure_source, figure_target, k=30, threads=1)
    assert seen and all(cur == 1 and blas <= {1} for cur, blas in seen), seen
    assert _threads.current() is None


def test_spectrum_threads_bound_blas(monkeypatch):
    seen = []
    real = _eigen._rayleigh_ritz

    def spy(*args):
        seen.append(_blas_threads())
        return real(*args)

    monkeypatch.setattr(_eigen, "_rayleigh_ritz", spy)
    monkeypatch.setattr(_eigen, "_COARSE_MIN", 200)
    pair = articulated_pair(3000, seed=1)
    hkmatch.Shape(*pair.source).spectrum(30, solver="fast", threads=1)
    assert seen and all(s <= {1} for s in seen), seen


def test_fast_spectrum_is_identical_for_1_and_2_threads(monkeypatch):
    monkeypatch.setattr(_eigen, "_COARSE_MIN", 200)
    pair = articulated_pair(3000, seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = hkmatch.Shape(*pair.source).spectrum(30, solver="fast", threads=1)
        two = hkmatch.Shape(*pair.source).spectrum(30, solver="fast", threads=2)
    assert one.evals.tobytes() == two.evals.tobytes()
    assert one.evecs.tobytes() == two.evecs.tobytes()


def test_match_with_the_fast_solver_is_identical_for_1_and_2_threads(monkeypatch):
    monkeypatch.setattr(_eigen, "_COARSE_MIN", 200)
    pair = articulated_pair(2500, seed=4)
    maps = []
    for threads in (1, 2):
        s = hkmatch.Shape(*pair.source, eigensolver="fast")
        t = hkmatch.Shape(*pair.target, eigensolver="fast")
        maps.append(hkmatch.match(s, t, k=30, threads=threads))
    a, b = maps
    assert a.map.tobytes() == b.map.tobytes()
    assert a.landmarks.tobytes() == b.landmarks.tobytes()
    assert a.energy == b.energy
    assert np.mean(a.map[pair.truth >= 0] == pair.truth[pair.truth >= 0]) > 0.5
