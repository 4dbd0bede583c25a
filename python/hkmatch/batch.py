"""Batch matching: many pairs, each shape's work done once, on a local pool or on Dask.

``hkmatch batch MESH... -o OUT`` and :func:`run` match every pair of a set of meshes
(all ordered pairs, every mesh against a template, or an explicit pairs file) into a
results folder that survives a kill:

``OUT/results.jsonl``
    One fsynced JSON line per finished pair (``"status": "ok"``) or failed pair
    (``"status": "error"`` with the reason, naming the file); written only by the driving
    process, after the pair's map is in place.  The latest line of a pair counts.
``OUT/maps/<source>__<target>.npy``
    The vertex map (``(n_source,) int64``), written to a temporary name and renamed.
``OUT/cache/``
    The per-shape cache (``--cache DIR`` to share one between runs): each shape's
    spectrum, keyed by a hash of ``V``, ``F`` and the parameters, written atomically.
``OUT/options.json``
    The match options of the run; a re-run with other options is refused.
``OUT/summary.json``
    Pairs, failures, median seconds per pair, per-shape stage seconds, throughput.

Each shape is loaded and its spectrum computed once, by one task, before the pairs that
need it start; a pair task then reads both shapes' spectra from the cache, so nothing of
size ``n × k`` goes through a scheduler.  Re-running the same command after a kill (of
the driver or of a worker) runs only the pairs without a result line; pairs whose latest
line is an error are tried again.

Engines: ``workers=1`` runs in this process; ``workers=N`` a pool of ``N`` worker
processes, each limited to ``cores // N`` BLAS and Rust threads; ``client=`` (or
``--scheduler``) a :class:`dask.distributed.Client` (``pip install "hkmatch[dask]"``).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import glob
import hashlib
import inspect
import json
import os
import queue
import socket
import statistics
import sys
import threading
import time
import warnings
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import _store, _threads
from ._atomic import write_atomic
from ._progress import PairProgress, fmt_seconds
from .groundtruth import MESH_SUFFIXES
from .shape import InputError, Shape, ShapeWarning

__all__ = ["PairResult", "Run", "Summary", "collect_meshes", "plan_pairs", "run"]

#: a worker's process is lost this many times running one pair before the pair fails
MAX_ATTEMPTS = 3
#: options of :func:`hkmatch.match` that do not change its result (not part of the identity)
_NOT_IDENTITY = ("threads", "progress")
#: vertices of the shapes each worker process keeps in memory (at least the current pair)
SHAPE_MEMORY_VERTICES = 300_000
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS")


# -- inputs -----------------------------------------------------------------------------
def _mesh_files(folder: Path) -> list[Path]:
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in MESH_SUFFIXES)
    if not files and (folder / "meshes").is_dir():  # a dataset folder
        return _mesh_files(folder / "meshes")
    return [f for f in files if f.is_file()]


def collect_meshes(inputs: Iterable[str | os.PathLike[str]]) -> dict[str, Path]:
    """Mesh names (file stems) and paths from files, globs and folders, in input order.

    Raises
    ------
    InputError
        An input matches no mesh file, or two different files have the same name.
    """
    out: dict[str, Path] = {}
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files = _mesh_files(p)
            if not files:
                raise InputError(f"{p}: the folder holds no mesh file ({', '.join(MESH_SUFFIXES)})")
        elif p.exists():
            files = [p]
        elif glob.has_magic(str(item)):
            files = [
                Path(f)
                for f in sorted(glob.glob(str(item)))
                if Path(f).suffix.lower() in MESH_SUFFIXES and Path(f).is_file()
            ]
            if not files:
                raise InputError(f"{item}: matches no mesh file")
        else:
            raise InputError(f"{p}: no such file")
        for f in files:
            name = f.stem
            if name in out and out[name].resolve() != f.resolve():
                raise InputError(
                    f"two meshes are named {name!r}: {out[name]} and {f}; a shape's name is "
                    "its file stem and must be unique"
                )
            out.setdefault(name, f)
    return out


def plan_pairs(
    meshes: dict[str, Path],
    *,
    template: str | None = None,
    both: bool = False,
    pairs: Sequence[tuple[str, str]] | None = None,
) -> list[tuple[str, str]]:
    """The (source, target) names of a batch.

    All ordered pairs by default; with ``template`` (a name in ``meshes``) the pairs
    ``template -> mesh`` for every other mesh (so every mesh gets the template's vertex
    numbering), and ``mesh -> template`` too with ``both``; or the explicit ``pairs``.
    """
    names = list(meshes)
    if pairs is not None:
        if template is not None:
            raise InputError("give either a pairs file or a template, not both")
        missing = sorted({n for p in pairs for n in p if n not in meshes})
        if missing:
            raise InputError(
                f"the pairs name meshes that are not among the inputs: {', '.join(missing)}"
            )
        out = list(dict.fromkeys((str(s), str(t)) for s, t in pairs))
    elif template is not None:
        if template not in meshes:
            raise InputError(f"template {template!r} is not among the meshes")
        out = [(template, n) for n in names if n != template]
        if both:
            out += [(n, template) for n in names if n != template]
    else:
        out = [(s, t) for s in names for t in names if s != t]
    if not out:
        raise InputError("no pairs to match (give at least two meshes)")
    return out


# -- options ----------------------------------------------------------------------------
def _match_defaults() -> dict[str, Any]:
    """Every option of :func:`hkmatch.match` and its default."""
    from . import matching

    out = {
        n: p.default
        for n, p in inspect.signature(matching.match).parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    }
    options = getattr(matching, "MatchOptions", None)  # match(..., options=, **overrides)
    if options is not None and dataclasses.is_dataclass(options):
        out.pop("options", None)
        out.update({f.name: f.default for f in dataclasses.fields(options)})
    return out


def identity_options(options: dict[str, Any], *, check: bool = True) -> dict[str, Any]:
    """The options that make a run's identity: given, not defaults, not ``threads``.

    With ``check`` an option :func:`hkmatch.match` does not know is refused.
    """
    defaults = _match_defaults()
    unknown = sorted(k for k in options if k not in defaults)
    if check and unknown:
        raise InputError(
            f"unknown match option(s) {', '.join(unknown)} (known: {', '.join(sorted(defaults))})"
        )
    return {
        k: _store.jsonable(v)
        for k, v in sorted(options.items())
        if k not in _NOT_IDENTITY
        and not (k in defaults and _store.jsonable(v) == _store.jsonable(defaults[k]))
    }


def _options_hash(rec: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(rec, sort_keys=True).encode()).hexdigest()[:16]


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


# -- what runs on a worker --------------------------------------------------------------
_SHAPES: OrderedDict[tuple[str, str], Shape] = OrderedDict()
_SHAPES_LOCK = threading.Lock()


def _shape(path: str, cache: str, caught: list[str] | None = None) -> Shape:
    """The shape of ``path``, kept in this process (a few, most recently used).

    The :class:`ShapeWarning` messages of a fresh load are appended to ``caught``.
    """
    key = (path, cache)
    with _SHAPES_LOCK:
        if key in _SHAPES:
            _SHAPES.move_to_end(key)
            return _SHAPES[key]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always" if caught is not None else "ignore", ShapeWarning)
        sh = Shape.load(path, cache_dir=cache)
    if caught is not None:
        caught.extend(str(w.message) for w in seen if issubclass(w.category, ShapeWarning))
    with _SHAPES_LOCK:
        _SHAPES[key] = sh
        # keep the two newest always, older ones while they fit the budget
        while len(_SHAPES) > 2 and sum(s.n_vertices for s in _SHAPES.values()) > (
            SHAPE_MEMORY_VERTICES
        ):
            _SHAPES.popitem(last=False)
    return sh


def _forget_shapes() -> None:
    with _SHAPES_LOCK:
        _SHAPES.clear()


def _worker_info() -> dict[str, Any]:
    try:
        import resource

        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    except (ImportError, OSError):  # pragma: no cover - not POSIX
        rss = None
    return {"host": socket.gethostname(), "pid": os.getpid(), "peak_rss_mb": rss}


def _spectrum_k(options: dict[str, Any]) -> tuple[int, int]:
    """The eigenpairs a match with ``options`` needs per shape: ``k``, and the refinement's."""
    defaults = _match_defaults()
    k = int(options.get("k", defaults["k"]))
    rk = options.get("refine_k", defaults.get("refine_k"))
    if options.get("refine", defaults["refine"]) and rk is not None:
        return k, max(k, int(rk))
    return k, k


def _shape_task(
    name: str, path: str, cache: str, k: int, k_refine: int | None = None
) -> dict[str, Any]:
    """Load a mesh and compute (or find) its spectrum in the cache; small result only.

    ``k_refine`` (the refinement's eigenpairs, when more than ``k``) is capped below
    the shape's referenced vertices, as the refinement caps it.
    """
    t0 = time.perf_counter()
    caught: list[str] = []
    try:
        sh = _shape(path, cache, caught)  # kept: this worker's pairs reuse it
        t1 = time.perf_counter()
        if k_refine is not None and k_refine > k:
            k = max(k, min(k_refine, int(sh.referenced.sum()) - 1))
        cache_file = Path(cache) / f"spectrum-{sh._cache_key(k)}.npz"
        computed = not cache_file.exists()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShapeWarning)
            sh.spectrum(k)
        t2 = time.perf_counter()
    except Exception as exc:  # reported on every pair of the shape
        return {"name": name, "error": _reason(exc), "seconds": time.perf_counter() - t0}
    return {
        "name": name,
        "n_vertices": sh.n_vertices,
        "cache_file": cache_file.name,
        "computed": computed,
        "seconds": {"load": t1 - t0, "spectrum": t2 - t1},
        "warnings": caught,
        "worker": _worker_info(),
    }


def _reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if not isinstance(exc, ValueError):
        text = f"{type(exc).__name__}: {text}"
    return " ".join(text.split())


_VERSIONS: dict[str, str] = {}


def _versions() -> dict[str, str]:
    if not _VERSIONS:
        from .cli import _versions as versions

        _VERSIONS.update(versions())
    return _VERSIONS


class _Fatal(Exception):
    """A problem of the whole run (bench: its ground truth), not of one pair."""


def _pair_task(job: dict[str, Any]) -> dict[str, Any]:
    """Match one pair, write its map (atomically); return its record (never raises)."""
    t0 = time.perf_counter()
    source, target = job["source"], job["target"]
    base = {"source": source, "target": target, **job["extra"]}
    stage = "load"
    try:
        S = _shape(job["source_path"], job["cache"])
        T = _shape(job["target_path"], job["cache"])
        t_load = time.perf_counter() - t0
        scorer = job.get("scorer")
        ctx = None
        if scorer is not None:
            stage = "score"
            ctx = scorer.prepare(S, T, source, target)
        stage = "match"
        matcher = job.get("matcher")
        if matcher is None:
            from .matching import match

            matcher = match
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShapeWarning)
            m = matcher(S, T, **job["options"])
        t2 = time.perf_counter()
        _store.write_array(Path(job["map_path"]), np.asarray(m.map, dtype=np.int64))
        timings = {str(k): float(v) for k, v in dict(getattr(m, "timings", {}) or {}).items()}
        timings.update({"load": t_load, "match": t2 - t1})
        lm = np.asarray(getattr(m, "landmarks", np.zeros((0, 2))), dtype=np.int64).reshape(-1, 2)
        row: dict[str, Any] = {
            **base,
            "status": "ok",
            "map": job["map_rel"],
            "n_source": S.n_vertices,
            "n_target": T.n_vertices,
        }
        if scorer is not None:
            stage = "score"
            row.update(scorer.score(S, T, m, ctx, source, target))
            timings["evaluate"] = time.perf_counter() - t2
        row.update(
            {
                "landmarks": lm.tolist(),
                "origin": str(getattr(m, "origin", "landmarks")),
                "energy": _store.num(getattr(m, "energy", None)),
                "runner_up_ratio": _store.num(getattr(m, "runner_up_ratio", None)),
                "orientation": _store.num(getattr(m, "orientation", None)),
                "agreement": _store.num(getattr(m, "agreement", None)),
                "judged": bool(getattr(m, "judged", False)),
                "timings": timings,
                "seconds": time.perf_counter() - t0,
                "params": _store.jsonable(dict(getattr(m, "params", {}) or {})),
            }
        )
    except Exception as exc:
        status = "fatal" if stage == "score" else "error"
        return {
            **base,
            "status": status,
            "error": _reason(exc),
            "seconds": time.perf_counter() - t0,
        }
    row.update({"versions": _versions(), "worker": _worker_info()})
    return row


# -- engines ----------------------------------------------------------------------------
class _Lost(Exception):
    """The worker running a task died."""


def _thread_env(threads: int) -> dict[str, str]:
    """Thread limits for a worker: ``threads``, or lower where the environment says so."""
    env = {}
    for var in _THREAD_VARS:
        try:
            have = int(os.environ.get(var, ""))
        except ValueError:
            have = 0
        env[var] = str(min(have, threads) if have > 0 else threads)
    return env


def _init_worker(env: dict[str, str], parent: int) -> None:
    os.environ.update(env)  # RAYON_NUM_THREADS is read when Rust first runs in parallel

    def watch() -> None:  # a pool worker outliving a killed driver stops
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


class _Futures:
    """An engine over :mod:`concurrent.futures`: in-process threads or worker processes."""

    def __init__(self, workers: int, processes: bool) -> None:
        self.workers = workers
        self.processes = processes
        self.generation = 0
        self.env = _thread_env(max(1, _threads.cores() // workers)) if processes else {}
        self._start()

    @property
    def name(self) -> str:
        if not self.processes:
            return "in-process" + (f" ({self.workers} threads)" if self.workers > 1 else "")
        return f"{self.workers} worker processes ({self.env['RAYON_NUM_THREADS']} threads each)"

    def _start(self) -> None:
        if self.processes:
            import multiprocessing

            self.pool: cf.Executor = cf.ProcessPoolExecutor(
                self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(self.env, os.getpid()),
            )
        else:
            self.pool = cf.ThreadPoolExecutor(self.workers, thread_name_prefix="hkmatch-batch")
        self.generation += 1

    def submit(self, fn: Callable[..., Any], *args: Any, key: str) -> Any:
        # BLAS reads its thread count when a worker process imports numpy: spawn with the
        # limits in the environment (worker processes are started by submit)
        with _environ(self.env):
            try:
                fut = self.pool.submit(fn, *args)
            except BrokenProcessPool:
                # a worker died and no result has told us yet (another task of the
                # pool finished first): replace the pool now; the lost tasks' futures
                # belong to the old generation and come back as _Lost
                self.pool.shutdown(wait=False, cancel_futures=True)
                self._start()
                fut = self.pool.submit(fn, *args)
        fut.generation = self.generation  # type: ignore[attr-defined]
        return fut

    def running(self, handles: Iterable[Any]) -> set[Any]:
        return {h for h in handles if h.running()}

    def drop_queued(self, handles: Iterable[Any]) -> list[Any]:
        return [h for h in handles if h.cancel()]

    def wait(self, handles: Sequence[Any], timeout: float) -> list[Any]:
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return list(done)

    def result(self, handle: Any) -> Any:
        try:
            return handle.result()
        except BrokenProcessPool:
            if handle.generation == self.generation:  # the first loss seen: a new pool
                self.pool.shutdown(wait=False, cancel_futures=True)
                self._start()
            raise _Lost() from None

    def close(self, cancel: bool = False) -> None:
        if cancel and self.processes:
            for p in list(getattr(self.pool, "_processes", {}).values()):
                p.kill()
        self.pool.shutdown(wait=not cancel, cancel_futures=True)


_ENV_LOCK = threading.Lock()


class _environ:
    def __init__(self, env: dict[str, str]) -> None:
        self.env = env

    def __enter__(self) -> None:
        _ENV_LOCK.acquire()
        self.old = {k: os.environ.get(k) for k in self.env}
        os.environ.update(self.env)

    def __exit__(self, *exc: Any) -> None:
        for k, v in self.old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        _ENV_LOCK.release()


def _distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise InputError(
            "a Dask scheduler needs dask.distributed, which is not installed: pip install "
            '"hkmatch[dask]"'
        ) from None
    return distributed


class _Dask:
    """An engine over a :class:`distributed.Client`; the scheduler re-runs lost tasks."""

    def __init__(
        self, client: Any = None, scheduler: str | None = None, workers: int | None = None
    ) -> None:
        self.distributed = _distributed()
        self.own: list[Any] = []
        if client is None:
            if scheduler == "local":
                n = workers or _threads.cores()
                cluster = self.distributed.LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    env=_thread_env(max(1, _threads.cores() // n)),
                )
                self.own.append(cluster)
                client = self.distributed.Client(cluster)
            else:
                try:
                    client = self.distributed.Client(scheduler, timeout="20s")
                except OSError as exc:
                    raise InputError(
                        f"cannot reach the Dask scheduler {scheduler}: {exc}"
                    ) from None
            self.own.insert(0, client)
        self.client = client
        self.token = os.urandom(4).hex()  # keys unique even beside a killed run's tasks
        n_workers = len(client.scheduler_info().get("workers", {}))
        self.name = f"dask {client.scheduler.address} ({n_workers} workers)"

    def submit(self, fn: Callable[..., Any], *args: Any, key: str) -> Any:
        return self.client.submit(fn, *args, key=f"{key}-{self.token}", pure=False, retries=0)

    def running(self, handles: Iterable[Any]) -> set[Any]:
        return set()

    def drop_queued(self, handles: Iterable[Any]) -> list[Any]:
        handles = list(handles)
        self.client.cancel(handles)
        return handles

    def wait(self, handles: Sequence[Any], timeout: float) -> list[Any]:
        try:
            done, _ = self.distributed.wait(
                list(handles), timeout=timeout, return_when="FIRST_COMPLETED"
            )
        except Exception as exc:  # distributed's TimeoutError differs between versions
            if "Timeout" in type(exc).__name__:
                return []
            raise
        return list(done)

    def result(self, handle: Any) -> Any:
        # a task lost with its worker is re-run by the scheduler itself (up to its
        # allowed-failures, then KilledWorker); the tasks catch their own errors
        try:
            return handle.result()
        except self.distributed.KilledWorker:
            raise _Lost(f"the Dask workers running this task died {MAX_ATTEMPTS} times") from None
        except Exception as exc:  # cancelled by the scheduler, a lost connection
            raise _Lost(f"the Dask task failed: {_reason(exc)}") from None

    def close(self, cancel: bool = False) -> None:
        for obj in self.own:
            try:
                obj.close()
            except Exception:  # pragma: no cover - closing a broken cluster
                pass


def _engine(client: Any, scheduler: str | None, workers: int | None, jobs: int) -> Any:
    if client is not None or scheduler:
        if scheduler and scheduler != "local" and workers is not None:
            raise InputError(
                "--workers sets the local pool or --scheduler local; a cluster's workers are "
                "started with `dask worker`"
            )
        return _Dask(client, scheduler, workers)
    if workers is None:
        workers = _threads.cores()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"`workers` must be a positive integer, got {workers!r}")
    if workers == 1:
        return _Futures(jobs, processes=False)
    return _Futures(workers, processes=True)


# -- results ----------------------------------------------------------------------------
@dataclass(frozen=True)
class PairResult:
    """One finished pair of a batch.

    Attributes
    ----------
    source, target : str
        The shapes' names.
    ok : bool
        False when the pair failed (``error`` says why).
    record : dict
        Its line of ``results.jsonl``.
    map_path : Path or None
        The ``.npy`` vertex map.
    """

    source: str
    target: str
    ok: bool
    error: str | None
    record: dict[str, Any]
    map_path: Path | None

    def load_map(self) -> np.ndarray:
        """The ``(n_source,) int64`` vertex map."""
        if self.map_path is None:
            raise InputError(f"{self.source} -> {self.target} failed: {self.error}")
        return np.load(self.map_path)


@dataclass(frozen=True)
class Summary:
    """The outcome of a batch run (also written to ``OUT/summary.json``)."""

    out: Path
    engine: str
    pairs: int
    done: int
    failed: int
    resumed: int
    matched: int
    seconds: float
    pairs_per_minute: float | None
    median_seconds: float | None
    shape_seconds: float
    spectra_computed: int
    spectra_cached: int
    failures: list[dict[str, Any]] = field(default_factory=list)
    shapes: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The summary as plain JSON types."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["out"] = str(self.out)
        return _store.jsonable(d)  # type: ignore[no-any-return]

    def __str__(self) -> str:
        med = "n/a" if self.median_seconds is None else f"{self.median_seconds:.1f}s"
        ppm = "n/a" if self.pairs_per_minute is None else f"{self.pairs_per_minute:.1f}"
        return (
            f"{self.done}/{self.pairs} pairs done, {self.failed} failed ({self.resumed} from an "
            f"earlier run); {self.matched} matched in {fmt_seconds(self.seconds)} on "
            f"{self.engine}: {ppm} pairs/min, median {med} per pair; shapes "
            f"{self.shape_seconds:.1f}s ({self.spectra_computed} spectra computed, "
            f"{self.spectra_cached} cached)"
        )


class Run:
    """A batch running in the background: iterate for results as they finish.

    ``for r in run(...)`` yields a :class:`PairResult` per pair this run finishes (those
    done by an earlier run are not repeated); :meth:`wait` returns the :class:`Summary`.
    """

    def __init__(self, driver: _Driver) -> None:
        self._driver = driver
        self._queue: queue.Queue[Any] = queue.Queue()
        self._summary: Summary | None = None
        self._error: BaseException | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._main, name="hkmatch-batch", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        try:
            self._summary = self._driver.run(self._queue.put)
        except BaseException as exc:  # handed to the caller
            self._error = exc
        finally:
            self._done.set()
            self._queue.put(None)

    def __iter__(self) -> Iterator[PairResult]:
        while True:
            try:
                item = self._queue.get(timeout=0.2)  # stay interruptible
            except queue.Empty:
                continue
            if item is None:
                self._queue.put(None)
                break
            yield item
        self._raise()

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def wait(self) -> Summary:
        """Block until every pair is done; the :class:`Summary` (or the run's error)."""
        while not self._done.wait(0.2):
            pass
        self._thread.join()
        self._raise()
        assert self._summary is not None
        return self._summary

    @property
    def summary(self) -> Summary:
        """:meth:`wait`."""
        return self.wait()

    def cancel(self) -> None:
        """Stop: no new pairs, worker processes ended; finished pairs stay in the store."""
        self._driver.stop.set()
        self._done.wait()


# -- the driver -------------------------------------------------------------------------
@dataclass
class _Task:
    kind: str  # "shape" or "pair"
    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    attempts: int = 0


class _Driver:
    """Plans, submits and records one run; the only writer of ``results.jsonl``."""

    def __init__(
        self,
        out: Path,
        meshes: dict[str, Path],
        pairs: list[tuple[str, str]],
        options: dict[str, Any],
        *,
        cache: Path | None,
        engine: Callable[[], Any],
        identity: dict[str, Any],
        labels: dict[str, str] | None = None,
        legacy: Any = None,
        extra: dict[str, Any] | None = None,
        same_run: Callable[[dict[str, Any]], bool] = lambda r: True,
        matcher: Any = None,
        scorer: Any = None,
        shape_stage: bool = True,
        progress: bool = False,
        progress_extra: Callable[[dict[str, Any]], str] | None = None,
    ) -> None:
        self.out = out
        self.meshes = meshes
        self.pairs = pairs
        self.options = dict(options)
        self.cache = cache if cache is not None else out / "cache"
        self.make_engine = engine
        self.extra = dict(extra or {})
        self.matcher = matcher
        self.scorer = scorer
        self.shape_stage = shape_stage
        self.progress = progress
        self.progress_extra = progress_extra
        self.stop = threading.Event()
        # the store: checked here, so that a bad OUT fails before anything runs
        if out.exists() and not out.is_dir():
            raise InputError(f"{out}: exists and is not a directory")
        out.mkdir(parents=True, exist_ok=True)
        self.lock_fd = _store.lock(out)
        try:
            self.rows = _store.read_results(out / "results.jsonl")
            _store.check_options(out, self.rows, identity, labels=labels, legacy=legacy)
            _store.write_options(out, identity)
            self.options_hash = _options_hash(identity)
            (out / "maps").mkdir(exist_ok=True)
            self.cache.mkdir(parents=True, exist_ok=True)
            _store.clean_temporaries(out / "maps")
            _store.clean_temporaries(self.cache)
            latest: dict[tuple[str, str], dict[str, Any]] = {}
            for r in self.rows:
                if same_run(r):
                    latest[(r.get("source"), r.get("target"))] = r  # type: ignore[index]
            self.latest = latest
            self.todo = [p for p in pairs if latest.get(p, {}).get("status") != "ok"]
        except BaseException:
            _store.unlock(self.lock_fd)
            raise

    def _job(self, s: str, t: str) -> dict[str, Any]:
        stem = _store.pair_stem(s, t)
        return {
            "source": s,
            "target": t,
            "source_path": str(self.meshes[s]),
            "target_path": str(self.meshes[t]),
            "cache": str(self.cache),
            "options": self.options,
            "map_path": str(self.out / "maps" / f"{stem}.npy"),
            "map_rel": f"maps/{stem}.npy",
            "extra": {**self.extra, "options_hash": self.options_hash},
            "matcher": self.matcher,
            "scorer": self.scorer,
        }

    def run(self, emit: Callable[[PairResult], None]) -> Summary:
        t0 = time.perf_counter()
        todo = self.todo
        writer = _store.ResultWriter(self.out / "results.jsonl")
        prog = PairProgress(
            len(self.pairs),
            len(self.pairs) - len(todo),
            enabled=self.progress,
            extra=self.progress_extra,
        )
        new_rows: list[dict[str, Any]] = []
        shapes: dict[str, dict[str, Any]] = {}
        fatal: str | None = None
        engine: Any = None
        try:
            engine = self.make_engine() if todo else None
            names = list(dict.fromkeys(n for p in todo for n in p))
            waiting: dict[str, list[tuple[str, str]]] = {n: [] for n in names}
            pending: dict[Any, _Task] = {}
            k, k_refine = _spectrum_k(self.options)

            def submit(task: _Task) -> None:
                task.attempts += 1
                pending[engine.submit(task.fn, *task.args, key=f"{task.key}-{task.attempts}")] = (
                    task
                )

            def record(row: dict[str, Any]) -> None:
                writer.write(row)
                new_rows.append(row)
                ok = row.get("status") == "ok"
                prog.update(row, failed=not ok)
                emit(
                    PairResult(
                        row["source"],
                        row["target"],
                        ok,
                        row.get("error"),
                        row,
                        self.out / row["map"] if ok else None,
                    )
                )

            def pair_ready(s: str, t: str) -> None:
                bad = [(n, shapes[n]) for n in (s, t) if "error" in shapes[n]]
                if bad:
                    n, info = bad[0]
                    record(
                        {
                            "source": s,
                            "target": t,
                            **self.extra,
                            "options_hash": self.options_hash,
                            "status": "error",
                            "error": f"{info['error']}"
                            if str(self.meshes[n]) in info["error"]
                            else f"{self.meshes[n]}: {info['error']}",
                            "seconds": 0.0,
                        }
                    )
                    return
                key = f"pair-{_store.pair_stem(s, t)}-{self.options_hash}"
                submit(_Task("pair", key, _pair_task, (self._job(s, t),)))

            if self.shape_stage:
                for n in names:
                    key = f"shape-{n}-{self.options_hash}"
                    args = (n, str(self.meshes[n]), str(self.cache), k, k_refine)
                    submit(_Task("shape", key, _shape_task, args))
                for s, t in todo:
                    waiting[s].append((s, t))
                    if t != s:
                        waiting[t].append((s, t))
            else:
                for n in names:
                    shapes[n] = {"name": n}
                for s, t in todo:
                    pair_ready(s, t)
            running: set[Any] = set()
            while pending:
                if self.stop.is_set():
                    break
                done = engine.wait(list(pending), timeout=0.5)
                if not done:
                    running = engine.running(pending)
                    continue
                for h in done:
                    task = pending.pop(h)
                    try:
                        res = engine.result(h)
                    except _Lost as lost:
                        died_here = not running or h in running or bool(lost.args)
                        if lost.args:
                            task.attempts = MAX_ATTEMPTS
                        elif not died_here:
                            task.attempts -= 1  # queued behind a lost worker: not its fault
                        if task.attempts < MAX_ATTEMPTS and fatal is None:
                            submit(task)
                            continue
                        res = _lost_result(task, lost.args[0] if lost.args else None)
                    if task.kind == "shape":
                        shapes[res["name"]] = res
                        prog.shape(res["name"], len(shapes), len(names), failed="error" in res)
                        for s, t in waiting.pop(res["name"], []):
                            if s in shapes and t in shapes and fatal is None:
                                pair_ready(s, t)
                    elif res.get("status") == "fatal":
                        fatal = fatal or res["error"]
                    else:
                        record(res)
                if fatal is not None:  # let what runs finish (and be recorded), then stop
                    for h in engine.drop_queued(list(pending)):
                        pending.pop(h)
                running = engine.running(pending)
            cancelled = self.stop.is_set()
        except BaseException:
            cancelled = True
            raise
        finally:
            if engine is not None:
                engine.close(cancel=cancelled)
            writer.close()
            prog.close()
            _forget_shapes()
            _store.unlock(self.lock_fd)
        if fatal is not None:
            raise InputError(fatal)
        return self._summary(engine, t0, new_rows, shapes)

    def _summary(
        self,
        engine: Any,
        t0: float,
        new_rows: list[dict[str, Any]],
        shapes: dict[str, dict[str, Any]],
    ) -> Summary:
        latest = dict(self.latest)
        for r in new_rows:
            latest[(r["source"], r["target"])] = r
        mine = [latest[p] for p in self.pairs if p in latest]
        failures = [r for r in mine if r.get("status") != "ok"]
        secs = [r["seconds"] for r in new_rows if r.get("status") == "ok"]
        wall = time.perf_counter() - t0
        done_new = sum(1 for r in new_rows if r.get("status") == "ok")
        shape_list = [
            shapes[n] for n in sorted(shapes) if "worker" in shapes[n] or "error" in shapes[n]
        ]
        shape_secs = sum(
            sum(s["seconds"].values()) if isinstance(s.get("seconds"), dict) else 0.0
            for s in shape_list
        )
        summ = Summary(
            out=self.out,
            engine=engine.name if engine is not None else "none (nothing to do)",
            pairs=len(self.pairs),
            done=len(mine) - len(failures),
            failed=len(failures),
            resumed=len(self.pairs) - len(self.todo),
            matched=done_new,
            seconds=wall,
            pairs_per_minute=60.0 * done_new / wall if done_new and wall > 0 else None,
            median_seconds=statistics.median(secs) if secs else None,
            shape_seconds=shape_secs,
            spectra_computed=sum(1 for s in shape_list if s.get("computed")),
            spectra_cached=sum(1 for s in shape_list if s.get("computed") is False),
            failures=[
                {"source": r["source"], "target": r["target"], "error": r.get("error")}
                for r in failures
            ],
            shapes=shape_list,
        )
        if self.todo or not (self.out / "summary.json").exists():  # keep the last real run's
            text = (json.dumps(summ.to_json(), indent=2) + "\n").encode()
            write_atomic(self.out / "summary.json", lambda fh: fh.write(text))
        return summ


def _lost_result(task: _Task, why: str | None = None) -> dict[str, Any]:
    why = (why or f"the worker process died {MAX_ATTEMPTS} times while running it") + (
        " (out of memory, or killed?)"
    )
    if task.kind == "shape":
        return {"name": task.args[0], "error": why}
    job = task.args[0]
    return {
        "source": job["source"],
        "target": job["target"],
        **job["extra"],
        "status": "error",
        "error": why,
        "seconds": 0.0,
    }


# -- the public entry -------------------------------------------------------------------
def run(
    pairs_or_meshes: Any,
    out: str | os.PathLike[str],
    *,
    client: Any = None,
    workers: int | None = None,
    scheduler: str | None = None,
    template: str | os.PathLike[str] | None = None,
    both: bool = False,
    cache: str | os.PathLike[str] | None = None,
    progress: bool = False,
    matcher: Callable[..., Any] | None = None,
    **match_options: Any,
) -> Run:
    """Match many pairs into the results folder ``out``, resumably; returns at once.

    Parameters
    ----------
    pairs_or_meshes : sequence of paths, or of (source, target) path pairs
        Mesh files, globs or folders (all ordered pairs, or every mesh against
        ``template``), or explicit ``(source_path, target_path)`` pairs.  A shape's name
        is its file stem; two files with one name are refused.
    out : path
        The results folder (see :mod:`hkmatch.batch`); pairs already there are skipped.
    client : distributed.Client, optional
        Run on this Dask cluster (the workers need hkmatch and the files' paths).
    workers : int, optional
        Without a client: ``1`` runs in this process, ``N`` in ``N`` worker processes
        (default: one per core), each with ``cores // N`` BLAS and Rust threads.  With
        ``scheduler="local"``: the number of Dask workers.
    scheduler : str, optional
        ``"tcp://host:port"`` of a Dask scheduler, or ``"local"`` for a LocalCluster.
    template : path or name, optional
        Match ``template -> mesh`` for every mesh (and ``mesh -> template`` with ``both``).
    cache : path, optional
        The per-shape cache (default ``out/cache``); share one between runs.
    progress : bool
        Progress bar on stderr.
    matcher : callable, optional
        Replaces :func:`hkmatch.match` (same signature and result; importable by workers).
    **match_options
        Options of :func:`hkmatch.match` (``k``, ``n_times``, ...): the run's identity; a
        re-run into ``out`` with other options raises :class:`InputError`.

    Returns
    -------
    Run
        Iterate it for a :class:`PairResult` per pair as it finishes; ``.wait()`` (or
        ``.summary``) for the :class:`Summary`.  Errors of the inputs or of ``out`` are
        raised here, before anything runs.
    """
    items: list[Any] = (
        [pairs_or_meshes]
        if isinstance(pairs_or_meshes, (str, os.PathLike))
        else list(pairs_or_meshes)
    )
    explicit = None
    if items and all(isinstance(x, (tuple, list)) and len(x) == 2 for x in items):
        meshes = collect_meshes([p for pair in items for p in pair])
        explicit = [(Path(s).stem, Path(t).stem) for s, t in items]
    else:
        meshes = collect_meshes(items)
    tname = None
    if template is not None:
        tpath = Path(template)
        if tpath.exists():
            tname = next(iter(collect_meshes([tpath])))
            meshes = collect_meshes([tpath, *meshes.values()])
        else:
            tname = str(template)
    pairs = plan_pairs(meshes, template=tname, both=both, pairs=explicit)
    used = {n for p in pairs for n in p}
    meshes = {n: p for n, p in meshes.items() if n in used}
    ident = {"match_options": identity_options(match_options, check=matcher is None)}
    options = dict(match_options)
    driver = _Driver(
        Path(out),
        meshes,
        pairs,
        options,
        cache=Path(cache) if cache is not None else None,
        engine=lambda: _engine(client, scheduler, workers, 1),
        identity=ident,
        matcher=matcher,
        shape_stage=True,
        progress=progress,
    )
    return Run(driver)


# -- CLI --------------------------------------------------------------------------------
def parse_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--option`` (VALUE parsed as JSON when it can be)."""
    if "=" not in text:
        raise InputError(f"--option expects KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        val = json.loads(v)
    except ValueError:
        val = v
    return k.strip(), val


def add_match_options(p: Any) -> None:
    """``--k``, ``--times`` and ``--option KEY=VALUE`` (batch and bench)."""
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


def add_engine_options(p: Any, *, workers_default: str) -> None:
    """``--workers``, ``--scheduler`` and ``--cache`` (batch and bench)."""
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help=f"worker processes, each with cores/N threads; 1 runs in this process "
        f"(default {workers_default}); with --scheduler local, the Dask workers",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDR",
        default=None,
        help="run on Dask: tcp://HOST:PORT of a scheduler, or 'local' for a LocalCluster "
        '(default: $HKMATCH_SCHEDULER; needs pip install "hkmatch[dask]")',
    )
    p.add_argument(
        "--cache",
        metavar="DIR",
        help="per-shape cache (spectra), shareable between runs (default OUT/cache)",
    )


def match_options_of(args: Any) -> dict[str, Any]:
    """The match options of parsed ``--k``, ``--times`` and ``--option`` arguments."""
    options: dict[str, Any] = dict(parse_option(o) for o in args.option)
    if args.k is not None:
        options["k"] = args.k
    if args.times is not None:
        options["n_times"] = args.times
    return options


def scheduler_of(args: Any) -> str | None:
    """``--scheduler``, else ``$HKMATCH_SCHEDULER``."""
    return args.scheduler or os.environ.get("HKMATCH_SCHEDULER") or None


def add_parser(subparsers: Any) -> Any:
    """Register the ``batch`` sub-command on an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "batch",
        help="match many pairs (all, against a template, or a pairs file), resumably",
        description=(
            "Match every ordered pair of MESH... (files, globs or folders), every mesh "
            "against --template, or the pairs of --pairs, into OUT: maps/<source>__<target>"
            ".npy, results.jsonl (one line per pair), summary.json. Each shape's spectrum is "
            "computed once (OUT/cache). Re-running the same command after an interruption "
            "finishes the remaining pairs; other match options are refused."
        ),
    )
    p.add_argument("meshes", nargs="*", metavar="MESH", help="mesh files, globs or folders")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="results folder")
    p.add_argument("--template", metavar="T", help="match T -> every mesh (a path or a name)")
    p.add_argument("--both", action="store_true", help="with --template: also every mesh -> T")
    p.add_argument(
        "--pairs",
        metavar="PAIRS.tsv",
        help="explicit pairs, source<TAB>target names (the format bench reads); meshes are "
        "looked up among MESH..., else beside the file",
    )
    add_engine_options(p, workers_default="one per core")
    add_match_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: Any) -> int:
    """Run ``hkmatch batch``; exit status 1 when a pair failed."""
    from .groundtruth import _read_pairs

    inputs = list(args.meshes)
    explicit = None
    if args.pairs:
        tsv = Path(args.pairs)
        if not tsv.is_file():
            raise InputError(f"{tsv}: no such file")
        explicit = _read_pairs(tsv)
        if not inputs:
            inputs = [str(tsv.parent)]
    if args.both and not args.template:
        raise InputError("--both needs --template")
    if not inputs and not args.template:
        raise InputError("give the meshes to match (files, globs or folders)")
    meshes = collect_meshes(inputs) if inputs else {}
    if explicit is not None:
        missing = sorted({n for p in explicit for n in p if n not in meshes})
        if missing:
            raise InputError(
                f"{args.pairs}: names meshes that are not among the inputs: {', '.join(missing)}"
            )
        items: list[Any] = [(meshes[s], meshes[t]) for s, t in explicit]
    else:
        items = list(meshes.values())
    job = run(
        items,
        args.out,
        workers=args.workers,
        scheduler=scheduler_of(args),
        template=args.template,
        both=args.both,
        cache=args.cache,
        progress=not args.quiet,
        **match_options_of(args),
    )
    try:
        for _ in job:
            pass
        summ = job.wait()
    except KeyboardInterrupt:
        job.cancel()
        raise
    if not args.quiet:
        print(str(summ), file=sys.stderr)
    if summ.failed:
        for f in summ.failures:
            print(f"hkmatch: failed: {f['source']} -> {f['target']}: {f['error']}", file=sys.stderr)
        print(
            f"hkmatch: error: {summ.failed} of {summ.pairs} pairs failed; see "
            f"{Path(args.out) / 'results.jsonl'}",
            file=sys.stderr,
        )
        return 1
    return 0
