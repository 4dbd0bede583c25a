"""Speed of the benchmark protocol's scoring: hkmatch.evaluate.score on a SCAPE pair.

Scores mesh000 -> mesh037 (12,500 vertices) at 1024 farthest-point samples for a
realistic map (the truth moved by one edge) and for a random map (the worst case:
every Dijkstra runs far), against the scipy Dijkstra fallback on the same points.

    python benchmarks/bench_eval.py
"""

from __future__ import annotations

import os
import statistics
import time

import hkmatch
import numpy as np
from _machine import DATA, cpu_model
from hkmatch import evaluate as ev


def median_seconds(fn, runs: int = 5) -> float:
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def main() -> None:
    s = hkmatch.Shape.load(DATA / "scape" / "meshes" / "mesh000.off")
    t = hkmatch.Shape.load(DATA / "scape" / "meshes" / "mesh037.off")
    truth = np.arange(s.n_vertices)
    A = t.adjacency()
    near = np.array([A.indices[A.indptr[i]] for i in range(t.n_vertices)])
    rand = np.random.default_rng(0).integers(0, t.n_vertices, s.n_vertices)
    ev.score(s, t, near, truth)  # computes and caches the 1024 FPS points of the source
    pts = ev.farthest_point_sampling(s, 1024)
    rows = []
    for label, f in (("truth + one edge", near), ("random map", rand)):
        ours = median_seconds(lambda f=f: ev.score(s, t, f, truth))
        scipy = median_seconds(lambda f=f: ev._pair_geodesic_scipy(t, f[pts], truth[pts]), runs=3)
        rows.append((label, ours, scipy))
    print(f"machine : {os.cpu_count()} logical cores, {cpu_model()}")
    print(f"versions: hkmatch {hkmatch.__version__}, numpy {np.__version__}")
    print("data    : SCAPE mesh000 -> mesh037, 12,500 vertices, 1024 FPS evaluation points\n")
    print("| map | hkmatch score() s (median of 5) | scipy Dijkstra s (median of 3) | ratio |")
    print("|---|---:|---:|---:|")
    for label, ours, scipy in rows:
        print(f"| {label} | {ours:.3f} | {scipy:.3f} | {scipy / ours:.1f}x |")
    print("\nreproduce: python benchmarks/bench_eval.py")


if __name__ == "__main__":
    main()
