"""Matching defective copies of a mesh to a permuted copy of the clean mesh.

For every defect of tests/defect_meshes.py (coincident vertex copies along a
seam or at random, a floating tetrahedron, duplicate faces, 30 % flipped
faces, a non-manifold fin, a bowtie) the defective mesh is matched to a
randomly permuted copy of the clean one with default options; printed: the
fraction of used source vertices mapped exactly (a copy of vertex i counts as
i), the mean geodesic error of the original vertices, the orientation score,
the ShapeWarnings and the time.

    python benchmarks/bench_defects.py [MESH]   # default: tosca_r cat0 (5k vertices)
    python benchmarks/bench_defects.py figure   # the built-in articulated figure, 5k
"""

from __future__ import annotations

import platform
import sys
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import defect_meshes as dm  # noqa: E402
import hkmatch  # noqa: E402
import numpy as np  # noqa: E402
from _machine import DATA, cpu_model  # noqa: E402


def permuted_copy(V: np.ndarray, F: np.ndarray, seed: int = 5):
    rng = np.random.default_rng(seed)
    truth = rng.permutation(len(V)).astype(np.int64)
    V2 = np.empty_like(V)
    V2[truth] = V
    return V2, truth[F][rng.permutation(len(F))], truth


def main() -> None:
    which = sys.argv[1] if len(sys.argv) > 1 else str(DATA / "tosca_r" / "meshes" / "cat0.off")
    if which == "figure":
        V, F = hkmatch.datasets.articulated_pair(5000, seed=0).source
    else:
        s = hkmatch.Shape.load(which)
        V, F = s.V, s.F
    V2, F2, truth = permuted_copy(V, F)
    target = hkmatch.Shape(V2, F2, name="target")
    n = len(V)
    print(f"# bench_defects: {which} ({n} vertices) -> permuted copy; default options")
    print(f"# {cpu_model()}; python {platform.python_version()}; hkmatch {hkmatch.__version__}")
    print(f"# command: python benchmarks/bench_defects.py {' '.join(sys.argv[1:])}")
    print(f"{'defect':<14} {'vertices':>8} {'exact':>6} {'mean err':>9} {'orient':>6} {'s':>5}")
    for name, make in dm.VARIANTS.items():
        Vd, Fd = make(V, F)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            src = hkmatch.Shape(Vd, Fd, name=name)
            m = hkmatch.match(src, target)
        dt = time.perf_counter() - t0
        ref = np.flatnonzero(src.referenced)
        exact = float(np.mean(m.map[ref] == truth[ref % n]))
        orig = np.arange(n)[src.referenced[:n]]
        err = float(np.mean(hkmatch.geodesic_error(target, m.map[orig], truth[orig])))
        print(f"{name:<14} {len(Vd):>8} {exact:>6.3f} {err:>9.4f} {m.orientation:>6.2f} {dt:>5.1f}")
        for msg in sorted({str(w.message) for w in rec if w.category is hkmatch.ShapeWarning}):
            print(f"    warning: {msg.split(': ', 1)[1][:110]}")


if __name__ == "__main__":
    main()
