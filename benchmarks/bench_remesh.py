"""The same pairs with both meshes remeshed independently: another mesh of a body must match alike.

    python benchmarks/bench_remesh.py scape [--every 3] [--limit N] [--vertices 5000]
    python benchmarks/bench_remesh.py tosca --every 2
    python benchmarks/bench_remesh.py scape --pair mesh009:mesh070

Held-out benchmark humans come remeshed independently to about 5k vertices (the
tosca_r layout); faust_r and tosca_r are remeshed by one remesher only. Here each
mesh of a pair is decimated on its own to ``--vertices`` vertices by quadric edge
collapse (``fast-simplification``, a benchmark-only package: ``pip install
fast-simplification``; hkmatch does not depend on it), which gives the two shapes
different, anisotropic triangulations; the largest connected component is kept
(the decimation leaves a few loose triangles). Every pair (every K-th) is matched by
``hkmatch.match`` with its defaults twice in the same run: as given (the baseline)
and remeshed.

Ground truth of the remeshed pair: every remeshed source vertex takes the
original source vertex nearest to it, that vertex's counterpart in the dataset's
ground truth, and the remeshed target vertex nearest to the counterpart (the same
for the mirrored truth). Both maps are scored with ``hkmatch.evaluate.score`` on
its default points (1024 geodesic farthest-point samples), geodesics on the
target as matched, in units of sqrt(area); flips counted. Prints a Markdown table
and the means.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import hkmatch
import numpy as np
from hkmatch.evaluate import score
from hkmatch.groundtruth import GroundTruth
from hkmatch.shape import Shape
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import (  # noqa: E402
    add_pair_options,
    agreement_line,
    cpu_model,
    selected_pairs,  # noqa: E402
    shape_loader,
    timed_match,
)


def remeshed(shape: Shape, vertices: int) -> Shape:
    """``shape`` decimated to about ``vertices`` vertices, its largest component only."""
    try:
        import fast_simplification
    except ImportError:
        sys.exit("bench_remesh.py needs fast-simplification: pip install fast-simplification")
    V, F = shape.V, shape.F
    reduction = max(0.0, 1.0 - vertices / len(V))
    v, f = fast_simplification.simplify(V, F, target_reduction=reduction)
    import trimesh

    parts = trimesh.Trimesh(v, f, process=False).split(only_watertight=False)
    big = max(parts, key=lambda p: len(p.faces))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Shape(np.asarray(big.vertices), np.asarray(big.faces))


def _dense(n: int, src: np.ndarray, tgt: np.ndarray | None) -> np.ndarray | None:
    if tgt is None:
        return None
    out = np.full(n, -1, dtype=np.int64)
    out[src] = tgt
    return out


def transferred(gt: GroundTruth, S: Shape, T: Shape, Sr: Shape, Tr: Shape) -> GroundTruth:
    """``gt`` of (S, T) read on the remeshed (Sr, Tr) through nearest vertices."""
    near_s = cKDTree(S.V).query(Sr.V)[1]  # remeshed source vertex -> original source vertex
    to_tr = cKDTree(Tr.V)
    direct = _dense(S.n_vertices, gt.source_ids, gt.target_ids)
    mirror = (
        None
        if gt.sym_source_ids is not None
        else _dense(S.n_vertices, gt.source_ids, gt.sym_target_ids)
    )
    assert direct is not None
    j = direct[near_s]
    rows = np.flatnonzero(j >= 0)
    tgt = to_tr.query(T.V[j[rows]])[1].astype(np.int64)
    if gt.sym_source_ids is not None:  # mirrored truth at feature points: the nearest vertices
        assert gt.sym_target_ids is not None
        sym_src = cKDTree(Sr.V).query(S.V[gt.sym_source_ids])[1].astype(np.int64)
        sym_tgt = to_tr.query(T.V[gt.sym_target_ids])[1].astype(np.int64)
        return GroundTruth(
            rows.astype(np.int64), tgt, sym_target_ids=sym_tgt, sym_source_ids=sym_src, layout="vts"
        )
    sym = None
    if mirror is not None:
        jm = mirror[near_s][rows]
        if np.all(jm >= 0):
            sym = to_tr.query(T.V[jm])[1].astype(np.int64)
    return GroundTruth(rows.astype(np.int64), tgt, sym_target_ids=sym, layout="vts")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_pair_options(ap, every=3)
    ap.add_argument(
        "--vertices", type=int, default=5000, help="vertices per remeshed shape (default 5000)"
    )
    a = ap.parse_args()
    b, pairs = selected_pairs(ap, a)
    load = shape_loader(b)
    small: dict[str, Shape] = {}

    def get(name: str) -> tuple[Shape, Shape]:
        if name not in small:
            small[name] = remeshed(load(name), a.vertices)
        return load(name), small[name]

    print(f"# {a.dataset}: both meshes decimated independently to about {a.vertices} vertices")
    print(f"\n{os.cpu_count()} cores, {cpu_model()}, hkmatch {hkmatch.__version__}")
    print(f"command: python benchmarks/bench_remesh.py {' '.join(sys.argv[1:])}\n")
    print("| pair | n | error | flip | n (remeshed) | error (remeshed) | flip | s | s (remeshed) |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for si, ti in pairs:
        (S, Sr), (T, Tr) = get(si), get(ti)
        gt = b.ground_truth(si, ti, n_source=S.n_vertices, n_target=T.n_vertices)
        res = []
        for src, tgt, truth in ((S, T, gt), (Sr, Tr, transferred(gt, S, T, Sr, Tr))):
            m, dt = timed_match(src, tgt)
            sc = score(src, tgt, m.map, truth).summary()
            res.append((sc["mean"], bool(sc.get("flipped")), dt))
        (e0, f0, t0), (e1, f1, t1) = res
        rows.append((e0, e1, f0, f1))
        print(
            f"| {si} → {ti} | {S.n_vertices} | {e0:.4f} | {'yes' if f0 else ''} | "
            f"{Sr.n_vertices}/{Tr.n_vertices} | {e1:.4f} | {'yes' if f1 else ''} | "
            f"{t0:.1f} | {t1:.1f} |",
            flush=True,
        )
    print(agreement_line(rows, "remeshed", 4))


if __name__ == "__main__":
    main()
