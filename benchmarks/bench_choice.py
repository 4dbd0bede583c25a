"""Where the error is: the choice against the best candidate of its own pool.

    python benchmarks/bench_choice.py scape [--every K] [--limit N] [--subdivide]
    python benchmarks/bench_choice.py tosca_r --pair horse15:horse7 [--pair ...]

Every pair of the dataset (every K-th) is matched by ``hkmatch.match`` with its
defaults but the two-way check (``two_way=False``: this is the forward run's pool, and
step 9 may replace its map by the run back's).  Then every candidate of the pool the
choice judged (step 6: the landmark sets and the landmark-free candidate) whose coarse
map preserves the orientation
(score > 0) is refined as the chosen one was (step 8 from its own coarse map, with its
trusted cells and orientation term: ``hkmatch.matching.refined_candidate``) and scored
against the ground truth like the chosen map (``hkmatch.evaluate.score``, flips
counted).  The alternatives skip step 8's last checks (a second refinement when the
first lost the coarse map's orientation, and the rescue), which only the chosen map
gets.

Per pair: the chosen map's error, the best candidate's (the pool's oracle) and the
candidates refined.  The summary splits what is left of the mean error:

- **choice**: pairs where the choice lost more than 0.01 to the best of its pool;
- **generation**: pairs whose best candidate is itself above 0.1 (no right map in the
  pool, whatever the choice);
- the rest is the accuracy of right maps (the refinement).

``--subdivide`` matches both meshes subdivided once (4x the vertices, new vertices
numbered at random, as ``bench_subdivision.py --shuffle``): the proxy for the held-out
25k-52k-vertex humans.  Spectra are cached in $HKMATCH_CACHE when it is set.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import hkmatch
import numpy as np
from hkmatch import matching
from hkmatch.evaluate import score
from hkmatch.shape import Shape

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import add_pair_options, cpu_model, selected_pairs, shape_loader  # noqa: E402
from bench_subdivision import subdivided  # noqa: E402

#: the choice lost a pair when its map is this much worse than the pool's best
LOST = 0.01
#: a pool whose best refined candidate is above this error holds no right map
NO_RIGHT_MAP = 0.1


def recorded_match(src: Shape, tgt: Shape) -> tuple[hkmatch.Match, Any, Any, Any]:
    """``hkmatch.match(src, tgt, two_way=False)``: the problem, the choice it made and
    the candidate whose map it returned (the choice's, or the one step 8 rescued)."""
    seen: dict[str, Any] = {}
    real_choose, real_rescue = matching.choose, matching.rescue

    def choosing(pb: Any, *args: Any, **kwargs: Any) -> Any:
        ch = real_choose(pb, *args, **kwargs)
        seen.update(pb=pb, choice=ch, winner=ch.best)
        return ch

    def rescuing(*args: Any, **kwargs: Any) -> Any:
        got = real_rescue(*args, **kwargs)
        if got is not None:
            seen["winner"] = got[0]
        return got

    matching.choose, matching.rescue = choosing, rescuing
    try:
        m = hkmatch.match(src, tgt, two_way=False)
    finally:
        matching.choose, matching.rescue = real_choose, real_rescue
    if "choice" not in seen:
        raise RuntimeError("the match made no choice (landmarks given, or no pool)")
    return m, seen["pb"], seen["choice"], seen["winner"]


def pool_errors(src: Shape, tgt: Shape, truth: Any) -> tuple[hkmatch.Match, list[dict]]:
    """``hkmatch.match(src, tgt, two_way=False)`` and a row per oriented pool candidate.

    The chosen candidate always has a row (when every candidate reverses the
    orientation the choice still takes one).

    Each row: the candidate's ``index`` (-1: the landmark-free one), whether it was
    ``chosen``, its coarse ``orientation`` and ``curvature_error``, and the ``error`` and
    ``flipped`` of its fully refined map against ``truth`` (the chosen one's is the
    match's own map).
    """
    m, pb, ch, winner = recorded_match(src, tgt)
    opt = matching.MatchOptions()
    rows = []
    for c in ch.evaluated:
        if c is not winner and not ch.sign * c.orientation > 0:
            continue
        fm = m.map if c is winner else matching.refined_candidate(pb, c, opt)
        sc = score(src, tgt, fm, truth).summary()
        rows.append(
            {
                "index": c.index,
                "chosen": c is winner,
                "orientation": c.orientation,
                "curvature_error": c.curvature_error,
                "error": float(sc["mean"]),
                "flipped": bool(sc.get("flipped")),
            }
        )
    return m, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_pair_options(ap, every=1)
    ap.add_argument("--subdivide", action="store_true", help="both meshes subdivided once")
    a = ap.parse_args()
    b, pairs = selected_pairs(ap, a)
    load = shape_loader(b)
    shapes: dict[str, tuple[Shape, int]] = {}

    def get(name: str) -> tuple[Shape, int]:
        """The shape matched, and the vertex count of the mesh as given."""
        if name not in shapes:
            sh = load(name)
            n = sh.n_vertices
            shapes[name] = (subdivided(sh, True, seed=len(shapes)) if a.subdivide else sh, n)
        return shapes[name]

    what = " (both meshes subdivided once, new vertices shuffled)" if a.subdivide else ""
    print(f"# {a.dataset}: the choice against the best candidate of its pool{what}")
    print(f"\n{os.cpu_count()} cores, {cpu_model()}, hkmatch {hkmatch.__version__}")
    print(f"command: python benchmarks/bench_choice.py {' '.join(sys.argv[1:])}\n")
    print("| pair | n | chosen | error | best candidate | error | refined | s |")
    print("|---|---|---|---|---|---|---|---|")
    chosen, best = [], []
    lost, no_right = [], []
    for si, ti in pairs:
        (S, ns), (T, nt) = get(si), get(ti)
        # the truth's rows are original vertices: valid ids at both resolutions
        gt = b.ground_truth(si, ti, n_source=ns, n_target=nt)
        t0 = time.perf_counter()
        _, rows = pool_errors(S, T, gt)
        dt = time.perf_counter() - t0
        me = next(r for r in rows if r["chosen"])
        top = min(rows, key=lambda r: (r["error"], not r["chosen"]))
        chosen.append(me["error"])
        best.append(top["error"])
        if me["error"] - top["error"] > LOST:
            lost.append(f"{si} → {ti}")
        if top["error"] > NO_RIGHT_MAP:
            no_right.append(f"{si} → {ti}")

        def name(r: dict) -> str:
            return "descriptors" if r["index"] < 0 else f"set {r['index']}"

        print(
            f"| {si} → {ti} | {S.n_vertices} | {name(me)} | {me['error']:.3f}"
            f"{' (flipped)' if me['flipped'] else ''} | {name(top)} | {top['error']:.3f} | "
            f"{len(rows)} | {dt:.1f} |",
            flush=True,
        )
    if not chosen:
        print("\nno pairs")
        return
    print(
        f"\n{len(chosen)} pairs: chosen {np.mean(chosen):.4f}, best of the pool "
        f"{np.mean(best):.4f} (what a perfect choice would gain: "
        f"{np.mean(chosen) - np.mean(best):.4f})"
    )
    print(f"choice lost more than {LOST} on {len(lost)}: {', '.join(lost) or '-'}")
    print(
        f"no candidate below {NO_RIGHT_MAP} (generation) on {len(no_right)}: "
        f"{', '.join(no_right) or '-'}"
    )


if __name__ == "__main__":
    main()
