"""Cotangent against robust (intrinsic Delaunay, tufted) Laplacian: accuracy and time.

Sets, each matched with default options and ``Shape(laplacian=...)`` for both:

- ``tosca_r``: the first N pairs of the remeshed TOSCA set, as they are;
- ``scape-degraded``: the first N SCAPE pairs, both meshes degraded with random
  edge flips (20 % of the interior edges; needle and obtuse triangles) and a
  vertex jitter of 20 % of the mean edge length (vertex ids unchanged, so the
  benchmark's truth holds);
- ``scape-decimated``: the same pairs, each mesh decimated to 30 % of its faces
  with fast-simplification (quadric error; the truth goes through the nearest
  original vertex on both sides).

Printed per set and Laplacian: mean error (Princeton protocol, 1024 samples,
flips counted), flipped pairs, median seconds per pair (match only).

    python benchmarks/bench_laplacian.py [--pairs 10] [--stride 1] [--sets tosca_r,...]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

import hkmatch  # noqa: E402
import numpy as np  # noqa: E402
from _machine import DATA, cpu_model  # noqa: E402
from defect_meshes import flip_edges  # noqa: E402
from hkmatch.evaluate import score  # noqa: E402
from hkmatch.groundtruth import load_benchmark  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402


def degrade(V: np.ndarray, F: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    e = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1).mean()
    return V + 0.2 * e * rng.standard_normal(V.shape) / np.sqrt(3), flip_edges(V, F, 0.2, seed)


def decimate(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import fast_simplification

    Vd, Fd = fast_simplification.simplify(V.astype(np.float32), F.astype(np.int32), 0.7)
    return np.asarray(Vd, dtype=np.float64), np.asarray(Fd, dtype=np.int64)


def run_set(
    name: str, n_pairs: int, stride: int = 1
) -> list[tuple[str, str, str, float, bool, float]]:
    rows = []
    dataset = "tosca_r" if name == "tosca_r" else "scape"
    bench = load_benchmark(DATA / dataset)
    for source, target in bench.pairs[::stride][:n_pairs]:
        S0 = hkmatch.Shape.load(bench.mesh_path(source))
        T0 = hkmatch.Shape.load(bench.mesh_path(target))
        gt = bench.ground_truth(source, target, n_source=S0.n_vertices, n_target=T0.n_vertices)
        if name == "tosca_r":
            (Vs, Fs), (Vt, Ft), truth = (S0.V, S0.F), (T0.V, T0.F), gt
        elif name == "scape-degraded":
            (Vs, Fs), (Vt, Ft), truth = degrade(S0.V, S0.F, 1), degrade(T0.V, T0.F, 2), gt
        else:
            (Vs, Fs), (Vt, Ft) = decimate(S0.V, S0.F), decimate(T0.V, T0.F)
            dense = np.full(S0.n_vertices, -1, dtype=np.int64)
            dense[gt.source_ids] = gt.target_ids
            near_s = cKDTree(S0.V).query(Vs)[1]  # decimated source -> original source
            t_of = dense[near_s]
            near_t = cKDTree(Vt).query(T0.V)[1]  # original target -> decimated target
            truth = np.where(t_of >= 0, near_t[np.maximum(t_of, 0)], -1)
        for lap in ("cotangent", "robust"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", hkmatch.ShapeWarning)
                S = hkmatch.Shape(Vs, Fs, name=source, laplacian=lap)
                T = hkmatch.Shape(Vt, Ft, name=target, laplacian=lap)
                t0 = time.perf_counter()
                m = hkmatch.match(S, T)
                dt = time.perf_counter() - t0
            sc = score(S, T, m.map, truth)
            rows.append((name, f"{source}->{target}", lap, sc.mean, bool(sc.flipped), dt))
            print(f"  {name} {source}->{target} {lap:<9} {sc.mean:.3f} "
                  f"{'flip' if sc.flipped else '    '} {dt:.1f}s", flush=True)  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--sets", default="tosca_r,scape-degraded,scape-decimated")
    ap.add_argument("--stride", type=int, default=1, help="take every STRIDE-th pair")
    args = ap.parse_args()
    print(f"# bench_laplacian: {args.pairs} pairs per set; {cpu_model()}")
    print(f"# python {platform.python_version()}; hkmatch {hkmatch.__version__}")
    print(
        f"# command: python benchmarks/bench_laplacian.py --pairs {args.pairs} --sets {args.sets}"
    )
    rows = []
    for name in args.sets.split(","):
        rows += run_set(name, args.pairs, args.stride)
    print(f"{'set':<16} {'laplacian':<10} {'pairs':>5} {'mean':>6} {'flipped':>7} {'median s':>8}")
    for name in args.sets.split(","):
        for lap in ("cotangent", "robust"):
            r = [x for x in rows if x[0] == name and x[2] == lap]
            if not r:
                continue
            mean = float(np.mean([x[3] for x in r]))
            flips = sum(x[4] for x in r)
            sec = statistics.median(x[5] for x in r)
            print(f"{name:<16} {lap:<10} {len(r):>5} {mean:>6.3f} {flips:>7} {sec:>8.1f}")


if __name__ == "__main__":
    main()
