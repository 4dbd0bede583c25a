"""Time hkmatch.plot on generated pairs up to 500k vertices (the issue's budget: seconds).

Draws, per size, the correspondence (two views), the correspondence with the error column,
and the error alone, to PNGs under /tmp; the map is the exact truth and the errors random
values at 1024 sampled target vertices (interpolated in between).

    python benchmarks/bench_plot.py [--n 5000 100000 500000]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import hkmatch
import matplotlib
import numpy as np
from _machine import cpu_model
from hkmatch import plot
from hkmatch.datasets import articulated_pair


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[5000, 100_000, 500_000])
    ap.add_argument("--out", default="/tmp/hkmatch_bench_plot")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    print(f"machine : {os.cpu_count()} cores, {cpu_model()}")
    print(
        f"versions: hkmatch {hkmatch.__version__}, numpy {np.__version__}, matplotlib "
        f"{matplotlib.__version__}, python {platform.python_version()}"
    )
    print()
    print(
        "| vertices | faces | correspondence, 2 views (s) | + error column (s) | error alone (s) |"
    )
    print("|---|---|---|---|---|")
    for n in args.n:
        pair = articulated_pair(n, seed=0)
        S = hkmatch.Shape(*pair.source, name="source")
        T = hkmatch.Shape(*pair.target, name="target")
        rng = np.random.default_rng(0)
        ids = rng.choice(T.n_vertices, 1024, replace=False)
        errs = (ids, rng.random(1024) * 0.2)
        R = plot._fit_rotation(T.V[pair.truth], S.V)
        times = []
        t = time.perf_counter()
        plot.correspondence(S, T, pair.truth, f"{args.out}/c{n}.png", target_rotation=R)
        times.append(time.perf_counter() - t)
        t = time.perf_counter()
        plot.correspondence(
            S, T, pair.truth, f"{args.out}/ce{n}.png", errors=errs, target_rotation=R
        )
        times.append(time.perf_counter() - t)
        t = time.perf_counter()
        plot.error(T, errs, f"{args.out}/e{n}.png")
        times.append(time.perf_counter() - t)
        print(f"| {S.n_vertices} | {S.n_faces} | " + " | ".join(f"{x:.2f}" for x in times) + " |")
    print()
    print(f"reproduce: python benchmarks/bench_plot.py --n {' '.join(map(str, args.n))}")


if __name__ == "__main__":
    main()
