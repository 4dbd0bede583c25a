"""Benchmark: the automatic landmark search, hkmatch vs a Python loop over cKDTree queries.

Two poses of one TOSCA class (default cat0 -> cat1, 27.9k vertices), each subdivided
once with trimesh.remesh.subdivide (-> ~111k vertices; the original vertices keep
their ids as the first rows), k = 100 eigenpairs, T = 16 default time samples of
the source. P, Q: hkmatch.features of each shape, cut (strongest first) or padded
with Euclidean farthest-point samples to exactly --n-features each, so the search
is |P| x |Q| = 20 x 20 = 400 candidate pairs.

  search   : E(p, q) = sum_{x in sample} min_y ||Phi_p(x) - Psi_q(y)||_inf^2 for all
             400 pairs, sample = 1000 random source vertices (seed 0), as
             hkmatch.match does it.
  protocol : the search plus re-scoring the best pairs on all source vertices (12, as match())
             (steps 4 of hkmatch.match; the second landmark is not included).

hkmatch  : one call of hkmatch._core.landmark_energies (all pairs), median of --runs.
baseline : the same search written the obvious way with numpy + scipy: for each q,
           Psi_q over all target vertices (one GEMM) and cKDTree(Psi_q); for each p,
           Phi_p on the sample (GEMM), tree.query(p=inf, workers=-1), sum of squares.
           By default timed on all 400 pairs (~3-4 min); --baseline-q N times only N
           of the |Q| target features (all |P| sources each) and extrapolates linearly
           to |Q| -- a rough estimate, the cost per target feature varies ~4x. The
           re-scoring on all vertices is timed on --rescore-subset random source
           vertices per pair and extrapolated linearly to n.

    python benchmarks/bench_search.py [--shape cat] [--src 0] [--dst 1] [--n-features 20]
                                      [--sample 1000] [--rescore 12] [--runs 3]
                                      [--baseline-q 20] [--rescore-subset 5000]

Data: $HKMATCH_DATA (default ../shared/data relative to the repo root).
Spectra are cached by hkmatch.Shape in /tmp/hkmatch_bench_cache (first run: two
111k-vertex eigensolves, a few minutes).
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
from _machine import DATA, cpu_model
from scipy.spatial import cKDTree

CACHE = Path("/tmp/hkmatch_bench_cache")
K_EIG = 100
N_TIMES = 16


def machine() -> str:
    cpu = cpu_model()
    try:
        load = " (load average {:.1f} {:.1f} {:.1f} at start)".format(*os.getloadavg())
    except OSError:
        load = ""
    return f"{os.cpu_count()} logical cores, {cpu}, {platform.system()} {platform.release()}{load}"


def subdivided_shape(name: str):  # -> hkmatch.Shape
    import hkmatch
    import trimesh.remesh

    base = hkmatch.Shape.load(DATA / "tosca" / "meshes" / f"{name}.off")
    V, F = trimesh.remesh.subdivide(base.V, base.F)
    # subdivide keeps the original vertices as the first rows, in order
    assert np.array_equal(np.asarray(V)[: base.n_vertices], base.V)
    return hkmatch.Shape(
        np.asarray(V, dtype=np.float64),
        np.asarray(F, dtype=np.int64),
        name=f"{name}-sub1",
        cache_dir=CACHE,
    )


def fps_pad(points: np.ndarray, chosen: np.ndarray, n: int) -> np.ndarray:
    """Extend ``chosen`` to ``n`` ids by Euclidean farthest-point sampling."""
    out = list(chosen.tolist())
    if not out:
        out = [0]
    d = np.full(len(points), np.inf)
    for c in out:
        d = np.minimum(d, np.linalg.norm(points - points[c], axis=1))
    while len(out) < n:
        c = int(np.argmax(d))
        out.append(c)
        d = np.minimum(d, np.linalg.norm(points - points[c], axis=1))
    return np.asarray(out[:n], dtype=np.int64)


def candidate_set(shape, spec, n: int) -> tuple[np.ndarray, int]:  # noqa: ANN001
    import hkmatch

    f = hkmatch.features(shape, k=spec)
    n_feat = len(f)
    if n_feat >= n:
        return f[:n], n_feat
    return fps_pad(shape.V_normalized, f, n), n_feat


def coef(evecs: np.ndarray, evals: np.ndarray, times: np.ndarray, p: int) -> np.ndarray:
    """(k, T) matrix with Phi_p = evecs @ coef:  t_j e^{-t_j λ_i} φ_i(p)."""
    return times[None, :] * np.exp(-np.outer(evals, times)) * evecs[p][:, None]


def baseline(
    src_evecs: np.ndarray,
    src_evals: np.ndarray,
    tgt_evecs: np.ndarray,
    tgt_evals: np.ndarray,
    times: np.ndarray,
    pairs: np.ndarray,
    query: np.ndarray,
) -> np.ndarray:
    """E for each (p, q) row of ``pairs``, on source vertices ``query``: the obvious way."""
    out = np.empty(len(pairs))
    S = src_evecs[query]
    trees: dict[int, cKDTree] = {}
    for r, (p, q) in enumerate(pairs.tolist()):
        tree = trees.get(q)
        if tree is None:
            trees.clear()  # pairs come grouped by q: one tree alive at a time
            tree = trees[q] = cKDTree(tgt_evecs @ coef(tgt_evecs, tgt_evals, times, q))
        d, _ = tree.query(S @ coef(src_evecs, src_evals, times, p), p=np.inf, workers=-1)
        out[r] = float(np.sum(d * d))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--shape", default="cat")
    ap.add_argument("--src", default="0")
    ap.add_argument("--dst", default="1")
    ap.add_argument("--n-features", type=int, default=20)
    ap.add_argument("--sample", type=int, default=1000)
    ap.add_argument("--rescore", type=int, default=12)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument(
        "--baseline-q", type=int, default=20, help="target features timed for the baseline"
    )
    ap.add_argument(
        "--rescore-subset",
        type=int,
        default=5000,
        help="source vertices per pair timed for the baseline re-scoring (0: all)",
    )
    args = ap.parse_args()

    import hkmatch
    from hkmatch import _core

    src_name, dst_name = f"{args.shape}{args.src}", f"{args.shape}{args.dst}"
    t0 = time.perf_counter()
    src, tgt = subdivided_shape(src_name), subdivided_shape(dst_name)
    ss, ts = src.spectrum(K_EIG), tgt.spectrum(K_EIG)
    print(f"# shapes + spectra: {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    times = hkmatch.default_times(ss, N_TIMES)
    P, nP = candidate_set(src, ss, args.n_features)
    Q, nQ = candidate_set(tgt, ts, args.n_features)
    pp, qq = np.meshgrid(P, Q, indexing="ij")
    pairs = np.stack([pp.ravel(), qq.ravel()], axis=1)  # grouped by p, as in match()
    cands = np.ascontiguousarray(pairs[:, None, :])
    n = src.n_vertices
    rng = np.random.default_rng(0)
    sample = np.sort(rng.choice(n, size=min(args.sample, n), replace=False)).astype(np.int64)
    A = (ss.evecs, ss.evals, ts.evecs, ts.evals, times)

    # -- hkmatch ------------------------------------------------------------------
    t_search, t_proto = [], []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        e_ours = _core.landmark_energies(*A, cands, sample)
        t1 = time.perf_counter()
        top = pairs[np.lexsort((pairs[:, 1], pairs[:, 0], e_ours))[: args.rescore]]
        _core.landmark_energies(*A, np.ascontiguousarray(top[:, None, :]), None)
        t2 = time.perf_counter()
        t_search.append(t1 - t0)
        t_proto.append(t2 - t0)
    ours_search, ours_proto = float(np.median(t_search)), float(np.median(t_proto))
    print(f"# hkmatch search {t_search}, protocol {t_proto}", file=sys.stderr)

    # -- baseline: all P against a subset of Q ------------------------------------
    nq = min(args.baseline_q, len(Q))
    q_sub = Q[np.sort(np.random.default_rng(1).choice(len(Q), nq, replace=False))]
    bpairs = np.stack(np.meshgrid(P, q_sub, indexing="xy"), axis=-1).reshape(-1, 2)  # grouped by q
    t0 = time.perf_counter()
    e_base = baseline(*A, bpairs, sample)
    base_sub = time.perf_counter() - t0
    base_search = base_sub * len(Q) / nq
    print(f"# baseline search: {base_sub:.1f}s for {len(bpairs)} pairs", file=sys.stderr)
    # compare on the shared pairs
    key = {(int(p), int(q)): e for (p, q), e in zip(pairs.tolist(), e_ours)}
    e_ours_shared = np.array([key[(int(p), int(q))] for p, q in bpairs.tolist()])
    rel = float(np.max(np.abs(e_ours_shared - e_base) / np.abs(e_base)))
    argmin_same = bool(np.argmin(e_ours_shared) == np.argmin(e_base))
    # the baseline's ranking of the shared pairs vs ours (strict order, ties by ids)
    order_same = bool(
        np.array_equal(
            np.lexsort((bpairs[:, 1], bpairs[:, 0], e_base)),
            np.lexsort((bpairs[:, 1], bpairs[:, 0], e_ours_shared)),
        )
    )

    # -- baseline re-scoring of the best pairs on all source vertices -------------
    if args.rescore_subset and args.rescore_subset < n:
        rq = np.sort(np.random.default_rng(2).choice(n, args.rescore_subset, replace=False))
    else:
        rq = np.arange(n)
    rtop = top[np.argsort(top[:, 1], kind="stable")]  # grouped by q: one tree per q
    t0 = time.perf_counter()
    e_rbase = baseline(*A, rtop, rq)
    base_rsub = time.perf_counter() - t0
    base_rescore = base_rsub * n / len(rq)
    e_rours = _core.landmark_energies(
        *A, np.ascontiguousarray(rtop[:, None, :]), rq.astype(np.int64)
    )
    rel_r = float(np.max(np.abs(e_rours - e_rbase) / np.abs(e_rbase)))
    print(
        f"# baseline rescoring: {base_rsub:.1f}s for {len(rtop)} pairs x {len(rq)}", file=sys.stderr
    )
    base_proto = base_search + base_rescore

    ok = rel < 1e-9 and rel_r < 1e-9 and argmin_same
    best = pairs[int(np.argmin(e_ours))]
    print(f"machine : {machine()}")
    print(
        f"versions: python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, hkmatch {hkmatch.__version__}"
    )
    print(
        f"data    : TOSCA {src_name} -> {dst_name} subdivided once: {src.n_vertices} / "
        f"{tgt.n_vertices} vertices, k={K_EIG}, T={N_TIMES} (default_times of the source)"
    )
    pad = []
    for side, nf in (("P", nP), ("Q", nQ)):
        if nf >= args.n_features:
            pad.append(f"{side}: {args.n_features} strongest of {nf} features")
        else:
            pad.append(f"{side}: {nf} features + {args.n_features - nf} farthest-point samples")
    print(f"cands   : {'; '.join(pad)}")
    print(
        "baseline: python loop, numpy GEMM + cKDTree(Psi_q).query(p=inf, workers=-1), one run; "
        + (
            f"search timed on all {len(bpairs)} pairs ({base_sub:.1f}s)"
            if nq == len(Q)
            else f"search timed on {nq} of {len(Q)} target features x all {len(P)} sources "
            f"({len(bpairs)} pairs, {base_sub:.1f}s) and extrapolated x{len(Q) / nq:g}"
        )
        + (
            f"; re-scoring timed on all {n} vertices ({base_rsub:.1f}s)"
            if len(rq) == n
            else f"; re-scoring timed on {len(rq)} of {n} source vertices ({base_rsub:.1f}s) "
            f"and extrapolated x{n / len(rq):.1f}"
        )
    )
    print(f"hkmatch : _core.landmark_energies, default threads, median of {args.runs} runs")
    print(
        f"checks  : max rel. energy error {rel:.1e} on {len(bpairs)} search pairs, {rel_r:.1e} on "
        f"{len(rtop)} re-scored pairs ({len(rq)} vertices); argmin of the shared pairs "
        f"{'agrees' if argmin_same else 'DIFFERS'}; full ranking of the shared pairs "
        f"{'agrees' if order_same else 'differs'}; best pair overall (ours) {tuple(best.tolist())}"
        f"{'' if ok else '  *** CHECK FAILED ***'}"
    )
    print()
    print("| what | n vertices | pairs | sample | hkmatch s | baseline s | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    print(
        f"| search (all pairs on the sample) | {n} | {len(P)}x{len(Q)} | {len(sample)} | "
        f"{ours_search:.2f} | {base_search:.1f} | {base_search / ours_search:.0f}x |"
    )
    print(
        f"| protocol (search + re-score best {len(top)} on all vertices) | {n} | {len(P)}x{len(Q)} "
        f"| {len(sample)} + {len(top)}x{n} | {ours_proto:.2f} | {base_proto:.1f} | "
        f"{base_proto / ours_proto:.0f}x |"
    )
    print()
    print("reproduce: python benchmarks/bench_search.py " + " ".join(sys.argv[1:]))
    if not ok:
        sys.exit(1)


if __name__ == "__main__":
    main()
