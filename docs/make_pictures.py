"""Draw the README's picture of a real benchmark pair (SCAPE, Princeton protocol).

Matches one pair with the library defaults, scores it like ``hkmatch bench`` (1024
farthest-point samples) and draws the correspondence and the error on the target into
``docs/<set>_<source>__<target>.png``.  Only the picture is committed: the meshes are
research data that must not be redistributed.

    python docs/make_pictures.py [--data ../shared/data] [--set scape] [--pair mesh000 mesh037]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import hkmatch
from hkmatch import plot
from hkmatch.evaluate import score
from hkmatch.groundtruth import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    """Match, score and draw one pair."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=os.environ.get("HKMATCH_DATA", ROOT.parent / "shared/data"))
    ap.add_argument("--set", default="scape")
    ap.add_argument("--pair", nargs=2, default=None, metavar=("SOURCE", "TARGET"))
    ap.add_argument("-o", "--out", default=None, help="PNG (default docs/<set>_<s>__<t>.png)")
    args = ap.parse_args()

    bench = load_benchmark(Path(args.data) / args.set)
    s, t = args.pair or bench.pairs[0]
    S = hkmatch.Shape.load(bench.mesh_path(s))
    T = hkmatch.Shape.load(bench.mesh_path(t))
    t0 = time.perf_counter()
    m = hkmatch.match(S, T)
    t1 = time.perf_counter()
    gt = bench.ground_truth(s, t, n_source=S.n_vertices, n_target=T.n_vertices)
    sc = score(S, T, m.map, gt)
    out = Path(args.out or ROOT / "docs" / f"{args.set}_{s}__{t}.png")
    flip = ", flipped" if sc.flipped else ""
    t2 = time.perf_counter()
    plot.correspondence(
        S,
        T,
        m.map,
        out,
        errors=sc,
        title=f"{args.set}: {s} -> {t}, {S.n_vertices} vertices, mean error {sc.mean:.3f}{flip}",
    )
    print(
        f"{out}: match {t1 - t0:.1f} s, picture {time.perf_counter() - t2:.1f} s; "
        f"mean error {sc.mean:.3f}, orientation {m.orientation:+.2f}, "
        f"runner-up ratio {m.runner_up_ratio:.3f}"
    )


if __name__ == "__main__":
    main()
