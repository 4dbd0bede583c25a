"""hkmatch beside pyFM (pyfmaps), the library a user would pick instead, on the same pairs.

pyFM runs in its own virtual environment (never a dependency of hkmatch):

    python -m venv /tmp/pyfm-venv && /tmp/pyfm-venv/bin/pip install pyfmaps
    python benchmarks/bench_pyfm.py faust_r --venv /tmp/pyfm-venv [--limit N] [--every K]

pyFM as its README and gallery run it: WKS descriptors on 200 eigenpairs, ``fit`` with
K = 30 and its orientation term (w_descr=1, w_lap=0.1, w_dcomm=1, w_orient=1), then
ZoomOut (nit=16, step=5).  hkmatch with its defaults.  Both maps are scored with
``hkmatch.evaluate.score`` exactly as ``hkmatch bench`` scores (1024 farthest-point
samples or the .vts rows; flips counted).  Prints a Markdown table: mean error, flips,
and on the pairs both get right (error < 0.1) the mean of each.  Seconds per pair
include pyFM's eigensolves; hkmatch's are with spectra cached in $HKMATCH_CACHE when set.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import hkmatch
import numpy as np
from hkmatch.evaluate import score
from hkmatch.groundtruth import load_benchmark
from hkmatch.shape import Shape

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import DATA, cpu_model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="folder name under $HKMATCH_DATA (e.g. faust_r)")
    ap.add_argument("--venv", required=True, help="virtual environment with pyfmaps installed")
    ap.add_argument("--limit", type=int, help="only the first N pairs")
    ap.add_argument("--every", type=int, default=1, help="every K-th pair")
    a = ap.parse_args()
    b = load_benchmark(DATA / a.dataset)
    pairs = b.pairs[: a.limit][:: a.every]
    shapes: dict[str, Shape] = {}
    with tempfile.TemporaryDirectory() as tmp:
        meshes = {}
        for n in sorted({x for p in pairs for x in p}):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                shapes[n] = Shape.load(b.mesh_path(n))
            meshes[n] = str(Path(tmp) / f"{n}.npz")
            np.savez(meshes[n], V=shapes[n].V, F=shapes[n].F)
        job = Path(tmp) / "job.json"
        job.write_text(json.dumps({"pairs": pairs, "meshes": meshes}))
        py = str(Path(a.venv) / "bin" / "python")
        env = {**os.environ, "OMP_NUM_THREADS": "2"}
        subprocess.run(
            [py, str(Path(__file__).with_name("_pyfm_worker.py")), str(job), tmp],
            check=True,
            env=env,
            stdout=sys.stderr,  # its progress lines; the table alone goes to stdout
        )
        pyfm_times = json.loads((Path(tmp) / "times.json").read_text())
        rows = []
        for src, tgt in pairs:
            S, T = shapes[src], shapes[tgt]
            gt = b.ground_truth(src, tgt, n_source=S.n_vertices, n_target=T.n_vertices)
            pm = np.load(Path(tmp) / f"{src}__{tgt}.npy")
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                m = hkmatch.match(S, T)
            th = time.perf_counter() - t0
            sp, sh = score(S, T, pm, gt).summary(), score(S, T, m.map, gt).summary()
            rows.append(
                (
                    src,
                    tgt,
                    sh["mean"],
                    bool(sh.get("flipped")),
                    th,
                    sp["mean"],
                    bool(sp.get("flipped")),
                    pyfm_times[f"{src}__{tgt}"],
                )
            )
            print(
                f"{src} {tgt} hkmatch {sh['mean']:.3f} pyFM {sp['mean']:.3f}",
                file=sys.stderr,
                flush=True,
            )
    r = np.array([(x[2], x[3], x[4], x[5], x[6], x[7]) for x in rows], dtype=float)
    both = (r[:, 0] < 0.1) & (r[:, 3] < 0.1)
    cmd = f"python benchmarks/bench_pyfm.py {a.dataset} --venv {a.venv}"
    cmd += f" --limit {a.limit}" if a.limit else ""
    cmd += f" --every {a.every}" if a.every > 1 else ""
    print(f"machine: {os.cpu_count()} cores, {cpu_model()}; hkmatch {hkmatch.__version__}")
    print(f"command: {cmd}\n")
    head = ["set", "pairs", "hkmatch mean", "hkmatch flips", "pyFM mean", "pyFM flips"]
    head += ["both right: pairs, hkmatch / pyFM", "median s hkmatch / pyFM"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    bm = "0"
    if both.any():
        bm = f"{int(both.sum())}, {r[both, 0].mean():.3f} / {r[both, 3].mean():.3f}"
    cells = [a.dataset, str(len(r)), f"{r[:, 0].mean():.3f}", str(int(r[:, 1].sum()))]
    cells += [f"{r[:, 3].mean():.3f}", str(int(r[:, 4].sum())), bm]
    cells += [f"{np.median(r[:, 2]):.1f} / {np.median(r[:, 5]):.1f}"]
    print("| " + " | ".join(cells) + " |\n")
    print("| source | target | hkmatch | pyFM |")
    print("|---|---|---|---|")
    for x in rows:
        fh = " (flip)" if x[3] else ""
        fp = " (flip)" if x[6] else ""
        print(f"| {x[0]} | {x[1]} | {x[2]:.3f}{fh} | {x[5]:.3f}{fp} |")


if __name__ == "__main__":
    main()
