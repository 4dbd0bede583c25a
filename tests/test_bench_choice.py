"""benchmarks/bench_choice.py: the pool's candidates refined and scored as the chosen one."""

import importlib.util
import sys
from pathlib import Path

import hkmatch
import numpy as np
import pytest
from hkmatch import datasets, matching
from hkmatch.evaluate import score

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location("bench_choice", BENCH / "bench_choice.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.path.remove(str(BENCH))


@pytest.fixture(scope="module")
def pair():
    p = datasets.articulated_pair(2000, seed=1)
    return hkmatch.Shape(*p.source), hkmatch.Shape(*p.target), p.truth


def test_recorded_match_is_the_match_and_restores_choose(bench, pair):
    S, T, _ = pair
    real = matching.choose, matching.rescue
    m, pb, ch, winner = bench.recorded_match(S, T)
    assert (matching.choose, matching.rescue) == real
    assert winner is ch.best  # nothing rescued on this pair
    assert np.array_equal(m.map, hkmatch.match(S, T, two_way=False).map)
    assert ch.best in ch.evaluated and pb.src is S and pb.tgt is T


def test_pool_errors_score_every_oriented_candidate(bench, pair):
    S, T, truth = pair
    m, rows = bench.pool_errors(S, T, truth)
    chosen = [r for r in rows if r["chosen"]]
    assert len(chosen) == 1
    assert chosen[0]["error"] == pytest.approx(score(S, T, m.map, truth).summary()["mean"])
    assert all((r["orientation"] > 0 or r["chosen"]) and np.isfinite(r["error"]) for r in rows)
    assert len({r["index"] for r in rows}) == len(rows) >= 2
    # an exact truth: the right map is among them, and the choice took it
    assert min(r["error"] for r in rows) < 0.05
    assert chosen[0]["error"] < 0.05
