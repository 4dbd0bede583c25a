"""Benchmark: a 500k-vertex pair with k = 100 end to end, peak memory and time per stage.

The pair is ``hkmatch.datasets.articulated_pair(n_vertices, seed)`` (a generated
near-isometric articulated figure in two poses, target randomly permuted, with
the exact correspondence). The match runs in a fresh child process, so its peak
RSS (``getrusage(RUSAGE_SELF).ru_maxrss``) is that of one end-to-end run and
nothing else; a sampler thread in the child reads VmRSS every 50 ms so the peak
can be attributed to a stage.

    python benchmarks/bench_large.py [--n 500000] [--k 100] [--seed 0] [--threads N]
                                     [--budget-gib 8] [--budget-s 120] [--eval 2000]
                                     [--solver auto|fast|exact] [--cache-dir DIR]

Targets (issue 7): the 500k pair end to end within 120 s and 8 GiB peak RSS; the
table says whether each was met. ``--solver`` picks the eigensolver of both shapes
(default "auto": the fast multilevel solver at this size).

No disk cache by default: both spectra are computed in the run (that is what is
measured). With --cache-dir DIR (use /tmp) a first run computes and writes them
(the write is inside the spectrum stage), later runs read them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

from _machine import cpu_model

GIB = 1024**3


def machine() -> str:
    cpu = cpu_model()
    mem = ""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = f", {int(line.split()[1]) / 1024**2:.0f} GiB RAM"
                break
    except OSError:
        pass
    return f"{os.cpu_count()} logical cores, {cpu}{mem}, {platform.system()} {platform.release()}"


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _Sampler:
    """VmRSS every ``dt`` seconds, as (perf_counter, bytes)."""

    def __init__(self, dt: float = 0.05) -> None:
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._dt = dt
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.perf_counter(), _rss_bytes()))
            self._stop.wait(self._dt)

    def __enter__(self) -> _Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def peak(self, t0: float, t1: float) -> int:
        # the last sample before t0 too, so a stage shorter than dt still gets a value
        before = [b for t, b in self.samples if t < t0][-1:]
        return max(before + [b for t, b in self.samples if t0 <= t <= t1] or [0])


def child(args: argparse.Namespace) -> None:
    import hkmatch
    import numpy as np

    out: dict = {}
    with _Sampler() as smp:
        t0 = time.perf_counter()
        pair = hkmatch.datasets.articulated_pair(n_vertices=args.n, seed=args.seed)
        cache = args.cache_dir or None
        solver = getattr(args, "solver", None) or None
        src = hkmatch.Shape(
            pair.source_V, pair.source_F, name="source", cache_dir=cache, eigensolver=solver
        )
        tgt = hkmatch.Shape(
            pair.target_V, pair.target_F, name="target", cache_dir=cache, eigensolver=solver
        )
        t_data = time.perf_counter() - t0
        out["n_source"], out["n_target"] = src.n_vertices, tgt.n_vertices
        out["n_faces"] = src.n_faces
        out["dataset_s"] = t_data
        out["rss_before_match"] = _rss_bytes()
        out["maxrss_before_match"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        t_match0 = time.perf_counter()
        m = hkmatch.match(src, tgt, k=args.k, progress=True, threads=args.threads)
        t_match1 = time.perf_counter()
        out["maxrss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    # attribute the sampled peak RSS to stages: stages run one after another, in order
    stages = {}
    t = t_match0
    for name, sec in m.timings.items():
        if name == "total":
            continue
        stages[name] = {"s": sec, "peak_rss": smp.peak(t, t + sec)}
        t += sec
    out["stages"] = stages
    out["total_s"] = m.timings.get("total", t_match1 - t_match0)
    out["sampled_peak_dataset"] = smp.peak(0.0, t_match0)
    out["landmarks"] = m.landmarks.tolist()
    out["runner_up_ratio"] = m.runner_up_ratio
    out["orientation"] = m.orientation
    # accuracy against the exact truth
    t0 = time.perf_counter()
    out["exact"] = float(np.mean(m.map == pair.truth))
    rng = np.random.default_rng(args.seed)
    idx = np.sort(rng.choice(src.n_vertices, size=min(args.eval, src.n_vertices), replace=False))
    err = hkmatch.geodesic_error(tgt, m.map[idx], pair.truth[idx])
    out["n_eval"] = int(len(idx))
    out["geo_mean"] = float(np.mean(err))
    out["geo_median"] = float(np.median(err))
    out["within_0.01"] = float(np.mean(err <= 0.01))
    out["within_0.05"] = float(np.mean(err <= 0.05))
    out["eval_s"] = time.perf_counter() - t0
    Path(args.out).write_text(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=500_000, help="vertices per shape (approximate)")
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--budget-gib", type=float, default=8.0)
    ap.add_argument("--budget-s", type=float, default=120.0, help="target seconds of match()")
    ap.add_argument("--solver", default="auto", choices=["auto", "fast", "exact"])
    ap.add_argument("--eval", type=int, default=2000, help="random vertices for the geodesic error")
    ap.add_argument(
        "--cache-dir",
        default="",
        help="spectrum cache (default none; a hit skips the eigensolves, a miss adds the write)",
    )
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return

    import hkmatch
    import numpy as np
    import scipy

    out_path = Path(f"/tmp/hkmatch_bench_large_{os.getpid()}.json")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--out", str(out_path)]
    cmd += [
        "--n",
        str(args.n),
        "--k",
        str(args.k),
        "--seed",
        str(args.seed),
        "--eval",
        str(args.eval),
        "--solver",
        args.solver,
    ]
    if args.threads is not None:
        cmd += ["--threads", str(args.threads)]
    if args.cache_dir:
        cmd += ["--cache-dir", args.cache_dir]
    t0 = time.perf_counter()
    rc = subprocess.run(cmd).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        sys.exit(f"child process failed with exit code {rc}")
    r = json.loads(out_path.read_text())
    out_path.unlink()

    print(file=sys.stderr)
    print(f"machine : {machine()}")
    print(
        f"versions: python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, hkmatch {hkmatch.__version__}"
    )
    print(
        f"data    : hkmatch.datasets.articulated_pair(n_vertices={args.n}, seed={args.seed}): "
        f"{r['n_source']} / {r['n_target']} vertices, {r['n_faces']} faces, target permuted; "
        f"built in {r['dataset_s']:.1f}s (not in the stage times)"
    )
    print(
        f"run     : eigensolver={args.solver!r}; "
        f"hkmatch.match(source, target, k={args.k}, progress=True"
        f"{'' if args.threads is None else f', threads={args.threads}'}) in a child process, "
        + (f"spectrum cache {args.cache_dir}" if args.cache_dir else "no spectrum cache")
    )
    print()
    print("| stage | seconds | peak RSS in stage (GiB, sampled) |")
    print("|---|---:|---:|")
    for name, s in r["stages"].items():
        print(f"| {name} | {s['s']:.2f} | {s['peak_rss'] / GIB:.2f} |")
    untimed = r["total_s"] - sum(s["s"] for s in r["stages"].values())
    print(f"| (outside the stages: orientation set-up, bookkeeping) | {untimed:.2f} | |")
    in_time = "within" if r["total_s"] <= args.budget_s else "OVER"
    print(f"| **total (match)** | **{r['total_s']:.2f}** ({in_time} {args.budget_s:g} s) | |")
    print()
    peak = r["maxrss"] / GIB
    ok = "within" if peak <= args.budget_gib else "OVER"
    print("| measure | value |")
    print("|---|---:|")
    print(
        f"| peak RSS of the process (ru_maxrss) | {peak:.2f} GiB ({ok} {args.budget_gib:g} GiB) |"
    )
    print(f"| RSS after building the pair, before match | {r['rss_before_match'] / GIB:.2f} GiB |")
    print(f"| landmarks (source, target) | {r['landmarks']} |")
    print(
        f"| runner-up ratio / orientation | {r['runner_up_ratio']:.3f} / {r['orientation']:+.2f} |"
    )
    print(f"| fraction exact (all {r['n_source']} vertices) | {r['exact']:.4f} |")
    print(
        f"| geodesic error / sqrt(area), {r['n_eval']} random vertices: mean / median "
        f"| {r['geo_mean']:.4f} / {r['geo_median']:.4f} |"
    )
    print(f"| within 0.01 / 0.05 | {r['within_0.01']:.3f} / {r['within_0.05']:.3f} |")
    print(f"| wall time of the child (incl. data, evaluation {r['eval_s']:.1f}s) | {wall:.1f} s |")
    print()
    print("reproduce: python benchmarks/bench_large.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
