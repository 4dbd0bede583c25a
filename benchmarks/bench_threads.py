"""Benchmark: oversubscription. A spectrum next to a second busy process, by thread budget.

``Shape.spectrum(100)`` of a generated shape (default 5000 vertices, the issue's
case) on a fresh Shape each time, median of ``--repeat`` runs, in one run:

- alone, ``threads=1`` (the single-thread time);
- next to one busy process (a pure-Python spin loop, one core), with ``threads=1``,
  ``threads=2`` and the default (``None``);
- the old behaviour for reference: scipy's ``eigsh`` with two OpenBLAS threads
  (``threadpool_limits(2)``) next to the busy process.

Target (issue 7): next to a busy process a spectrum is no slower than 1.3x its
single-thread time (the last column: the same neighbour, ``threads=1``). On a
machine that other jobs already load, "alone" is not quiet: a busy neighbour then
also halves the CPU share of every case, which the middle column shows.

    python benchmarks/bench_threads.py [--n 5000] [--k 100] [--repeat 3] [--solver exact]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time

from _machine import cpu_model

SPIN = "import time\nt = time.time() + 3600\nwhile time.time() < t:\n    pass\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--solver", default="exact", choices=["auto", "fast", "exact"])
    args = ap.parse_args()

    import hkmatch
    import numpy as np
    import scipy
    import scipy.sparse.linalg as spla
    from threadpoolctl import threadpool_limits

    pair = hkmatch.datasets.articulated_pair(args.n, seed=0)

    def spectrum(threads: int | None) -> float:
        s = hkmatch.Shape(*pair.source)
        s.laplacian()
        t0 = time.perf_counter()
        s.spectrum(args.k, solver=args.solver, threads=threads)
        return time.perf_counter() - t0

    def old_eigsh() -> float:
        s = hkmatch.Shape(*pair.source)
        L, M = s.laplacian()
        v0 = np.random.default_rng(0).standard_normal(L.shape[0])
        with threadpool_limits(limits=2):
            t0 = time.perf_counter()
            spla.eigsh(L.tocsc(), k=args.k, M=M.tocsc(), sigma=-1e-5, which="LM", v0=v0)
            return time.perf_counter() - t0

    def median(f, *a) -> float:  # type: ignore[no-untyped-def]
        return statistics.median(f(*a) for _ in range(args.repeat))

    spectrum(1)  # warm-up (imports, first factorisation)
    rows = [("alone, threads=1", median(spectrum, 1))]
    busy = subprocess.Popen([sys.executable, "-c", SPIN])
    try:
        time.sleep(0.5)
        rows.append(("busy neighbour, threads=1", median(spectrum, 1)))
        rows.append(("busy neighbour, threads=2", median(spectrum, 2)))
        rows.append(("busy neighbour, threads=None (default)", median(spectrum, None)))
        rows.append(("busy neighbour, old: eigsh with 2 BLAS threads", median(old_eigsh)))
    finally:
        busy.kill()
        busy.wait()
    base, busy1 = rows[0][1], rows[1][1]
    print(f"machine : {cpu_model()}, {len(os.sched_getaffinity(0))} cores (shared with other jobs)")
    print(
        f"versions: python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, hkmatch {hkmatch.__version__}"
    )
    print(f"command : python benchmarks/bench_threads.py {' '.join(sys.argv[1:])}")
    shape = f"articulated_pair({args.n}).source, spectrum({args.k}, solver={args.solver!r})"
    print(f"shape   : {shape}")
    print()
    print("| case | median s | / alone, threads=1 | / busy neighbour, threads=1 |")
    print("|---|---:|---:|---:|")
    for name, t in rows:
        rel = f"{t / busy1:.2f}x" if name.startswith("busy") else ""
        print(f"| {name} | {t:.2f} | {t / base:.2f}x | {rel} |")


if __name__ == "__main__":
    main()
