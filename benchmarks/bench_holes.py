"""The same pairs with small holes punched into both shapes: a few holes must not break a map.

    python benchmarks/bench_holes.py scape [--every 10] [--limit N] [--holes 4] [--radius 0.03]
    python benchmarks/bench_holes.py faust_r --every 3
    python benchmarks/bench_holes.py scape --pair mesh030:mesh049

Held-out benchmark humans (the Princeton TOSCA humans) come with a few small holes;
the sets here have none (SCAPE, faust_r) or few (TOSCA). Every pair of the dataset
(every K-th) is matched by ``hkmatch.match`` with its defaults twice in the same run:
on the meshes as given (the baseline) and on copies of both with ``--holes`` holes
each, every hole the faces whose centroid lies within ``--radius`` sqrt(area) of a
random vertex (seeded by the pair's position in the list of pairs run, independently on
the two shapes; ``--pair`` runs the given pairs). The vertices of
the removed faces stay in the mesh, unreferenced, so the ids and the benchmark's
ground truth are unchanged; hkmatch maps them to -1.

Both maps are scored with ``hkmatch.evaluate.score`` on the same points: 1024 of the
ground-truth rows whose source and target vertices both survive (seeded), geodesics
on the complete target, in units of sqrt(area); flips counted. Prints a Markdown
table and the means. Spectra of the complete meshes are cached in $HKMATCH_CACHE when
it is set.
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
from hkmatch.shape import Shape

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import (  # noqa: E402
    add_pair_options,
    cpu_model,
    selected_pairs,
    shape_loader,
    timed_match,
)

#: evaluated points per pair
POINTS = 1024


def punched(shape: Shape, holes: int, radius: float, seed: int) -> Shape:
    """``shape`` without the faces near ``holes`` random vertices (ids unchanged)."""
    V, F = shape.V, shape.F
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    r = radius * np.sqrt(area.sum())
    centres = V[np.random.default_rng(seed).choice(len(V), holes, replace=False)]
    fc = V[F].mean(axis=1)
    keep = np.ones(len(F), dtype=bool)
    for c in centres:
        keep &= np.linalg.norm(fc - c, axis=1) > r
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the ShapeWarning of the holes' unreferenced vertices
        return Shape(V, F[keep])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_pair_options(ap, every=10)
    ap.add_argument("--holes", type=int, default=4, help="holes per shape (default 4)")
    ap.add_argument(
        "--radius", type=float, default=0.03, help="hole radius in sqrt(area) (default 0.03)"
    )
    a = ap.parse_args()
    b, pairs = selected_pairs(ap, a)
    get = shape_loader(b)

    print(f"# {a.dataset}: {a.holes} holes of radius {a.radius} sqrt(area) in each shape")
    print(f"\n{os.cpu_count()} cores, {cpu_model()}, hkmatch {hkmatch.__version__}")
    print(f"command: python benchmarks/bench_holes.py {' '.join(sys.argv[1:])}\n")
    print(
        "| pair | removed faces | error | flip | error (holes) | flip | unmatched | s | s (holes) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for i, (si, ti) in enumerate(pairs):
        S, T = get(si), get(ti)
        Sh = punched(S, a.holes, a.radius, seed=2 * i)
        Th = punched(T, a.holes, a.radius, seed=2 * i + 1)
        gt = b.ground_truth(si, ti, n_source=S.n_vertices, n_target=T.n_vertices)
        ok = Sh.referenced[gt.source_ids] & Th.referenced[gt.target_ids]
        rows_ok = np.flatnonzero(ok)
        pick = np.random.default_rng(i).choice(rows_ok, min(POINTS, rows_ok.size), replace=False)
        pts = np.unique(gt.source_ids[pick])
        res = []
        for src, tgt in ((S, T), (Sh, Th)):
            m, dt = timed_match(src, tgt)
            sc = score(S, T, m.map, gt, points=pts).summary()
            res.append((sc["mean"], bool(sc.get("flipped")), dt, float(np.mean(m.map < 0))))
        (e0, f0, t0_, _), (e1, f1, t1, un) = res
        removed = (len(S.F) - len(Sh.F)) / len(S.F)
        rows.append((e0, e1, f0, f1))
        print(
            f"| {si} → {ti} | {removed:.1%} | {e0:.4f} | {'yes' if f0 else ''} | {e1:.4f} | "
            f"{'yes' if f1 else ''} | {un:.1%} | {t0_:.1f} | {t1:.1f} |",
            flush=True,
        )
    r = np.array(rows, dtype=float)
    print(
        f"\n{len(r)} pairs: mean {r[:, 0].mean():.4f} → {r[:, 1].mean():.4f} with holes; "
        f"flips {int(r[:, 2].sum())} → {int(r[:, 3].sum())}; worst change "
        f"{float(np.max(r[:, 1] - r[:, 0])):+.4f}"
    )


if __name__ == "__main__":
    main()
