"""``hkmatch bench``: run a dataset folder through the matcher and score it like the field.

``bench`` is :mod:`hkmatch.batch` over the pairs of a dataset's ``pairs.tsv`` plus
scoring: the same results store, per-shape cache, engines (``--workers``,
``--scheduler``) and progress; each pair is scored on the worker that matched it.

Output (in ``OUT_DIR``)
-----------------------
``results.jsonl``
    One JSON object per pair, appended and fsynced one whole line at a time; a re-run
    skips the pairs already there and first drops a trailing partial line left by an
    interrupted run.  A pair that fails (a bad mesh) gets an ``"status": "error"`` line.
``summary.md``
    Per dataset: our mean error, median pair error, fraction of points under 0.25, flip
    rate and median seconds per pair; with a reference TSV, the published methods' mean
    error and fraction under 0.25 over the same pairs beside ours; then every pair.
``summary.json``
    The batch summary: pairs, failures, throughput, per-shape stage seconds.
``curve.png``
    Cumulative error curves (fraction of points with error <= x, x in 0..0.25).  The
    reference file holds per-pair summaries only, so the published methods appear as
    markers at x = 0.25 (their mean fraction below 0.25), not as curves.
``maps/<source>__<target>.npy``
    Per pair: the vertex map.
``errors/<source>__<target>.npz``
    Per pair: ``points`` (true target vertices of the evaluated points) and ``errors``
    (their geodesic errors).
``pairs/<source>__<target>.png``
    Pictures of the worst few pairs (highest mean error): the correspondence from two
    sides and the error on the target (see :func:`hkmatch.plot.correspondence`).
``cache/``
    Spectra of the meshes (``--cache DIR`` to share them between runs).
``options.json``
    The match options and sample count the results were made with; a re-run with other
    options is refused rather than mixed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import _store, batch
from .evaluate import score
from .groundtruth import REFERENCE_SETS, Benchmark, GroundTruth, load_benchmark
from .shape import InputError, Shape, ShapeWarning

__all__ = ["CURVE_THRESHOLDS", "add_parser", "load_reference", "run_benchmark", "run_cli"]

#: pictures drawn by default: the pairs with the highest mean error
N_PICTURES = 3

#: thresholds at which each pair's cumulative curve is stored in results.jsonl
CURVE_THRESHOLDS = np.round(np.linspace(0.0, 0.25, 51), 6)
#: reference methods drawn and tabulated, in this order (others follow)
REFERENCE_ORDER = ("BIM", "HKM-1", "HKM-2", "MobiusVoting", "BestConformal", "GMDS")
_num = _store.num


# -- scoring on the worker --------------------------------------------------------------
class _Scorer:
    """Ground truth before the match, geodesic errors after it (runs on the worker)."""

    def __init__(self, bench: Benchmark, out: Path, n_samples: int, threads: Any) -> None:
        self.bench = bench
        self.errors_dir = str(out / "errors")
        self.n_samples = n_samples
        self.threads = threads

    def prepare(self, S: Shape, T: Shape, source: str, target: str) -> GroundTruth:
        return self.bench.ground_truth(source, target, n_source=S.n_vertices, n_target=T.n_vertices)

    def score(
        self, S: Shape, T: Shape, m: Any, gt: GroundTruth, source: str, target: str
    ) -> dict[str, Any]:
        sc = score(S, T, m.map, gt, n_samples=self.n_samples, threads=self.threads)
        arrays = {
            "points": np.asarray(sc.truth, dtype=np.int64),
            "errors": np.asarray(sc.errors, dtype=np.float64),
        }
        stem = _store.pair_stem(source, target)
        _store.write_array(Path(self.errors_dir) / f"{stem}.npz", arrays)
        return {**sc.summary(), "curve": [round(float(v), 6) for v in sc.curve(CURVE_THRESHOLDS)]}


def _default_matcher() -> Callable[..., Any]:
    import hkmatch

    m = getattr(hkmatch, "match", None)
    if m is None:
        from .matching import match

        return match
    return m  # type: ignore[no-any-return]


def _legacy_options(rows: list[dict[str, Any]], rec: dict[str, Any]) -> str | None:
    """A folder from before options.json: what its rows recorded that differs."""
    for r in rows:
        params = r.get("params") or {}
        diff = [k for k, v in rec["match_options"].items() if k in params and params[k] != v]
        if diff or (r.get("n_points") or 0) > rec["n_samples"]:
            was = ", ".join(f"{k}={json.dumps(params[k])}" for k in diff)
            return was or f"{r.get('n_points')} evaluation points per pair"
    return None


def _ok(r: dict[str, Any]) -> bool:
    return r.get("status", "ok") == "ok"


class _MeanError:
    """The running mean error shown on the progress line."""

    def __init__(self) -> None:
        self.errors: list[float] = []

    def __call__(self, row: dict[str, Any]) -> str:
        if row.get("mean") is not None:
            self.errors.append(float(row["mean"]))
        return f"mean error {np.mean(self.errors):.3f}" if self.errors else "mean error -"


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
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    cache: str | os.PathLike[str] | None = None,
) -> list[dict[str, Any]]:
    """Match and score every pair of a dataset folder, resumably.

    Parameters
    ----------
    dataset_dir : path
        A folder with ``pairs.tsv`` (see :mod:`hkmatch.groundtruth`).
    out_dir : path
        Receives ``results.jsonl``, ``summary.md``, ``summary.json``, ``curve.png``,
        ``options.json``, ``maps/``, ``errors/``, ``cache/`` and ``pairs/`` (pictures of
        the worst pairs); pairs already in ``results.jsonl`` are not run again (with the
        same options only); pairs that failed are tried again.
    limit : int, optional
        Only the first ``limit`` pairs of ``pairs.tsv``.
    reference : path, optional
        A TSV of published per-pair results (``set, source, target, method,
        mean_error, frac_below_0.25``) to put beside ours.
    jobs : int
        In this process (``workers=1``): pairs matched concurrently by threads sharing
        one Shape per mesh (the Rust core is already parallel, so 1 is usually best).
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
    workers, scheduler, client, cache
        The engine and the per-shape cache, as in :func:`hkmatch.batch.run`; by
        default one process (``workers=1``).

    Returns
    -------
    list of dict
        The result rows of the selected pairs (earlier runs' included), in pair order;
        a failed pair's row has ``"status": "error"`` and its ``error``.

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
    # fail before any work on a missing mesh
    meshes = {n: bench.mesh_path(n) for n in dict.fromkeys(n for p in pairs for n in p)}
    ref_rows = load_reference(reference) if reference is not None else None
    options = dict(match_options or {})
    matcher = matcher or _default_matcher()
    from .matching import match

    if matcher is match:
        matcher = None  # the library's match: per-shape stage and the cache
    if workers is None and scheduler is None and client is None:
        workers = 1

    out = Path(out_dir)
    rec = {
        "match_options": batch.identity_options(options, check=matcher is None),
        "n_samples": int(n_samples),
    }
    driver = batch._Driver(
        out,
        meshes,
        pairs,
        options,
        cache=Path(cache) if cache is not None else None,
        engine=lambda: batch._engine(client, scheduler, workers, jobs),
        identity=rec,
        labels={"n_samples": "samples"},
        legacy=_legacy_options,
        extra={"dataset": bench.name},
        same_run=lambda r: r.get("dataset") == bench.name,
        matcher=matcher,
        scorer=_Scorer(bench, out, n_samples, options.get("threads")),
        shape_stage=matcher is None,
        progress=progress,
        progress_extra=_MeanError(),
    )
    (out / "errors").mkdir(exist_ok=True)
    _store.clean_temporaries(out / "errors")
    try:
        driver.run(lambda r: None)
    finally:
        rows = [r for r in _store.read_results(out / "results.jsonl") if _ok(r)]
        _write_reports(out, rows, ref_rows)
    latest = {}
    for r in _store.read_results(out / "results.jsonl"):
        if r.get("dataset") == bench.name:
            latest[(r.get("source"), r.get("target"))] = r
    selected = [latest[p] for p in pairs if p in latest]
    _write_pictures(out, bench, [r for r in selected if _ok(r)], pictures)
    return selected


def _pair_arrays(out: Path, stem: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Map, evaluated points and errors of a pair (also the older ``maps/*.npz`` form)."""
    m, e, old = out / "maps" / f"{stem}.npy", out / "errors" / f"{stem}.npz", out / "maps"
    if m.is_file() and e.is_file():
        with np.load(e) as z:
            return np.load(m), z["points"], z["errors"]
    if (old / f"{stem}.npz").is_file():
        with np.load(old / f"{stem}.npz") as z:
            return z["map"], z["points"], z["errors"]
    return None


def _write_pictures(out: Path, bench: Benchmark, rows: list[dict[str, Any]], n: int) -> None:
    """Draw the ``n`` pairs with the highest mean error into ``out/pairs``."""
    stem = _store.pair_stem
    have = [
        r
        for r in rows
        if r.get("mean") is not None
        and (
            (out / "errors" / f"{stem(r['source'], r['target'])}.npz").is_file()
            or (out / "maps" / f"{stem(r['source'], r['target'])}.npz").is_file()
        )
    ]
    worst = sorted(have, key=lambda r: -float(r["mean"]))[:n]
    pdir = out / "pairs"
    keep = {f"{stem(r['source'], r['target'])}.png" for r in worst}
    names = {f"{stem(r['source'], r['target'])}.png" for r in rows}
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
        arrays = _pair_arrays(out, stem(r["source"], r["target"]))
        if arrays is None:
            continue
        mapping, points, errors = arrays
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShapeWarning)
            S = Shape.load(bench.mesh_path(r["source"]))
            T = Shape.load(bench.mesh_path(r["target"]))
        flip = ", flipped" if r.get("flipped") else ""
        plot.correspondence(
            S,
            T,
            mapping,
            pdir / f"{stem(r['source'], r['target'])}.png",
            errors=(points, errors),
            title=f"{bench.name}: {r['source']} -> {r['target']}, mean error {r['mean']:.3f}{flip}",
        )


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
            "| runner-up ratio | orientation | from | two-way agreement | s |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rs:
            fb = (r.get("frac_below") or {}).get("0.25")
            lines.append(
                f"| {r['source']} | {r['target']} | {_fmt(r.get('mean'))} | "
                f"{_fmt(r.get('median'))} | {_fmt(fb)} | {_fmt(r.get('sym_mean'))} | "
                f"{'yes' if r.get('flipped') else 'no'} | {_fmt(r.get('runner_up_ratio'))} | "
                f"{_fmt(r.get('orientation'), 2)} | {r.get('origin', '')} | "
                f"{_fmt(r.get('agreement'), 2)}{' judged' if r.get('judged') else ''} | "
                f"{_fmt(r.get('seconds'), 1)} |"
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
def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``bench`` sub-command on an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "bench",
        help="match and score every pair of a dataset folder (pairs.tsv)",
        description=(
            "Match every pair of DATASET_DIR/pairs.tsv and score it under the Princeton "
            "benchmark protocol; writes OUT_DIR/results.jsonl, summary.md and curve.png. "
            "Re-running with the same OUT_DIR skips the pairs already done (and refuses "
            "an OUT_DIR whose results were made with other options). The same engine as "
            "`hkmatch batch`."
        ),
    )
    p.add_argument("dataset_dir", metavar="DATASET_DIR", help="folder with pairs.tsv and meshes/")
    p.add_argument("-o", "--out", required=True, metavar="OUT_DIR", help="output folder")
    p.add_argument("--limit", type=int, metavar="N", help="only the first N pairs")
    p.add_argument("--reference", metavar="TSV", help="published per-pair results to compare with")
    p.add_argument(
        "--jobs", type=int, default=1, metavar="J", help="with one worker: pairs run by threads"
    )
    batch.add_engine_options(p, workers_default="1")
    batch.add_match_options(p)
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
    t0 = time.perf_counter()
    rows = run_benchmark(
        args.dataset_dir,
        args.out,
        limit=args.limit,
        reference=args.reference,
        jobs=args.jobs,
        match_options=batch.match_options_of(args),
        progress=not args.quiet,
        n_samples=args.samples,
        pictures=args.pictures,
        workers=args.workers,
        scheduler=batch.scheduler_of(args),
        cache=args.cache,
    )
    ok = [r for r in rows if _ok(r)]
    if not args.quiet:
        st = _dataset_stats(ok)
        sys.stderr.write(
            f"{len(ok)} pairs: mean error {_fmt(st['mean'])}, frac < 0.25 "
            f"{_fmt(st['frac_below_0.25'])}, flip rate {_fmt(st['flip_rate'], 2)}; "
            f"{time.perf_counter() - t0:.1f}s; see {Path(args.out) / 'summary.md'}\n"
        )
    failed = len(rows) - len(ok)
    if failed:
        for r in rows:
            if not _ok(r):
                print(
                    f"hkmatch: failed: {r['source']} -> {r['target']}: {r.get('error')}",
                    file=sys.stderr,
                )
        print(
            f"hkmatch: error: {failed} of {len(rows)} pairs failed; see "
            f"{Path(args.out) / 'results.jsonl'}",
            file=sys.stderr,
        )
        return 1
    return 0
