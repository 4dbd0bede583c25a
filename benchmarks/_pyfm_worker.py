"""Runs pyFM (pyfmaps) on the pairs that bench_pyfm.py lists; executed by pyFM's own venv.

Never imported by hkmatch. Arguments: JOB.json (pairs and mesh .npz paths), OUT_DIR.
Writes OUT_DIR/<source>__<target>.npy (source vertex -> target vertex) and times.json.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
from pyFM.functional import FunctionalMapping
from pyFM.mesh import TriMesh

job = json.loads(Path(sys.argv[1]).read_text())
out = Path(sys.argv[2])
times = {}
for src, tgt in job["pairs"]:
    a, b = np.load(job["meshes"][src]), np.load(job["meshes"][tgt])
    t0 = time.perf_counter()
    # mesh1 = target, mesh2 = source: pyFM's p2p_21 then maps source -> target
    m1 = TriMesh(b["V"], b["F"], area_normalize=True)
    m2 = TriMesh(a["V"], a["F"], area_normalize=True)
    model = FunctionalMapping(m1, m2)
    model.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=200)
    model.fit(K=(30, 30), w_descr=1, w_lap=0.1, w_dcomm=1, w_orient=1, orient_reversing=False)
    model.zoomout_refine(nit=16, step=5)
    p2p = np.asarray(model.get_p2p(n_jobs=1), dtype=np.int64)
    times[f"{src}__{tgt}"] = time.perf_counter() - t0
    np.save(out / f"{src}__{tgt}.npy", p2p)
    print(f"pyfm {src} {tgt} {times[f'{src}__{tgt}']:.1f}s", flush=True)
(out / "times.json").write_text(json.dumps(times))
