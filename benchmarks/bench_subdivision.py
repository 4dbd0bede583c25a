"""The same pairs at two resolutions: each mesh and its 4x subdivision must match alike.

    python benchmarks/bench_subdivision.py scape [--every 8] [--limit N] [--shuffle]
    python benchmarks/bench_subdivision.py scape --pair mesh055:mesh052 [--pair ...]

Every pair of the dataset (every K-th) is matched by ``hkmatch.match`` with its
defaults twice: on the meshes as given and on both meshes subdivided once with
``trimesh.remesh.subdivide`` (each triangle split in four, about 4x the vertices; the
original vertices keep their ids, so the benchmark's ground truth applies unchanged).
``--shuffle`` also permutes the new midpoint vertices (seeded), so the result must not
depend on how the added vertices are numbered.  Both maps are scored with
``hkmatch.evaluate.score`` on the same ground-truth rows (1024 farthest-point samples of
the original vertices, geodesics on each resolution's own target, in units of
sqrt(area); flips counted).  Prints a Markdown table: error at each resolution, the
difference, and how many pairs are within 0.02 of each other (the issue's bar).
Spectra are cached in $HKMATCH_CACHE when it is set.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import hkmatch
import numpy as np
import trimesh
from hkmatch.evaluate import score
from hkmatch.shape import Shape

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import (  # noqa: E402
    add_pair_options,
    agreement_line,
    cpu_model,
    selected_pairs,
    shape_loader,
    timed_match,
)


def subdivided(shape: Shape, shuffle: bool, seed: int) -> Shape:
    """``shape`` split 1-to-4; original vertices keep their ids, new ones optionally permuted."""
    V, F = trimesh.remesh.subdivide(shape.V, shape.F)
    n0 = shape.n_vertices
    if shuffle:
        perm = np.arange(len(V))
        perm[n0:] = n0 + np.random.default_rng(seed).permutation(len(V) - n0)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(V))
        V, F = V[perm], inv[F]
    return Shape(V, F)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_pair_options(ap, every=8)
    ap.add_argument("--shuffle", action="store_true", help="permute the new vertices")
    a = ap.parse_args()
    b, pairs = selected_pairs(ap, a)
    load = shape_loader(b)
    fine: dict[str, Shape] = {}

    def get(name: str) -> tuple[Shape, Shape]:
        if name not in fine:
            fine[name] = subdivided(load(name), a.shuffle, seed=len(fine))
        return load(name), fine[name]

    print(f"# {a.dataset}: mesh vs 4x subdivision{' (new vertices shuffled)' if a.shuffle else ''}")
    print(f"\n{os.cpu_count()} cores, {cpu_model()}, hkmatch {hkmatch.__version__}")
    print(f"command: python benchmarks/bench_subdivision.py {' '.join(sys.argv[1:])}\n")
    print("| pair | n | error | flip | n (4x) | error (4x) | flip | diff | s | s (4x) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for si, ti in pairs:
        (S, S4), (T, T4) = get(si), get(ti)
        gt = b.ground_truth(si, ti, n_source=S.n_vertices, n_target=T.n_vertices)
        res = []
        for src, tgt in ((S, T), (S4, T4)):
            m, dt = timed_match(src, tgt)
            # the truth's rows are original vertices: valid ids at both resolutions
            sc = score(src, tgt, m.map, gt).summary()
            res.append((sc["mean"], bool(sc.get("flipped")), dt, src.n_vertices))
        (e1, f1, t1, n1), (e4, f4, t4, n4) = res
        rows.append((e1, e4, f1, f4))
        print(
            f"| {si} → {ti} | {n1} | {e1:.3f} | {'yes' if f1 else ''} | {n4} | {e4:.3f} | "
            f"{'yes' if f4 else ''} | {e4 - e1:+.3f} | {t1:.1f} | {t4:.1f} |",
            flush=True,
        )
    print(agreement_line(rows, "4x", 3))


if __name__ == "__main__":
    main()
