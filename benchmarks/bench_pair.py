"""Benchmark: one real pair end to end and with both spectra cached, against one eigsh.

The issue's 12.5k-vertex pair (SCAPE mesh000 -> mesh037, read in place from
``$HKMATCH_DATA``, default ``../shared/data``; never copied) matched with the defaults:

- end to end: both shapes loaded fresh, both spectra computed (``--repeat`` runs);
- cached: the shapes loaded from a spectrum cache filled once before (a pair whose
  shapes a batch worker has not met yet);
- shapes kept: the same two cached Shapes matched again, so their shape-only parts
  (features, curvature, orientation operators, neighbour tables) are reused, as a
  batch worker that holds both shapes pays per pair;
- the baseline, in the same run: one scipy ``eigsh(L, 100, M, sigma=-1e-3)`` of the
  source, the exact shift-invert solve the pair's cost is compared with.

Printed: the median of each, its ratio to the baseline, the stage medians of the
cached runs and the issue's targets (3 s end to end, 1 s cached).

``--ab-local``: then the refinement's local iterations (``refine_map(local=True)``, the
default) against every iteration searching (``refine.LOCAL_FROM`` out of reach, the
oracle), alternated ``--repeat`` times on the same two cached shapes, with the
medians of the refinement stage and of the pair and their ratios.

``--ab-two-way``: the pair without the two-way check (``two_way=False``: the forward
run alone) against the default (step 9: the run back, and the judgement when the two
disagree), alternated ``--repeat`` times on the same two cached shapes, with the pair's
medians and their ratio: what step 9 costs.

    python benchmarks/bench_pair.py [--data $HKMATCH_DATA/scape] [--source mesh000]
                                    [--target mesh037] [--repeat 3] [--threads N]
                                    [--ab-local] [--ab-two-way]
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
    ap.add_argument("--ab-local", action="store_true", help="A/B of the local iterations")
    ap.add_argument("--ab-two-way", action="store_true", help="A/B of the two-way check")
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
        kept = _kept(paths, cache, args.repeat, args.threads)
        ab = _ab_local(paths, cache, args.repeat, args.threads) if args.ab_local else None
        ab2 = _ab_two_way(paths, cache, args.repeat, args.threads) if args.ab_two_way else None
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
    med_kept = statistics.median(kept)
    print(
        f"shapes kept (the same two Shapes matched again, as a batch worker that holds "
        f"them): {med_kept:.2f} s median of {args.repeat} {[round(x, 2) for x in kept]}, "
        f"{med_kept / base:.2f}x the baseline"
    )
    stages = [k for k in cached[0][1] if k != "total"]
    print(
        "stage medians, cached: "
        + ", ".join(
            f"{k} {statistics.median(c[1].get(k, 0.0) for c in cached):.2f}" for k in stages
        )
    )
    if ab is not None:
        (r_s, t_s), (r_l, t_l) = ab
        print(
            f"local iterations, {args.repeat} alternated runs on the same cached shapes: "
            f"refinement {r_s:.2f} -> {r_l:.2f} s ({r_l / r_s:.2f}x), "
            f"pair {t_s:.2f} -> {t_l:.2f} s ({t_l / t_s:.2f}x) "
            "(every iteration searching -> default)"
        )
    if ab2 is not None:
        one, two = ab2
        print(
            f"two-way check, {args.repeat} alternated runs on the same cached shapes: "
            f"pair {one:.2f} -> {two:.2f} s ({two / one:.2f}x) (two_way=False -> default)"
        )


def _kept(paths: list, cache: str, repeat: int, threads: int | None) -> list[float]:
    """Seconds per match of two Shapes kept in memory (their shape-only parts reused)."""
    import hkmatch

    s, t = (hkmatch.Shape.load(p, cache_dir=cache) for p in paths)
    hkmatch.match(s, t, threads=threads)
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        hkmatch.match(s, t, threads=threads)
        out.append(time.perf_counter() - t0)
    return out


def _ab_local(
    paths: list, cache: str, repeat: int, threads: int | None
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Medians (refinement, pair) with every iteration searching, then with the default."""
    import hkmatch
    from hkmatch import refine

    s, t = (hkmatch.Shape.load(p, cache_dir=cache) for p in paths)
    hkmatch.match(s, t, threads=threads)  # the shape-only parts, as in a batch
    default = refine.LOCAL_FROM
    runs: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    try:
        for _ in range(repeat):
            for local in (False, True):
                refine.LOCAL_FROM = default if local else float("inf")
                tm = hkmatch.match(s, t, threads=threads).timings
                runs[local].append((tm["refinement"], tm["total"]))
    finally:
        refine.LOCAL_FROM = default

    def med(rows: list[tuple[float, float]]) -> tuple[float, float]:
        return statistics.median(r[0] for r in rows), statistics.median(r[1] for r in rows)

    return med(runs[False]), med(runs[True])


def _ab_two_way(paths: list, cache: str, repeat: int, threads: int | None) -> tuple[float, float]:
    """Median seconds per pair without step 9 (``two_way=False``), then with it."""
    import hkmatch

    s, t = (hkmatch.Shape.load(p, cache_dir=cache) for p in paths)
    hkmatch.match(s, t, threads=threads)  # the shape-only parts, as in a batch
    runs: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeat):
        for two_way in (False, True):
            t0 = time.perf_counter()
            hkmatch.match(s, t, threads=threads, two_way=two_way)
            runs[two_way].append(time.perf_counter() - t0)
    return statistics.median(runs[False]), statistics.median(runs[True])


if __name__ == "__main__":
    main()
