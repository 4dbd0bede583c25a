"""Benchmark: the refinement's pruned exact L2 search against the blocked search.

On one real pair (default SCAPE mesh000 -> mesh037, read in place from
``$HKMATCH_DATA``, default ``../shared/data``; never copied), the shapes are
matched once with the defaults, and the searches of the final refinement are
rebuilt from that map: the source's and the target's ``refine_vertices`` samples,
the functional map of the final map at kᵢ = 20, 60 and 100, and the queries
``Φs[samples, :kᵢ] C`` among ``Φt[samples, :kᵢ]``.

Timed, medians of ``--repeat`` runs in one process:

- the grouping (``_core.l2_groups`` with ``m // refine.GROUP_ROWS`` groups, once per
  shape in a match);
- ``_core.l2_nearest_grouped`` on the grouped rows;
- the baseline, in the same run: ``_core.l2_nearest``, the blocked (AVX-512 or AVX2
  fused kernel, else single-precision GEMM) brute force the refinement used before.

Printed: the times, their ratio, and the fraction of identical answers (1 unless
single-precision near-ties).

    python benchmarks/bench_l2.py [--data $HKMATCH_DATA/scape] [--source mesh000]
                                  [--target mesh037] [--samples 5000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _machine import DATA, cpu_model


def _median_ms(f, repeat: int) -> float:
    f()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA / "scape"))
    ap.add_argument("--source", default="mesh000")
    ap.add_argument("--target", default="mesh037")
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    import hkmatch
    from hkmatch import _core, refine
    from hkmatch.groundtruth import load_benchmark

    bm = load_benchmark(args.data)
    s = hkmatch.Shape.load(bm.mesh_path(args.source))
    t = hkmatch.Shape.load(bm.mesh_path(args.target))
    m = hkmatch.match(s, t)
    ps, pt = s.spectrum(100).evecs, t.spectrum(100).evecs
    w = s.laplacian()[1].diagonal()
    ss = refine._subsample(s.V, np.flatnonzero(s.referenced), args.samples)
    ts = refine._subsample(t.V, np.flatnonzero(t.referenced), args.samples)
    rows = np.ascontiguousarray(pt[ts])
    groups = max(1, ts.size // refine.GROUP_ROWS)
    build = _median_ms(lambda: _core.l2_groups(rows, groups), args.repeat)
    label = _core.l2_groups(rows, groups)
    order = np.argsort(label, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(label))]).astype(np.int64)
    print(
        f"{args.source} -> {args.target}: {ss.size} x {ts.size} samples, {groups} groups, "
        f"{cpu_model()}"
    )
    print(f"grouping (once per shape): {build:.1f} ms")
    for ki in (20, 60, 100):
        C = refine._fit(ps[ss, :ki], pt[m.map[ss], :ki], w[ss], True)
        q = np.ascontiguousarray(ps[ss, :ki] @ C)
        flat = np.ascontiguousarray(pt[ts, :ki])
        grouped = np.ascontiguousarray(pt[ts[order], :ki])
        base = _median_ms(lambda q=q, x=flat: _core.l2_nearest(q, x), args.repeat)
        fast = _median_ms(
            lambda q=q, x=grouped: _core.l2_nearest_grouped(q, x, starts), args.repeat
        )
        a = _core.l2_nearest(q, flat)[0]
        b = order[_core.l2_nearest_grouped(q, grouped, starts)[0]]
        print(
            f"k_i = {ki:3d}: grouped {fast:6.1f} ms, blocked {base:6.1f} ms, "
            f"{base / fast:.2f}x faster; identical answers {np.mean(a == b):.4f}"
        )


if __name__ == "__main__":
    main()
