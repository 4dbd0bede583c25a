"""Benchmark: the fast eigensolver against scipy's shift-invert Lanczos, same mesh, same run.

For each size, a generated shape (``hkmatch.datasets.articulated_pair(n).source``)
is built once; its Laplacian is shared by both solvers (not timed). Timed:

- exact: ``scipy.sparse.linalg.eigsh(L, k, M, sigma=-1e-5, which="LM", v0=...)``, the
  issue's baseline (what ``Shape.spectrum(solver="exact")`` runs);
- fast: ``Shape.spectrum(k, solver="fast")`` on a fresh Shape with the same Laplacian
  (everything the user pays: hierarchy, factorisations, iterations, residual test).

Printed per size: median seconds of each, their ratio, the largest relative
eigenvalue error of the non-zero eigenvalues, the largest deviation of the heat
kernel map ``t_j k_{t_j}(p, ·)`` at the default times (5 random ``p``; max abs over
vertices and times, relative to its max), the solver's own error estimate, its
levels and steps, and whether it fell back to the exact solve.

    python benchmarks/bench_eigen.py [--n 100000 500000] [--k 100] [--repeat 1] [--threads T]

Run it with one BLAS thread (OPENBLAS_NUM_THREADS=1 ...) on a machine as quiet as
you can get; the ratio is measured in one run, the seconds are not comparable
between machines. The 500k exact solve takes minutes and about 3 GiB.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time
import warnings

from _machine import cpu_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[100_000, 500_000])
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=1, help="timed runs of each solver (median)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="thread budget of the fast spectrum (default: all cores; the exact eigsh "
        "uses what OPENBLAS_NUM_THREADS allows)",
    )
    args = ap.parse_args()

    import hkmatch
    import numpy as np
    import scipy
    import scipy.sparse.linalg as spla
    from hkmatch import _eigen
    from hkmatch.shape import ShapeWarning

    rows = []
    for n in args.n:
        pair = hkmatch.datasets.articulated_pair(n, seed=args.seed)
        base = hkmatch.Shape(*pair.source, name=f"figure{n}")
        L, M = base.laplacian()
        nv = L.shape[0]
        v0 = np.random.default_rng(0).standard_normal(nv)
        t_exact, t_fast = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            we, Xe = spla.eigsh(L.tocsc(), k=args.k, M=M.tocsc(), sigma=-1e-5, which="LM", v0=v0)
            t_exact.append(time.perf_counter() - t0)
            print(f"n={nv} exact {t_exact[-1]:.2f}s", file=sys.stderr, flush=True)
            shape = hkmatch.Shape(*pair.source, name=f"figure{n}")
            shape._derived["lap"] = (L, M)  # the same Laplacian, not timed
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", ShapeWarning)
                t0 = time.perf_counter()
                spec = shape.spectrum(args.k, solver="fast", threads=args.threads)
                t_fast.append(time.perf_counter() - t0)
            print(f"n={nv} fast {t_fast[-1]:.2f}s", file=sys.stderr, flush=True)
        order = np.argsort(we)
        we, Xe = np.clip(we[order], 0, None), Xe[:, order]
        fell_back = any("falling back" in str(w.message) for w in caught)
        nz = we > 1e-8 * we[-1]
        rel = float(np.max(np.abs(spec.evals[nz] - we[nz]) / we[nz]))
        pts = np.random.default_rng(1).choice(nv, 5, replace=False)
        dev = _eigen.heat_kernel_deviation((we, Xe), (spec.evals, spec.evecs), pts)
        res = _eigen.last_result  # levels, steps and estimate of the timed run
        te, tf = statistics.median(t_exact), statistics.median(t_fast)
        rows.append((nv, te, tf, te / tf, rel, dev, res, fell_back))

    print(f"machine : {cpu_model()}, {len(os.sched_getaffinity(0))} cores")
    print(
        f"versions: python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, hkmatch {hkmatch.__version__}"
    )
    print(f"command : python benchmarks/bench_eigen.py {' '.join(sys.argv[1:])}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"peak RSS of the run: {peak:.2f} GiB")
    print()
    print(
        "| n | exact eigsh s | fast spectrum s | ratio | max rel. eigenvalue error | "
        "heat kernel map deviation | estimate | levels | steps | fell back |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---|---:|---|")
    for nv, te, tf, ratio, rel, dev, res, fb in rows:
        levels = " / ".join(str(x) for x in res.levels) if res and not fb else "-"
        print(
            f"| {nv} | {te:.2f} | {tf:.2f} | {ratio:.2f}x | {rel:.1e} | {dev:.1e} | "
            f"{res.error_estimate if res and not fb else float('nan'):.1e} | {levels} | "
            f"{res.steps if res and not fb else '-'} | {'yes' if fb else 'no'} |"
        )


if __name__ == "__main__":
    main()
