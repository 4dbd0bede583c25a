"""Benchmark: seconds per stage of ``hkmatch.match(k=100)`` at n = 12.5k, 50k, 200k, 500k.

One generated pair per size (``hkmatch.datasets.articulated_pair(n, seed)``, the
target permuted, exact truth), each matched end to end in a fresh child process
(``bench_large.py --child``: both spectra computed, no cache). Printed: a table of
seconds per stage and size, and for each stage its growth exponent between the
two largest sizes, ``log(t_b / t_a) / log(n_b / n_a)``, beside that of
``n log n`` (about 1.07 there): a stage that grows no faster than ``n log n``
has an exponent at or below it (timing noise on a shared machine is about ±0.1).

    python benchmarks/bench_scaling.py [--n 12500 50000 200000 500000] [--k 100]
                                       [--threads N] [--solver auto|fast|exact]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path

from _machine import cpu_model

HERE = Path(__file__).resolve().parent


def run(n: int, args: argparse.Namespace) -> dict:
    out = Path(f"/tmp/hkmatch_bench_scaling_{os.getpid()}_{n}.json")
    cmd = [sys.executable, str(HERE / "bench_large.py"), "--child", "--out", str(out)]
    cmd += ["--n", str(n), "--k", str(args.k), "--seed", str(args.seed), "--eval", "500"]
    cmd += ["--solver", args.solver]
    if args.threads is not None:
        cmd += ["--threads", str(args.threads)]
    rc = subprocess.run(cmd).returncode
    if rc != 0:
        sys.exit(f"the child process for n={n} failed with exit code {rc}")
    r = json.loads(out.read_text())
    out.unlink()
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[12_500, 50_000, 200_000, 500_000])
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--solver", default="auto", choices=["auto", "fast", "exact"])
    args = ap.parse_args()

    import hkmatch
    import numpy as np
    import scipy

    results = {}
    for n in args.n:
        results[n] = run(n, args)
        stages_n = ", ".join(f"{k} {v['s']:.2f}" for k, v in results[n]["stages"].items())
        print(
            f"n={n}: {results[n]['total_s']:.1f} s ({stages_n}; peak "
            f"{results[n]['maxrss'] / 2**30:.2f} GiB)",
            file=sys.stderr,
            flush=True,
        )

    sizes = sorted(results)
    stages: list[str] = []
    for n in sizes:
        stages += [s for s in results[n]["stages"] if s not in stages]
    print(f"machine : {cpu_model()}, {len(os.sched_getaffinity(0))} cores")
    print(
        f"versions: python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, hkmatch {hkmatch.__version__}"
    )
    print(f"command : python benchmarks/bench_scaling.py {' '.join(sys.argv[1:])}")
    print()
    nv = {n: results[n]["n_source"] for n in sizes}
    head = " | ".join(f"n={nv[n]}" for n in sizes)
    print(f"| stage | {head} | growth exponent (last two sizes) |")
    print("|---|" + "---:|" * len(sizes) + "---:|")

    def exponent(ta: float, tb: float) -> str:
        a, b = nv[sizes[-2]], nv[sizes[-1]]
        if len(sizes) < 2 or ta <= 0.05 or tb <= 0:
            return "-"
        return f"{math.log(tb / ta) / math.log(b / a):.2f}"

    for st in stages + ["total"]:
        if st == "total":
            ts = [results[n]["total_s"] for n in sizes]
        else:
            ts = [results[n]["stages"].get(st, {"s": float("nan")})["s"] for n in sizes]
        cells = " | ".join(f"{t:.2f}" for t in ts)
        print(f"| {st} | {cells} | {exponent(ts[-2], ts[-1]) if len(ts) > 1 else '-'} |")
    if len(sizes) > 1:
        a, b = nv[sizes[-2]], nv[sizes[-1]]
        ref = math.log(b * math.log(b) / (a * math.log(a))) / math.log(b / a)
        print("| (n log n) |" + " |" * len(sizes) + f" {ref:.2f} |")
    peaks = " | ".join(f"{results[n]['maxrss'] / 2**30:.2f}" for n in sizes)
    print(f"| peak RSS GiB | {peaks} | |")
    exact = " | ".join(f"{results[n]['exact']:.3f}" for n in sizes)
    print(f"| fraction exact | {exact} | |")
    geo = " | ".join(f"{results[n]['geo_mean']:.4f}" for n in sizes)
    print(f"| mean geodesic error (500 random vertices) | {geo} | |")


if __name__ == "__main__":
    main()
