"""Batch throughput, kill-and-resume and worker memory of ``hkmatch batch``.

    python benchmarks/bench_batch.py throughput OUT [--pairs 100] [--first N] [--engines w1,w2]
    python benchmarks/bench_batch.py kill OUT --what client|worker [--pairs 100 --first N]
                                     [--baseline B]
    python benchmarks/bench_batch.py memory OUT [--shapes 3]

``throughput``: a fixed set of ordered pairs (seeded) of the first 20 SCAPE meshes, each
engine into a fresh OUT (spectra computed in the run): pairs per minute, the share of
worker time spent on the per-shape stage, and how many spectra were computed (one per
shape: the cache files and the shape records say so).
``kill``: 20 SCAPE meshes, ``--template mesh000`` (19 pairs) on 2 workers; an
uninterrupted run, then a run whose client (or one Dask worker of ``--scheduler local``)
is killed with SIGKILL after half the pairs, and the same command again: every pair
exactly once, maps equal to the uninterrupted run's, the time overhead.
``memory``: TOSCA cats subdivided once (about 112k vertices; written under OUT, never
into the repository), ``--template`` on 2 workers: peak RSS of each worker.

The meshes are read from ``$HKMATCH_DATA`` (default ``../shared/data``).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import DATA, cpu_model  # noqa: E402

ENGINES = {
    "w1": ["--workers", "1"],
    "w2": ["--workers", "2"],
    "local2": ["--scheduler", "local", "--workers", "2"],
}


def scape(n: int = 20) -> list[Path]:
    return sorted((DATA / "scape" / "meshes").glob("*.off"))[:n]


def header() -> None:
    import hkmatch

    print(f"machine : {os.cpu_count()} cores, {cpu_model()} (shared with other jobs)")
    print(f"versions: hkmatch {hkmatch.__version__}, python {sys.version.split()[0]}")
    print(f"command : python {' '.join(sys.argv)}")


def batch(args: list[str], out: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run(["hkmatch", "batch", *args, "-o", str(out), "--quiet"], check=False)
    return time.perf_counter() - t0


def records(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


def report(out: Path, wall: float) -> dict:
    s = json.loads((out / "summary.json").read_text())
    rows = [r for r in records(out) if r.get("status") == "ok"]
    pair_secs = sum(r["seconds"] for r in rows)
    share = s["shape_seconds"] / (s["shape_seconds"] + pair_secs)
    n_files = len(list((out / "cache").glob("spectrum-*.npz")))
    return {
        "pairs": len(rows),
        "wall_s": wall,
        "pairs_per_min": 60 * len(rows) / wall,
        "shape_share": share,
        "shape_s": s["shape_seconds"],
        "spectra_computed": s["spectra_computed"],
        "cache_files": n_files,
        "median_pair_s": s["median_seconds"],
        "engine": s["engine"],
    }


def pairs_file(out: Path, n: int, first: int | None) -> Path:
    """The fixed ``n`` ordered pairs (seeded) of the 20 meshes, sorted; the first ``first``."""
    names = [m.stem for m in scape()]
    allp = [(s, t) for s in names for t in names if s != t]
    random.Random(0).shuffle(allp)
    pairs = sorted(allp[:n])[:first]
    out.mkdir(parents=True, exist_ok=True)
    tsv = out / f"pairs{n}{f'-first{first}' if first else ''}.tsv"
    tsv.write_text("".join(f"{s}\t{t}\n" for s, t in pairs))
    return tsv


def throughput(a: argparse.Namespace) -> None:
    meshes = scape()
    tsv = pairs_file(a.out, a.pairs, a.first)
    header()
    for eng in a.engines.split(","):
        out = a.out / eng
        wall = batch(["--pairs", str(tsv), *map(str, meshes), *ENGINES[eng]], out)
        r = report(out, wall)
        print(json.dumps({"engine": eng, **r}))
        sys.stdout.flush()


def _count_ok(out: Path) -> int:
    try:
        return sum(1 for x in (out / "results.jsonl").read_bytes().splitlines() if b'"ok"' in x)
    except OSError:
        return 0


def kill(a: argparse.Namespace) -> None:
    meshes = [str(m) for m in scape()]
    engine = ENGINES["w2"] if a.what == "client" else ENGINES["local2"]
    if a.pairs:  # the throughput run's pairs, its OUT as the uninterrupted baseline
        args = ["--pairs", str(pairs_file(a.out, a.pairs, a.first)), *meshes, *engine]
    else:
        args = [*meshes, "--template", "mesh000", *engine]
    header()
    base = a.baseline or a.out / f"base-{a.what}"
    t_base = batch(args, base) if not (base / "summary.json").exists() else None
    if t_base is None:
        t_base = json.loads((base / "summary.json").read_text())["seconds"]
    n = len(records(base))
    out = a.out / f"killed-{a.what}"
    cmd = ["hkmatch", "batch", *args, "-o", str(out), "--quiet"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, start_new_session=True)
    import psutil

    killed = None
    while proc.poll() is None:
        if _count_ok(out) >= n // 2:
            if a.what == "client":
                os.kill(proc.pid, signal.SIGKILL)
                killed = proc.pid
            else:
                kids = [
                    c
                    for c in psutil.Process(proc.pid).children()
                    if "spawn_main" in " ".join(c.cmdline())
                    and "resource_tracker" not in " ".join(c.cmdline())
                ]
                if kids:
                    kids[0].send_signal(signal.SIGKILL)
                    killed = kids[0].pid
            break
        time.sleep(0.2)
    proc.wait()
    t_first = time.perf_counter() - t0
    at = _count_ok(out)
    t_resume = batch(args, out)
    rows = records(out)
    ok = [(r["source"], r["target"]) for r in rows if r.get("status") == "ok"]
    same = all(
        np.array_equal(
            np.load(out / "maps" / f"{s}__{t}.npy"), np.load(base / "maps" / f"{s}__{t}.npy")
        )
        for s, t in ok
    )
    print(
        json.dumps(
            {
                "killed": a.what,
                "pid": killed,
                "ok_lines_at_kill": at,
                "pairs": n,
                "ok_lines": len(ok),
                "distinct": len(set(ok)),
                "lines": len(rows),
                "maps_equal_uninterrupted": same,
                "uninterrupted_s": t_base,
                "killed_run_s": t_first,
                "resume_s": t_resume,
            }
        )
    )


def memory(a: argparse.Namespace) -> None:
    import trimesh

    header()
    src = sorted((DATA / "tosca" / "meshes").glob("cat*.off"))[: a.shapes]
    mdir = a.out / "meshes"
    mdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for p in src:
        q = mdir / f"{p.stem}_sub.off"
        if not q.exists():
            m = trimesh.load(str(p), process=False)
            V, F = trimesh.remesh.subdivide(m.vertices, m.faces)
            trimesh.Trimesh(V, F, process=False).export(str(q))
        paths.append(str(q))
    out = a.out / "run"
    wall = batch([*paths, "--template", Path(paths[0]).stem, "--workers", "2"], out)
    s = json.loads((out / "summary.json").read_text())
    rss: dict[int, float] = {}
    for r in records(out):
        w = r.get("worker") or {}
        rss[w.get("pid")] = max(rss.get(w.get("pid"), 0.0), w.get("peak_rss_mb") or 0.0)
    for sh in s["shapes"]:
        w = sh.get("worker") or {}
        rss[w.get("pid")] = max(rss.get(w.get("pid"), 0.0), w.get("peak_rss_mb") or 0.0)
    print(
        json.dumps(
            {
                "n_vertices": [sh.get("n_vertices") for sh in s["shapes"]],
                "pairs": s["done"],
                "failed": s["failed"],
                "wall_s": wall,
                "median_pair_s": s["median_seconds"],
                "shape_s": s["shape_seconds"],
                "peak_rss_mb_per_worker": rss,
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("throughput")
    p.add_argument("out", type=Path)
    p.add_argument("--pairs", type=int, default=100)
    p.add_argument("--first", type=int, help="only the first N of those pairs")
    p.add_argument("--engines", default="w1,w2,local2")
    p.set_defaults(func=throughput)
    p = sub.add_parser("kill")
    p.add_argument("out", type=Path)
    p.add_argument("--what", choices=["client", "worker"], required=True)
    p.add_argument("--pairs", type=int, help="the throughput pairs instead of --template mesh000")
    p.add_argument("--first", type=int, help="only the first N of those pairs")
    p.add_argument("--baseline", type=Path, help="an uninterrupted OUT of the same command")
    p.set_defaults(func=kill)
    p = sub.add_parser("memory")
    p.add_argument("out", type=Path)
    p.add_argument("--shapes", type=int, default=3)
    p.set_defaults(func=memory)
    a = ap.parse_args()
    a.func(a)


if __name__ == "__main__":
    main()
