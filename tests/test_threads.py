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


def test_the_blas_controller_is_found_once_and_again_after_an_import(monkeypatch):
    import sys
    import types

    first = _threads._controller()
    with _threads.serial_blas():
        assert _blas_threads() <= {1}
    assert _threads._controller() is first  # kept: no walk over the libraries per call
    monkeypatch.setitem(sys.modules, "hkmatch_test_fresh_module", types.ModuleType("fresh"))
    again = _threads._controller()
    assert again is not first  # a module imported since: its libraries are looked for
    with _threads.limit(1):
        assert _blas_threads() <= {1}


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


def test_both_spectra_side_by_side_are_the_sequential_ones_bit_for_bit(monkeypatch):
    from hkmatch import propagation

    monkeypatch.setattr(_eigen, "_COARSE_MIN", 200)
    pair = articulated_pair(2500, seed=5)
    seen = []
    real = hkmatch.Shape.spectrum

    def spy(self, k, *args, **kwargs):
        seen.append((kwargs.get("threads"), _blas_threads()))
        return real(self, k, *args, **kwargs)

    monkeypatch.setattr(hkmatch.Shape, "spectrum", spy)
    shapes = [hkmatch.Shape(*p, eigensolver="fast") for p in (pair.source, pair.target)]
    with _threads.limit(2):
        ss, ts = propagation.both_spectra(*shapes, 30)
    # half the budget each, one BLAS thread throughout, cached on the shapes
    assert sorted(t for t, _ in seen) == [1, 1] and all(b <= {1} for _, b in seen), seen
    assert real(shapes[0], 30) is ss and real(shapes[1], 30) is ts
    for sp, p in ((ss, pair.source), (ts, pair.target)):
        alone = real(hkmatch.Shape(*p, eigensolver="fast"), 30, threads=2)
        assert sp.evals.tobytes() == alone.evals.tobytes()
        assert sp.evecs.tobytes() == alone.evecs.tobytes()


def test_both_spectra_run_one_after_the_other_when_side_by_side_does_not_pay(
    monkeypatch, figure_source, figure_target
):
    from hkmatch import propagation

    class Refused:
        def __init__(self, *args, **kwargs):
            raise AssertionError("no side-by-side solve expected")

    monkeypatch.setattr(propagation, "ThreadPoolExecutor", Refused)
    with _threads.limit(1):  # a budget of one thread
        propagation.both_spectra(figure_source, figure_target, 20)
    # no budget given: the Rust core's global pool's (a batch worker's share)
    monkeypatch.setenv("RAYON_NUM_THREADS", "1")
    propagation.both_spectra(figure_source, figure_target, 20)
    propagation.both_spectra(figure_source, figure_source, 20)  # one shape
    monkeypatch.setattr(propagation, "SIDE_BY_SIDE_MAX", 100)  # large shapes
    with _threads.limit(2):
        propagation.both_spectra(figure_source, figure_target, 20)


def test_both_spectra_report_a_failed_solve():
    from hkmatch import propagation

    pair = articulated_pair(300, seed=1)
    big = hkmatch.Shape(*articulated_pair(600, seed=1).source)
    small = hkmatch.Shape(*pair.source)
    with _threads.limit(2), pytest.raises(hkmatch.InputError, match=r"`k`=400 is too large"):
        propagation.both_spectra(big, small, 400)


def test_both_runs_the_two_tasks_at_once_on_half_the_budget_each():
    import threading

    def task(tag):
        return tag, _threads.current(), threading.get_ident()

    here = threading.get_ident()
    with _threads.limit(3):
        (a, na, ta), (b, nb, tb) = _threads.both(lambda: task("f"), lambda: task("g"))
        assert (a, b, na, nb) == ("f", "g", 2, 1)
        assert ta == here and tb != here  # g on the helper thread
        assert _threads.current() == 3  # the caller's budget is back
    with _threads.limit(1):  # one thread: one after the other, in the caller
        (_, na, ta), (_, nb, tb) = _threads.both(lambda: task("f"), lambda: task("g"))
        assert (na, nb, ta, tb) == (1, 1, here, here)
    # BLAS keeps the caller's (process-wide) limit in both
    with _threads.limit(2), _threads.serial_blas():
        assert _threads.both(_blas_threads, _blas_threads) == ({1}, {1})


def test_both_reports_errors_and_waits_for_the_other_task():
    import time

    done = []

    def slow():
        time.sleep(0.2)
        done.append("g")
        return 1

    def boom():
        raise ValueError("f failed")

    with _threads.limit(2):
        with pytest.raises(ValueError, match="f failed"):
            _threads.both(boom, slow)
        assert done == ["g"]  # g had ended before f's error came up
        with pytest.raises(KeyError, match="g failed"):
            _threads.both(lambda: 0, lambda: {}["g failed"])
        assert _threads.current() == 2


def test_refine_iterations_side_by_side_are_the_sequential_ones_bit_for_bit():
    # subsampled and polished (the final refinement's path): both directions of every
    # iteration at once with threads=2, one after the other with threads=1
    pair = articulated_pair(3000, seed=5)
    s, t = hkmatch.Shape(*pair.source), hkmatch.Shape(*pair.target)
    noisy = pair.truth.copy()
    rng = np.random.default_rng(0)
    swap = rng.choice(len(noisy), len(noisy) // 4, replace=False)
    noisy[swap] = rng.integers(0, t.n_vertices, len(swap))
    out = []
    for threads in (1, 2, None):
        with _threads.limit(threads):
            out.append(hkmatch.refine.refine_map(s, t, noisy, k=30, max_vertices=800))
    assert out[0].tobytes() == out[1].tobytes() == out[2].tobytes()
    ok = pair.truth >= 0
    assert np.mean(out[0][ok] == pair.truth[ok]) > np.mean(noisy[ok] == pair.truth[ok]) + 0.1
