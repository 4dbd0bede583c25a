"""Benchmark: one real pair end to end and with both spectra cached, against one eigsh.

The issue's 12.5k-vertex pair (SCAPE mesh000 -> mesh037, read in place from
``$HKMATCH_DATA``, default ``../shared/data``; never copied) matched with the defaults:

- end to end: both shapes loaded fresh, both spectra computed (``--repeat`` runs);
- cached: the shapes loaded from a spectrum cache filled once before (what a batch
  over many shapes pays per pair);
- the baseline, in the same run: one scipy ``eigsh(L, 100, M, sigma=-1e-3)`` of the
  source, the exact shift-invert solve the pair's cost is compared with.

Printed: the median of each, its ratio to the baseline, the stage medians of the
cached runs and the issue's targets (3 s end to end, 1 s cached).

    python benchmarks/bench_pair.py [--data $HKMATCH_DATA/scape] [--source mesh000]
                                    [--target mesh037] [--repeat 3] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from _machine import DATA, cpu_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA / "scape"))
    ap.add_argument("--source", default="mesh000")
    ap.add_argument("--target", default="mesh037")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()

    import hkmatch
    import scipy.sparse.linalg as spla
    from hkmatch.groundtruth import load_benchmark

    bm = load_benchmark(args.data)
    paths = [bm.mesh_path(args.source), bm.mesh_path(args.target)]

    def run(cache_dir: str | None) -> tuple[float, dict]:
        s, t = (hkmatch.Shape.load(p, cache_dir=cache_dir) for p in paths)
        t0 = time.perf_counter()
        m = hkmatch.match(s, t, threads=args.threads)
        return time.perf_counter() - t0, m.timings

    first = hkmatch.Shape.load(paths[0])
    L, M = first.laplacian()
    t0 = time.perf_counter()
    spla.eigsh(L.tocsc(), 100, M.tocsc(), sigma=-1e-3)
    base = time.perf_counter() - t0

    e2e = [run(None)[0] for _ in range(args.repeat)]
    with tempfile.TemporaryDirectory() as cache:
        run(cache)  # fills the cache
        cached = [run(cache) for _ in range(args.repeat)]
    med_e2e = statistics.median(e2e)
    med_cached = statistics.median(c[0] for c in cached)
    n = first.n_vertices
    print(f"{args.source} -> {args.target} ({n} vertices), {cpu_model()}, threads={args.threads}")
    print(f"baseline: one scipy eigsh(k=100, shift-invert) of the source: {base:.2f} s")
    print(
        f"end to end (both spectra computed): {med_e2e:.2f} s median of {args.repeat} "
        f"{[round(x, 2) for x in e2e]}, {med_e2e / base:.2f}x the baseline (target 3 s)"
    )
    print(
        f"spectra cached: {med_cached:.2f} s median of {args.repeat} "
        f"{[round(c[0], 2) for c in cached]}, {med_cached / base:.2f}x the baseline (target 1 s)"
    )
    stages = [k for k in cached[0][1] if k != "total"]
    print(
        "stage medians, cached: "
        + ", ".join(
            f"{k} {statistics.median(c[1].get(k, 0.0) for c in cached):.2f}" for k in stages
        )
    )


if __name__ == "__main__":
    main()
