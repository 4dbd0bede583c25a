"""Benchmark: exact L-infinity nearest neighbour, hkmatch vs scipy cKDTree(p=inf).

Real heat-kernel-map vectors of two poses of one TOSCA class (subdivided once to
~111k vertices); queries = source vectors, data = target vectors.

    python benchmarks/bench_linf.py [--shape cat] [--src 0] [--dst 1] [--landmark 0]
                                    [--subset 5000] [--dims 16 32] [--full-scipy]

Data: $HKMATCH_DATA (default ../shared/data relative to the repo root).
Eigenpairs and vectors are cached in /tmp/hkmatch_bench_*.npz.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from _machine import DATA, cpu_model
from scipy.spatial import cKDTree

K_EIG = 100


def cotan_laplacian(V: np.ndarray, F: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Cotangent stiffness (positive semi-definite) and lumped barycentric mass."""
    n = len(V)
    i, j, k = F[:, 0], F[:, 1], F[:, 2]
    e0, e1, e2 = V[k] - V[j], V[i] - V[k], V[j] - V[i]  # opposite i, j, k
    area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    safe = np.maximum(area2, 1e-300)

    def cot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return -np.einsum("ij,ij->i", a, b) / safe

    c_i, c_j, c_k = cot(e1, e2), cot(e2, e0), cot(e0, e1)
    rows = np.concatenate([j, k, i])
    cols = np.concatenate([k, i, j])
    w = 0.5 * np.concatenate([c_i, c_j, c_k])
    W = sp.coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    W = W + W.T
    L = sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    mass = np.zeros(n)
    np.add.at(mass, F.ravel(), np.repeat(area2 / 6.0, 3))
    return L.tocsr(), sp.diags(mass).tocsr()


def load_spectrum(name: str) -> tuple[np.ndarray, np.ndarray]:
    cache = Path(f"/tmp/hkmatch_bench_{name}_sub1_k{K_EIG}.npz")
    if cache.exists():
        z = np.load(cache)
        return z["evals"], z["evecs"]
    import trimesh
    import trimesh.remesh

    mesh = trimesh.load(DATA / "tosca" / "meshes" / f"{name}.off", process=False)
    V, F = trimesh.remesh.subdivide(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    V = V / np.sqrt(area.sum())
    L, M = cotan_laplacian(V, F)
    t0 = time.perf_counter()
    evals, evecs = sla.eigsh(L, K_EIG, M, sigma=-1e-8)
    print(f"# eigsh {name}: n={len(V)} {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    order = np.argsort(evals)
    evals, evecs = evals[order], np.ascontiguousarray(evecs[:, order])
    np.savez(cache, evals=evals, evecs=evecs)
    return evals, evecs


def hkm(evecs: np.ndarray, evals: np.ndarray, times: np.ndarray, p: int) -> np.ndarray:
    coef = times[None, :] * np.exp(-np.outer(evals, times)) * evecs[p][:, None]
    return np.ascontiguousarray(evecs @ coef)


def vectors(d: int, src: str, dst: str, landmark: int) -> tuple[np.ndarray, np.ndarray]:
    cache = Path(f"/tmp/hkmatch_bench_hkm_{src}_{dst}_p{landmark}_d{d}.npz")
    if cache.exists():
        z = np.load(cache)
        return z["query"], z["data"]
    ev_s, phi_s = load_spectrum(src)
    ev_t, phi_t = load_spectrum(dst)
    lam1 = ev_s[1]  # first nonzero eigenvalue (one component)
    times = np.geomspace(4 * np.log(10) / ev_s[-1], 4 * np.log(10) / lam1, d)
    query = hkm(phi_s, ev_s, times, landmark)
    data = hkm(phi_t, ev_t, times, landmark)
    np.savez(cache, query=query, data=data, times=times)
    return query, data


def machine() -> str:
    cpu = cpu_model()
    return f"{os.cpu_count()} logical cores, {cpu}, {platform.system()} {platform.release()}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--shape", default="cat")
    ap.add_argument("--src", default="0")
    ap.add_argument("--dst", default="1")
    ap.add_argument("--landmark", type=int, default=0, help="vertex id (same id on both poses)")
    ap.add_argument("--subset", type=int, default=5000, help="queries timed with cKDTree")
    ap.add_argument("--dims", type=int, nargs="+", default=[16, 32])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--full-scipy", action="store_true", help="time cKDTree on all queries")
    args = ap.parse_args()

    import hkmatch
    from hkmatch import _core

    src, dst = f"{args.shape}{args.src}", f"{args.shape}{args.dst}"
    rows = []
    for d in args.dims:
        query, data = vectors(d, src, dst, args.landmark)
        n = len(query)
        # hkmatch: median of `runs` runs on all queries (tree build included).
        times = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            idx, dist = _core.linf_nearest(query, data)
            times.append(time.perf_counter() - t0)
        ours = float(np.median(times))
        # scipy: build + query, on all queries or a random subset (extrapolated).
        rng = np.random.default_rng(0)
        sub = (
            np.arange(n) if args.full_scipy else np.sort(rng.choice(n, args.subset, replace=False))
        )
        t0 = time.perf_counter()
        tree = cKDTree(data)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        ref_d, ref_i = tree.query(query[sub], p=np.inf, workers=-1)
        t_query = time.perf_counter() - t0
        scipy_s = t_build + t_query * n / len(sub)
        # Same answers on the subset: distances bitwise equal, indices equal up to ties.
        assert np.array_equal(dist[sub], ref_d), "distances differ from cKDTree"
        diff = np.flatnonzero(idx[sub] != ref_i)
        for j in diff:
            q = query[sub[j]]
            dj = np.abs(data - q).max(axis=1)
            tied = np.flatnonzero(dj == ref_d[j])
            assert idx[sub[j]] == tied.min() and ref_i[j] in tied, "index differs beyond a tie"
        rows.append((n, len(data), d, len(sub), scipy_s, ours, scipy_s / ours, len(diff)))
        print(
            f"# d={d}: ours {times}, scipy build {t_build:.3f}s + query {t_query:.2f}s"
            f" on {len(sub)} queries",
            file=sys.stderr,
        )

    print(f"machine : {machine()}")
    print(
        f"versions: python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, hkmatch {getattr(hkmatch, '__version__', _core.__version__)}"
    )
    print(
        f"data    : TOSCA {src} -> {dst}, subdivided once, k={K_EIG}, landmark vertex "
        f"{args.landmark}, times geomspace(4 ln10/λ_k, 4 ln10/λ_1, d) of {src}"
    )
    extra = "all queries" if args.full_scipy else f"{args.subset} random queries, extrapolated to n"
    print(f"scipy   : cKDTree(data) + query(p=inf, workers=-1), {extra}")
    print(f"hkmatch : _core.linf_nearest(query, data), default threads, median of {args.runs} runs")
    print()
    print("| n queries | m data | d | scipy s | hkmatch s | ratio | checked | index ties |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, m, d, ns, sc, ou, ratio, ties in rows:
        print(f"| {n} | {m} | {d} | {sc:.2f} | {ou:.3f} | {ratio:.0f}x | {ns} | {ties} |")
    print()
    print("reproduce: python benchmarks/bench_linf.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
