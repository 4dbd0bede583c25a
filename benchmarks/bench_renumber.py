"""The same pairs with every vertex renumbered: how much a map depends on the vertex order.

    python benchmarks/bench_renumber.py scape [--every 8] [--limit N] [--seed 1]
    python benchmarks/bench_renumber.py scape --pair mesh033:mesh064 [--pair ...]

A mesh read from another file format or another exporter often has the same
surface with its vertices in another order. Every pair of the dataset (every K-th)
is matched by ``hkmatch.match`` with its defaults twice in the same run: as given
(the baseline) and with the vertices of both meshes permuted at random (seeded per
pair and shape; faces renumbered alike, so the surfaces are identical). The second
map is read back in the original numbering and both are scored with
``hkmatch.evaluate.score`` on the same ground-truth rows (1024 farthest-point
samples, in units of sqrt(area); flips counted). Prints a Markdown table: both
errors, the fraction of source vertices whose image differs, whether the chosen
landmarks are the same, and the orientation scores; then how many pairs are within
0.02 of each other (the subdivision benchmark's bar). Spectra of the meshes as given
are cached in $HKMATCH_CACHE when it is set (a renumbered mesh has its own key).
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
from _machine import add_pair_options, agreement_line, cpu_model, selected_pairs, timed_match  # noqa: E402


def renumbered(shape: Shape, seed: int) -> tuple[Shape, np.ndarray]:
    """``shape`` with vertex ``i`` renumbered ``perm[i]`` (a seeded permutation), and ``perm``."""
    perm = np.random.default_rng(seed).permutation(shape.n_vertices)
    V = np.empty_like(shape.V)
    V[perm] = shape.V
    return Shape(V, perm[shape.F]), perm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_pair_options(ap, every=8)
    ap.add_argument("--seed", type=int, default=1, help="seed of the permutations (default 1)")
    a = ap.parse_args()
    b, pairs = selected_pairs(ap, a)

    print(f"# {a.dataset}: meshes as given vs every vertex renumbered (seed {a.seed})")
    print(f"\n{os.cpu_count()} cores, {cpu_model()}, hkmatch {hkmatch.__version__}")
    print(f"command: python benchmarks/bench_renumber.py {' '.join(sys.argv[1:])}\n")
    cols = ["pair", "error", "flip", "error (renumbered)", "flip", "diff", "images moved"]
    print("| " + " | ".join(cols + ["landmarks", "orientation"]) + " |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for r, (si, ti) in enumerate(pairs):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            S = Shape.load(b.mesh_path(si))
            T = Shape.load(b.mesh_path(ti))
        S2, ps = renumbered(S, seed=1000 * a.seed + 2 * r)
        T2, pt = renumbered(T, seed=1000 * a.seed + 2 * r + 1)
        gt = b.ground_truth(si, ti, n_source=S.n_vertices, n_target=T.n_vertices)
        m1, _ = timed_match(S, T)
        m2, _ = timed_match(S2, T2)
        inv_s, inv_t = np.argsort(ps), np.argsort(pt)  # new id -> original id
        img = m2.map[ps]  # the renumbered map, read at every original source vertex
        back = np.where(img >= 0, inv_t[np.maximum(img, 0)], -1)
        s1 = score(S, T, m1.map, gt).summary()
        s2 = score(S, T, back, gt).summary()
        e1, e2 = float(s1["mean"]), float(s2["mean"])
        f1, f2 = bool(s1.get("flipped")), bool(s2.get("flipped"))
        moved = float(np.mean(back != m1.map))
        lm2 = np.stack([inv_s[m2.landmarks[:, 0]], inv_t[m2.landmarks[:, 1]]], axis=1)
        same_lm = {tuple(x) for x in m1.landmarks.tolist()} == {tuple(x) for x in lm2.tolist()}
        rows.append((e1, e2, f1, f2))
        print(
            f"| {si} → {ti} | {e1:.3f} | {'yes' if f1 else ''} | {e2:.3f} | "
            f"{'yes' if f2 else ''} | {e2 - e1:+.3f} | {moved:.1%} | "
            f"{'same' if same_lm else 'other'} | {m1.orientation:+.2f} / {m2.orientation:+.2f} |",
            flush=True,
        )
    print(agreement_line(rows, "renumbered", 4))


if __name__ == "__main__":
    main()
