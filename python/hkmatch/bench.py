"""``hkmatch bench``: run a dataset folder through the matcher and score it like the field.

Output (in ``OUT_DIR``)
-----------------------
``results.jsonl``
    One JSON object per pair, appended and fsynced one whole line at a time; a re-run
    skips the pairs already there and first drops a trailing partial line left by an
    interrupted run.
``summary.md``
    Per dataset: our mean error, median pair error, fraction of points under 0.25, flip
    rate and median seconds per pair; with a reference TSV, the published methods' mean
    error and fraction under 0.25 over the same pairs beside ours; then every pair.
``curve.png``
    Cumulative error curves (fraction of points with error <= x, x in 0..0.25).  The
    reference file holds per-pair summaries only, so the published methods appear as
    markers at x = 0.25 (their mean fraction below 0.25), not as curves.
``maps/<source>__<target>.npz``
    Per pair: ``map`` (the vertex map), ``points`` (true target vertices of the
    evaluated points) and ``errors`` (their geodesic errors).
``pairs/<source>__<target>.png``
    Pictures of the worst few pairs (highest mean error): the correspondence from two
    sides and the error on the target (see :func:`hkmatch.plot.correspondence`).
``options.json``
    The match options and sample count the results were made with; a re-run with other
    options is refused rather than mixed with them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import sys
import threading
import time
import warnings
from collections import Counter
from pathlib import Path
from typing import IO, Any, Callable

import numpy as np

from .evaluate import score
from .groundtruth import REFERENCE_SETS, Benchmark, load_benchmark
from .shape import InputError, Shape, ShapeWarning

__all__ = ["CURVE_THRESHOLDS", "add_parser", "load_reference", "run_benchmark", "run_cli"]

#: pictures drawn by default: the pairs with the highest mean error
N_PICTURES = 3

#: thresholds at which each pair's cumulative curve is stored in results.jsonl
CURVE_THRESHOLDS = np.round(np.linspace(0.0, 0.25, 51), 6)
#: reference methods drawn and tabulated, in this order (others follow)
REFERENCE_ORDER = ("BIM", "HKM-1", "HKM-2", "MobiusVoting", "BestConformal", "GMDS")


# -- results file -----------------------------------------------------------------------
def _read_results(path: Path) -> list[dict[str, Any]]:
    """Read results.jsonl, rewriting it without a trailing partial line if there is one."""
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    rows: list[dict[str, Any]] = []
    good = 0  # bytes of complete, valid lines
    for i, line in enumerate(lines):
        last = i == len(lines) - 1
        if not line.strip():
            if not last:
                good += len(line) + 1
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError("not an object")
        except ValueError:
            if last or all(not x.strip() for x in lines[i + 1 :]):
                break  # a line cut short by an interrupted run
            raise InputError(
                f"{path}:{i + 1}: not a JSON object; remove the line or the file"
            ) from None
        if last:  # valid JSON but no newline: complete it
            rows.append(row)
            good += len(line)
            break
        rows.append(row)
        good += len(line) + 1
    if good != len(data) or (data and not data.endswith(b"\n")):
        keep = data[:good]
        if keep and not keep.endswith(b"\n"):
            keep += b"\n"
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            fh.write(keep)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    return rows


class _Writer:
    """Append one whole JSON line per call, flushed and fsynced."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def write(self, row: dict[str, Any]) -> None:
        line = (json.dumps(row, allow_nan=False, separators=(",", ":")) + "\n").encode()
        n = os.write(self.fd, line)  # a single write call
        while n < len(line):  # pragma: no cover - only on a full disk / signal
            n += os.write(self.fd, line[n:])
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


def _num(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist()) if x.size <= 64 else f"<array {x.shape}>"
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _num(x)
    if x is None or isinstance(x, str):
        return x
    return str(x)


# -- progress ---------------------------------------------------------------------------
class _PairProgress:
    """Pairs done / total, running mean error and ETA on stderr."""

    def __init__(self, total: int, done: int, *, enabled: bool, stream: IO[str] | None = None):
        self.total, self.done, self.start_done = total, done, done
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.errors: list[float] = []

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        if row.get("mean") is not None:
            self.errors.append(float(row["mean"]))
        if not self.enabled:
            return
        width = 24
        filled = int(width * self.done / max(self.total, 1))
        bar = "#" * filled + "-" * (width - filled)
        new = self.done - self.start_done
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / new * (self.total - self.done) if new else float("nan")
        mean = f"{np.mean(self.errors):.3f}" if self.errors else "-"
        line = (
            f"[{bar}] {self.done}/{self.total} pairs  mean error {mean}  "
            f"ETA {_fmt_seconds(eta)}  ({row.get('source')} -> {row.get('target')})"
        )
        if self.tty:
            self.stream.write("\r" + line.ljust(100))
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self.done != self.total:
            self.stream.write("\n")
            self.stream.flush()


def _fmt_seconds(s: float) -> str:
    if not math.isfinite(s):
        return "--"
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


# -- one pair ---------------------------------------------------------------------------
class _Shapes:
    """One Shape per mesh name (its spectrum computed once), freed after its last pair."""

    def __init__(self, bench: Benchmark, pairs: list[tuple[str, str]]) -> None:
        self.bench = bench
        self.uses = Counter(n for p in pairs for n in p)
        self.shapes: dict[str, Shape] = {}
        self.locks: dict[str, threading.Lock] = {}
        self.lock = threading.Lock()

    def get(self, name: str) -> Shape:
        with self.lock:
            lk = self.locks.setdefault(name, threading.Lock())
        with lk:
            if name not in self.shapes:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", ShapeWarning)
                    self.shapes[name] = Shape.load(self.bench.mesh_path(name))
            return self.shapes[name]

    def release(self, *names: str) -> None:
        with self.lock:
            for n in names:
                self.uses[n] -= 1
                if self.uses[n] <= 0:
                    self.shapes.pop(n, None)


def _default_matcher() -> Callable[..., Any]:
    import hkmatch

    m = getattr(hkmatch, "match", None)
    if m is None:
        from .matching import match

        return match
    return m  # type: ignore[no-any-return]


def _run_pair(
    bench: Benchmark,
    shapes: _Shapes,
    source: str,
    target: str,
    matcher: Callable[..., Any],
    options: dict[str, Any],
    n_samples: int,
    maps_dir: Path | None = None,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    S, T = shapes.get(source), shapes.get(target)
    t_load = time.perf_counter() - t0
    gt = bench.ground_truth(source, target, n_source=S.n_vertices, n_target=T.n_vertices)
    t1 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShapeWarning)
        m = matcher(S, T, **options)
    t2 = time.perf_counter()
    sc = score(S, T, m.map, gt, n_samples=n_samples, threads=options.get("threads"))
    if maps_dir is not None:
        _save_pair(maps_dir / f"{_pair_stem(source, target)}.npz", m.map, sc.truth, sc.errors)
    t3 = time.perf_counter()
    timings = {str(k): float(v) for k, v in dict(getattr(m, "timings", {}) or {}).items()}
    timings.update({"load": t_load, "match": t2 - t1, "evaluate": t3 - t2})
    lm = np.asarray(getattr(m, "landmarks", np.zeros((0, 2))), dtype=np.int64).reshape(-1, 2)
    row: dict[str, Any] = {
        "dataset": bench.name,
        "source": source,
        "target": target,
        **sc.summary(),
        "landmarks": lm.tolist(),
        "energy": _num(getattr(m, "energy", None)),
        "runner_up_ratio": _num(getattr(m, "runner_up_ratio", None)),
        "orientation": _num(getattr(m, "orientation", None)),
        "timings": timings,
        "seconds": t3 - t0,
        "curve": [round(float(v), 6) for v in sc.curve(CURVE_THRESHOLDS)],
        "params": _jsonable(dict(getattr(m, "params", {}) or {})),
    }
    return row


def _pair_stem(source: str, target: str) -> str:
    return f"{source}__{target}".replace(os.sep, "_")


def _save_pair(path: Path, mapping: Any, points: Any, errors: Any) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        map=np.asarray(mapping, dtype=np.int64),
        points=np.asarray(points, dtype=np.int64),
        errors=np.asarray(errors, dtype=np.float64),
    )
    os.replace(tmp, path)


# -- options of a results folder --------------------------------------------------------
def _options_record(options: dict[str, Any], n_samples: int) -> dict[str, Any]:
    return {"match_options": _jsonable(options), "n_samples": int(n_samples)}


def _fmt_options(rec: dict[str, Any]) -> str:
    items = [f"{k}={json.dumps(v)}" for k, v in sorted(rec["match_options"].items())]
    items.append(f"samples={rec['n_samples']}")
    return ", ".join(items) if items else "defaults"


def _check_options(out: Path, rows: list[dict[str, Any]], rec: dict[str, Any]) -> None:
    """Refuse to add results made with other options to a folder's earlier ones."""
    path = out / "options.json"
    if not rows:
        return
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            raise InputError(
                f"{path}: is not valid JSON; remove it or use another OUT_DIR"
            ) from None
        if not isinstance(old, dict) or "match_options" not in old:
            raise InputError(f"{path}: not an hkmatch options record; use another OUT_DIR")
        old.setdefault("n_samples", 1024)
        same = json.dumps(old, sort_keys=True) == json.dumps(rec, sort_keys=True)
    else:  # results from before options.json: compare what the rows recorded
        for r in rows:
            params = r.get("params") or {}
            diff = [k for k, v in rec["match_options"].items() if k in params and params[k] != v]
            if diff or (r.get("n_points") or 0) > rec["n_samples"]:
                was = ", ".join(f"{k}={json.dumps(params[k])}" for k in diff)
                was = was or f"{r.get('n_points')} evaluation points per pair"
                raise InputError(
                    f"{out}: holds results made with other options ({was}; now "
                    f"{_fmt_options(rec)}): use another OUT_DIR or delete "
                    f"{out / 'results.jsonl'}"
                )
        return
    if not same:
        raise InputError(
            f"{out}: holds results made with other options ({_fmt_options(old)}; now "
            f"{_fmt_options(rec)}): use another OUT_DIR or delete {out / 'results.jsonl'}"
        )


def _write_options(out: Path, rec: dict[str, Any]) -> None:
    tmp = out / "options.json.tmp"
    tmp.write_text(json.dumps(rec, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, out / "options.json")


# -- the runner -------------------------------------------------------------------------
def run_benchmark(
    dataset_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    limit: int | None = None,
    reference: str | os.PathLike[str] | None = None,
    jobs: int = 1,
    match_options: dict[str, Any] | None = None,
    progress: bool = True,
    n_samples: int = 1024,
    matcher: Callable[..., Any] | None = None,
    pictures: int = N_PICTURES,
) -> list[dict[str, Any]]:
    """Match and score every pair of a dataset folder, resumably.

    Parameters
    ----------
    dataset_dir : path
        A folder with ``pairs.tsv`` (see :mod:`hkmatch.groundtruth`).
    out_dir : path
        Receives ``results.jsonl``, ``summary.md``, ``curve.png``, ``options.json``,
        ``maps/`` and ``pairs/`` (pictures of the worst pairs); pairs already in
        ``results.jsonl`` are not run again (with the same options only).
    limit : int, optional
        Only the first ``limit`` pairs of ``pairs.tsv``.
    reference : path, optional
        A TSV of published per-pair results (``set, source, target, method,
        mean_error, frac_below_0.25``) to put beside ours.
    jobs : int
        Pairs matched concurrently (threads sharing one Shape per mesh; the Rust core
        is already parallel, so 1 is usually best).
    match_options : dict, optional
        Keyword options of :func:`hkmatch.match` (library defaults otherwise).
    progress : bool
        Progress bar on stderr.
    n_samples : int
        Farthest-point samples per pair for shared numbering and large ``.vts`` truth.
    matcher : callable, optional
        Replaces :func:`hkmatch.match` (same signature and result fields).
    pictures : int
        Draw ``pairs/<source>__<target>.png`` for this many pairs with the highest mean
        error (0: none).

    Returns
    -------
    list of dict
        The result rows of the selected pairs (earlier runs' included), in pair order.

    Raises
    ------
    InputError
        Bad dataset folder, missing mesh, bad ground truth (naming the file), or
        ``OUT_DIR`` holds results made with other match options or sample count.  Pairs
        finished before the failure stay in ``results.jsonl``.
    """
    bench = load_benchmark(dataset_dir)
    if limit is not None:
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise InputError(f"`limit` must be a positive integer, got {limit!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise InputError(f"`jobs` must be a positive integer, got {jobs!r}")
    if isinstance(pictures, bool) or not isinstance(pictures, int) or pictures < 0:
        raise InputError(f"`pictures` must be a non-negative integer, got {pictures!r}")
    pairs = bench.pairs[:limit] if limit else list(bench.pairs)
    for name in {n for p in pairs for n in p}:  # fail before any work on a missing mesh
        bench.mesh_path(name)
    ref_rows = load_reference(reference) if reference is not None else None
    options = dict(match_options or {})
    matcher = matcher or _default_matcher()

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.jsonl"
    rows = _read_results(results_path)
    rec = _options_record(options, n_samples)
    _check_options(out, rows, rec)
    _write_options(out, rec)
    maps_dir = out / "maps"
    maps_dir.mkdir(exist_ok=True)
    done = {(r.get("dataset"), r.get("source"), r.get("target")) for r in rows}
    todo = [p for p in pairs if (bench.name, p[0], p[1]) not in done]

    prog = _PairProgress(len(pairs), len(pairs) - len(todo), enabled=progress)
    shapes = _Shapes(bench, todo)
    writer = _Writer(results_path)
    try:
        if jobs == 1 or len(todo) <= 1:
            for s, t in todo:
                row = _run_pair(bench, shapes, s, t, matcher, options, n_samples, maps_dir)
                shapes.release(s, t)
                writer.write(row)
                rows.append(row)
                prog.update(row)
        else:
            _run_threads(
                bench, shapes, todo, matcher, options, n_samples, jobs, writer, rows, prog, maps_dir
            )
    finally:
        writer.close()
        prog.close()
        _write_reports(out, rows, ref_rows)
    by_key = {(r.get("dataset"), r.get("source"), r.get("target")): r for r in rows}
    selected = [by_key[(bench.name, s, t)] for s, t in pairs if (bench.name, s, t) in by_key]
    _write_pictures(out, bench, selected, pictures)
    return selected


def _write_pictures(out: Path, bench: Benchmark, rows: list[dict[str, Any]], n: int) -> None:
    """Draw the ``n`` pairs with the highest mean error into ``out/pairs``."""
    have = [
        r
        for r in rows
        if r.get("mean") is not None
        and (out / "maps" / f"{_pair_stem(r['source'], r['target'])}.npz").is_file()
    ]
    worst = sorted(have, key=lambda r: -float(r["mean"]))[:n]
    pdir = out / "pairs"
    keep = {f"{_pair_stem(r['source'], r['target'])}.png" for r in worst}
    names = {f"{_pair_stem(r['source'], r['target'])}.png" for r in rows}
    if pdir.is_dir():  # pictures of this dataset's pairs that are no longer among the worst
        for f in pdir.glob("*.png"):
            if f.name in names and f.name not in keep:
                f.unlink()
    if not worst:
        return
    try:
        from . import plot

        plot._matplotlib()
    except ImportError as exc:
        sys.stderr.write(f"hkmatch: warning: pair pictures not drawn: {exc}\n")
        return
    pdir.mkdir(exist_ok=True)
    for r in worst:
        stem = _pair_stem(r["source"], r["target"])
        with np.load(out / "maps" / f"{stem}.npz") as z:
            mapping, points, errors = z["map"], z["points"], z["errors"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShapeWarning)
            S = Shape.load(bench.mesh_path(r["source"]))
            T = Shape.load(bench.mesh_path(r["target"]))
        flip = ", flipped" if r.get("flipped") else ""
        plot.correspondence(
            S,
            T,
            mapping,
            pdir / f"{stem}.png",
            errors=(points, errors),
            title=f"{bench.name}: {r['source']} -> {r['target']}, mean error {r['mean']:.3f}{flip}",
        )


def _run_threads(
    bench: Benchmark,
    shapes: _Shapes,
    todo: list[tuple[str, str]],
    matcher: Callable[..., Any],
    options: dict[str, Any],
    n_samples: int,
    jobs: int,
    writer: _Writer,
    rows: list[dict[str, Any]],
    prog: _PairProgress,
    maps_dir: Path | None = None,
) -> None:
    """Worker threads take pairs in order; this thread writes every finished row."""
    work: queue.Queue[tuple[str, str]] = queue.Queue()
    for p in todo:
        work.put(p)
    results: queue.Queue[tuple[str, Any]] = queue.Queue()
    stop = threading.Event()

    def worker() -> None:
        while not stop.is_set():
            try:
                s, t = work.get_nowait()
            except queue.Empty:
                break
            try:
                row = _run_pair(bench, shapes, s, t, matcher, options, n_samples, maps_dir)
            except BaseException as exc:  # handed to the main thread
                stop.set()
                results.put(("error", exc))
                break
            shapes.release(s, t)
            results.put(("row", row))
        results.put(("exit", None))

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(min(jobs, len(todo)))]
    for th in threads:
        th.start()
    error: BaseException | None = None
    running = len(threads)
    while running:
        kind, payload = results.get()
        if kind == "exit":
            running -= 1
        elif kind == "error":
            error = error or payload
        else:
            writer.write(payload)
            rows.append(payload)
            prog.update(payload)
    for th in threads:
        th.join()
    if error is not None:
        raise error


# -- references -------------------------------------------------------------------------
def load_reference(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Read a reference TSV (header ``set source target method mean_error frac_below_0.25``)."""
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{p}: cannot be read ({exc.strerror or exc})") from None
    if not lines:
        raise InputError(f"{p}: is empty")
    head = lines[0].split("\t")
    need = ["set", "source", "target", "method", "mean_error", "frac_below_0.25"]
    missing = [c for c in need if c not in head]
    if missing:
        raise InputError(f"{p}: missing column(s) {', '.join(missing)} in the header line")
    idx = {c: head.index(c) for c in need}
    out = []
    for lineno, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        parts = line.split("\t")
        if len(parts) < len(head):
            raise InputError(f"{p}:{lineno}: expected {len(head)} tab-separated fields")
        row: dict[str, Any] = {c: parts[idx[c]] for c in ("set", "source", "target", "method")}
        row["mean_error"] = _num(parts[idx["mean_error"]])
        row["frac_below_0.25"] = _num(parts[idx["frac_below_0.25"]])
        out.append(row)
    return out


def _reference_for(
    ref_rows: list[dict[str, Any]] | None, dataset: str, pairs: set[tuple[str, str]]
) -> dict[str, dict[str, Any]]:
    """Per reference method: mean error and frac < 0.25 over our pairs that it covers."""
    if not ref_rows:
        return {}
    set_name = REFERENCE_SETS.get(dataset.lower(), dataset)
    acc: dict[str, list[tuple[float | None, float | None]]] = {}
    for r in ref_rows:
        if r["set"] == set_name and (r["source"], r["target"]) in pairs:
            acc.setdefault(r["method"], []).append((r["mean_error"], r["frac_below_0.25"]))
    out = {}
    order = [m for m in REFERENCE_ORDER if m in acc] + sorted(set(acc) - set(REFERENCE_ORDER))
    for m in order:
        me = [a for a, _ in acc[m] if a is not None]
        fr = [b for _, b in acc[m] if b is not None]
        out[m] = {
            "n_pairs": len(acc[m]),
            "mean": float(np.mean(me)) if me else None,
            "frac_below_0.25": float(np.mean(fr)) if fr else None,
        }
    return out


# -- reports ----------------------------------------------------------------------------
def _fmt(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _dataset_stats(rs: list[dict[str, Any]]) -> dict[str, Any]:
    means = [r["mean"] for r in rs if r.get("mean") is not None]
    fr = [r["frac_below"].get("0.25") for r in rs if r.get("frac_below")]
    fl = [bool(r["flipped"]) for r in rs if r.get("sym_mean") is not None]
    secs = [r["seconds"] for r in rs if r.get("seconds") is not None]
    return {
        "n_pairs": len(rs),
        "mean": float(np.mean(means)) if means else None,
        "median": float(np.median(means)) if means else None,
        "q1": float(np.percentile(means, 25)) if means else None,
        "q3": float(np.percentile(means, 75)) if means else None,
        "worst": float(np.max(means)) if means else None,
        "frac_below_0.25": float(np.mean([x for x in fr if x is not None])) if fr else None,
        "flip_rate": float(np.mean(fl)) if fl else None,
        "n_flipped": int(sum(fl)),
        "median_seconds": float(np.median(secs)) if secs else None,
    }


def _by_dataset(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(str(r.get("dataset")), []).append(r)
    return out


def _write_reports(
    out: Path, rows: list[dict[str, Any]], ref_rows: list[dict[str, Any]] | None
) -> None:
    if not rows:
        return
    text = _summary_md(rows, ref_rows)
    tmp = out / "summary.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, out / "summary.md")
    try:
        _plot_curves(out / "curve.png", rows, ref_rows)
    except ImportError as exc:
        sys.stderr.write(f"hkmatch: warning: curve.png not drawn: {exc}\n")


def _summary_md(rows: list[dict[str, Any]], ref_rows: list[dict[str, Any]] | None) -> str:
    lines = ["# hkmatch benchmark", ""]
    lines.append(
        "Error = geodesic distance on the target (Dijkstra on mesh edges) between the "
        "predicted and the true vertex / sqrt(target area), per pair the mean over the "
        "evaluated points; direct error, flips are *not* forgiven. A pair is *flipped* when "
        "its error against the mirrored ground truth is below half its direct error on the "
        "same points (feature points for shared numbering)."
    )
    lines.append("")
    for ds, rs in _by_dataset(rows).items():
        st = _dataset_stats(rs)
        pairs = {(r["source"], r["target"]) for r in rs}
        refs = _reference_for(ref_rows, ds, pairs)
        lines += [f"## {ds} ({st['n_pairs']} pairs)", ""]
        lines.append(
            "| method | pairs | mean error | median pair error | frac < 0.25 | flip rate "
            "| median s / pair |"
        )
        lines.append("|---|---|---|---|---|---|---|")
        flip = "n/a" if st["flip_rate"] is None else f"{st['flip_rate']:.2f} ({st['n_flipped']})"
        lines.append(
            f"| **hkmatch** | {st['n_pairs']} | **{_fmt(st['mean'])}** | {_fmt(st['median'])} "
            f"| {_fmt(st['frac_below_0.25'])} | {flip} | {_fmt(st['median_seconds'], 2)} |"
        )
        for m, v in refs.items():
            lines.append(
                f"| {m} (published) | {v['n_pairs']} | {_fmt(v['mean'])} | | "
                f"{_fmt(v['frac_below_0.25'])} | | |"
            )
        lines.append("")
        lines.append(
            f"Per-pair mean error: quartiles {_fmt(st['q1'])} / {_fmt(st['median'])} / "
            f"{_fmt(st['q3'])}, worst {_fmt(st['worst'])}."
        )
        lines.append("")
        lines.append(
            "| source | target | mean | median | frac < 0.25 | sym mean | flipped "
            "| runner-up ratio | orientation | s |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|---|")
        for r in rs:
            fb = (r.get("frac_below") or {}).get("0.25")
            lines.append(
                f"| {r['source']} | {r['target']} | {_fmt(r.get('mean'))} | "
                f"{_fmt(r.get('median'))} | {_fmt(fb)} | {_fmt(r.get('sym_mean'))} | "
                f"{'yes' if r.get('flipped') else 'no'} | {_fmt(r.get('runner_up_ratio'))} | "
                f"{_fmt(r.get('orientation'), 2)} | {_fmt(r.get('seconds'), 1)} |"
            )
        lines.append("")
    return "\n".join(lines)


def _plot_curves(
    path: Path, rows: list[dict[str, Any]], ref_rows: list[dict[str, Any]] | None
) -> None:
    from .plot import _matplotlib

    Figure, _ = _matplotlib()  # no pyplot: no GUI backend, no global state

    groups = _by_dataset(rows)
    n = len(groups)
    cols = min(n, 2)
    rows_ = -(-n // cols)
    fig = Figure(figsize=(6.4 * cols, 4.8 * rows_))
    axes = fig.subplots(rows_, cols, squeeze=False).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    x = CURVE_THRESHOLDS
    for ax, (ds, rs) in zip(axes, groups.items()):
        curves = [r["curve"] for r in rs if r.get("curve") and len(r["curve"]) == len(x)]
        st = _dataset_stats(rs)
        if curves:
            y = 100 * np.mean(np.asarray(curves, dtype=float), axis=0)
            ax.plot(x, y, color="C0", lw=2.2, label=f"hkmatch (mean error {_fmt(st['mean'])})")
        refs = _reference_for(ref_rows, ds, {(r["source"], r["target"]) for r in rs})
        for i, (m, v) in enumerate(refs.items()):
            if v["frac_below_0.25"] is None:
                continue
            ax.plot(
                [0.25],
                [100 * v["frac_below_0.25"]],
                marker="osD^v<>"[i % 7],
                ls="none",
                ms=8,
                color=f"C{i + 1}",
                label=f"{m}, published (mean {_fmt(v['mean'])}; only the 0.25 point is known)",
            )
        ax.set_xlim(0, 0.255)
        ax.set_ylim(0, 101)
        ax.set_xlabel("geodesic error / sqrt(target area)")
        ax.set_ylabel("% of points with error ≤ x")
        ax.set_title(f"{ds}: cumulative error, {len(rs)} pairs (flips not forgiven)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


# -- CLI --------------------------------------------------------------------------------
def _parse_option(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise InputError(f"--option expects KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        val = json.loads(v)
    except ValueError:
        val = v
    return k.strip(), val


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``bench`` sub-command on an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "bench",
        help="match and score every pair of a dataset folder (pairs.tsv)",
        description=(
            "Match every pair of DATASET_DIR/pairs.tsv and score it under the Princeton "
            "benchmark protocol; writes OUT_DIR/results.jsonl, summary.md and curve.png. "
            "Re-running with the same OUT_DIR skips the pairs already done (and refuses "
            "an OUT_DIR whose results were made with other options)."
        ),
    )
    p.add_argument("dataset_dir", metavar="DATASET_DIR", help="folder with pairs.tsv and meshes/")
    p.add_argument("-o", "--out", required=True, metavar="OUT_DIR", help="output folder")
    p.add_argument("--limit", type=int, metavar="N", help="only the first N pairs")
    p.add_argument("--reference", metavar="TSV", help="published per-pair results to compare with")
    p.add_argument("--jobs", type=int, default=1, metavar="J", help="pairs matched concurrently")
    p.add_argument("--k", type=int, metavar="K", help="eigenpairs per shape (match option k)")
    p.add_argument(
        "--times", type=int, metavar="T", help="number of time samples (match option n_times)"
    )
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other hkmatch.match option (VALUE parsed as JSON when possible); repeatable",
    )
    p.add_argument(
        "--samples", type=int, default=1024, metavar="S", help="evaluation points per pair"
    )
    p.add_argument(
        "--pictures",
        type=int,
        default=N_PICTURES,
        metavar="N",
        help=f"draw pairs/<source>__<target>.png for the N worst pairs (default {N_PICTURES})",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    """Run ``hkmatch bench`` from parsed arguments; returns the exit code."""
    options: dict[str, Any] = dict(_parse_option(o) for o in args.option)
    if args.k is not None:
        options["k"] = args.k
    if args.times is not None:
        options["n_times"] = args.times
    t0 = time.perf_counter()
    rows = run_benchmark(
        args.dataset_dir,
        args.out,
        limit=args.limit,
        reference=args.reference,
        jobs=args.jobs,
        match_options=options,
        progress=not args.quiet,
        n_samples=args.samples,
        pictures=args.pictures,
    )
    if not args.quiet:
        st = _dataset_stats(rows)
        sys.stderr.write(
            f"{len(rows)} pairs: mean error {_fmt(st['mean'])}, frac < 0.25 "
            f"{_fmt(st['frac_below_0.25'])}, flip rate {_fmt(st['flip_rate'], 2)}; "
            f"{time.perf_counter() - t0:.1f}s; see {Path(args.out) / 'summary.md'}\n"
        )
    return 0
