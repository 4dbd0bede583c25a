import functools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

pytest.importorskip("hkmatch._core")

import batch_helpers  # noqa: E402  (tests/ is on sys.path, and so on the workers')
import hkmatch  # noqa: E402
from hkmatch import batch  # noqa: E402
from hkmatch.cli import main  # noqa: E402
from hkmatch.datasets import articulated_figure  # noqa: E402
from hkmatch.shape import InputError  # noqa: E402

K = 30
TESTS = Path(__file__).resolve().parent
NAMES = ("p0", "p1", "p2")
PAIRS = [(s, t) for s in NAMES for t in NAMES if s != t]


def write_off(path, V, F):
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(V, F, process=False).export(str(path), file_type="off")


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    """Three poses of one small articulated figure, and hkmatch.match's map of every pair."""
    d = tmp_path_factory.mktemp("meshes")
    for i, name in enumerate(NAMES):
        write_off(d / f"{name}.off", *articulated_figure(400, pose=i, seed=0))
    expected = {
        (s, t): hkmatch.match(str(d / f"{s}.off"), str(d / f"{t}.off"), k=K).map for s, t in PAIRS
    }
    return d, expected


def records(out):
    text = (out / "results.jsonl").read_text()
    assert text.endswith("\n")
    return [json.loads(x) for x in text.splitlines()]  # every line whole


def check_store(out, expected, pairs=PAIRS):
    """Every pair exactly once, its map whole and equal to hkmatch.match's."""
    rows = [r for r in records(out) if r["status"] == "ok"]
    got = [(r["source"], r["target"]) for r in rows]
    assert sorted(got) == sorted(pairs)
    for r in rows:
        m = np.load(out / r["map"])
        assert m.dtype == np.int64
        np.testing.assert_array_equal(m, expected[(r["source"], r["target"])])
    assert not [f for f in (out / "maps").iterdir() if f.name.startswith(".")]
    return rows


# -- inputs -------------------------------------------------------------------------------
def test_meshes_from_files_globs_and_folders(shapes, tmp_path):
    d, _ = shapes
    got = batch.collect_meshes([d / "p1.off", str(d / "p*.off"), d])
    assert list(got) == ["p1", "p0", "p2"] and got["p0"] == d / "p0.off"
    other = tmp_path / "other" / "p1.off"
    write_off(other, *articulated_figure(200, seed=1))
    with pytest.raises(
        InputError, match=r"two meshes are named 'p1': .*p1\.off and .*other/p1\.off"
    ):
        batch.collect_meshes([d, other])
    with pytest.raises(InputError, match=r"nothing\*\.off: matches no mesh file"):
        batch.collect_meshes([str(tmp_path / "nothing*.off")])
    with pytest.raises(InputError, match=r"missing\.off: no such file"):
        batch.collect_meshes([tmp_path / "missing.off"])


def test_plans():
    m = {n: Path(f"{n}.off") for n in ("a", "b", "c")}
    assert batch.plan_pairs(m) == [
        ("a", "b"),
        ("a", "c"),
        ("b", "a"),
        ("b", "c"),
        ("c", "a"),
        ("c", "b"),
    ]
    assert batch.plan_pairs(m, template="b") == [("b", "a"), ("b", "c")]
    assert batch.plan_pairs(m, template="b", both=True) == [
        ("b", "a"),
        ("b", "c"),
        ("a", "b"),
        ("c", "b"),
    ]
    assert batch.plan_pairs(m, pairs=[("c", "a"), ("c", "a")]) == [("c", "a")]
    with pytest.raises(InputError, match="not among the inputs: x"):
        batch.plan_pairs(m, pairs=[("a", "x")])
    with pytest.raises(InputError, match="template 'z' is not among the meshes"):
        batch.plan_pairs(m, template="z")
    with pytest.raises(InputError, match="unknown match option.*kk"):
        batch.identity_options({"kk": 3})
    # defaults and threads are not part of a run's identity
    assert batch.identity_options({"k": 100, "threads": 2, "n_times": 8}) == {"n_times": 8}


# -- engines give hkmatch.match's maps ------------------------------------------------------
def test_process_pool_api_streams_results_equal_to_match(shapes, tmp_path):
    d, expected = shapes
    out = tmp_path / "out"
    job = batch.run([d], out, workers=2, k=K)
    seen = [(r.source, r.target) for r in job]
    summ = job.wait()
    assert sorted(seen) == sorted(PAIRS)
    assert summ.done == 6 and summ.failed == 0 and summ.matched == 6
    assert summ.engine.startswith("2 worker processes")
    rows = check_store(out, expected)
    # each spectrum computed once, by the shape stage: one cache file per shape
    assert summ.spectra_computed == 3 and summ.spectra_cached == 0
    assert len(list((out / "cache").glob("spectrum-*.npz"))) == 3
    assert all(r["timings"]["spectrum"] < summ.shape_seconds for r in rows)
    assert len({r["worker"]["pid"] for r in rows}) <= 2 and os.getpid() not in {
        r["worker"]["pid"] for r in rows
    }
    assert rows[0]["n_source"] == len(expected[(rows[0]["source"], rows[0]["target"])])
    s = json.loads((out / "summary.json").read_text())
    assert s["done"] == 6 and s["spectra_computed"] == 3 and len(s["shapes"]) == 3
    # a second run into the same folder: nothing to do
    again = batch.run([d], out, workers=2, k=K).wait()
    assert again.matched == 0 and again.resumed == 6 and len(records(out)) == 6
    assert json.loads((out / "summary.json").read_text())["matched"] == 6  # the real run's


def test_local_dask_cluster_gives_the_same_maps(shapes, tmp_path, capsys):
    pytest.importorskip("distributed")
    d, expected = shapes
    out = tmp_path / "out"
    cache = tmp_path / "shared-cache"
    argv = ["batch", str(d), "-o", str(out), "--k", str(K), "--cache", str(cache)]
    assert main([*argv, "--scheduler", "local", "--workers", "2", "--quiet"]) == 0
    check_store(out, expected)
    assert len(list(cache.glob("spectrum-*.npz"))) == 3 and not (out / "cache").exists()
    s = json.loads((out / "summary.json").read_text())
    assert s["engine"].startswith("dask tcp://") and s["spectra_computed"] == 3


def test_a_worker_killed_mid_task_on_a_local_cluster(shapes, tmp_path):
    distributed = pytest.importorskip("distributed")
    d, expected = shapes
    marker = tmp_path / "killed"
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        matcher = functools.partial(batch_helpers.die_once, marker=str(marker))
        summ = batch.run([d], tmp_path / "out", client=client, matcher=matcher, k=K).wait()
    pid, s, t = marker.read_text().split()
    assert summ.failed == 0 and summ.done == 6
    rows = check_store(tmp_path / "out", expected)
    assert str(pid) not in {str(r["worker"]["pid"]) for r in rows}  # finished elsewhere


def test_a_pool_worker_killed_mid_task(shapes, tmp_path):
    d, expected = shapes
    marker = tmp_path / "killed"
    matcher = functools.partial(batch_helpers.die_once, marker=str(marker))
    summ = batch.run([d], tmp_path / "out", workers=2, matcher=matcher, k=K).wait()
    assert marker.exists() and summ.failed == 0 and summ.done == 6
    check_store(tmp_path / "out", expected)


# -- resume after a kill ---------------------------------------------------------------------
def test_resume_after_sigkill_of_the_driver(shapes, tmp_path):
    d, expected = shapes
    out, flag = tmp_path / "out", tmp_path / "stalled"
    script = textwrap.dedent(
        f"""
        import functools, sys
        sys.path.insert(0, {str(TESTS)!r})
        import batch_helpers
        from hkmatch import batch
        m = functools.partial(batch_helpers.stall_after, n=2, flag={str(flag)!r})
        batch.run([{str(d)!r}], {str(out)!r}, workers=1, matcher=m, k={K}).wait()
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        while not flag.exists():  # two pairs recorded, the third one running
            assert proc.poll() is None, "the batch ended before it could be killed"
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert len(records(out)) == 2
    # what a kill in the middle of a write would leave: half a line, a half-written map
    with open(out / "results.jsonl", "a") as fh:
        fh.write('{"source": "p2", "target": "p0", "sta')
    (out / "maps" / ".p2__p0.npy.x1y2.tmp").write_bytes(b"\x93NUMPY")
    summ = batch.run([d], out, workers=1, k=K).wait()
    assert summ.resumed == 2 and summ.matched == 4
    rows = check_store(out, expected)
    assert len(rows) == len(records(out)) == 6


# -- failures and identity ---------------------------------------------------------------------
def test_a_corrupt_mesh_fails_its_pair_and_the_rest_complete(shapes, tmp_path, capsys):
    d, expected = shapes
    bad = tmp_path / "bad.off"
    bad.write_text("OFF\n100 50 0\n0 0 0\n1 1 1\n")
    out = tmp_path / "out"
    argv = ["batch", str(d / "p0.off"), str(d / "p1.off"), str(d / "p2.off"), str(bad)]
    assert main([*argv, "--template", "p0", "-o", str(out), "--workers", "1", "--k", str(K)]) == 1
    err = capsys.readouterr().err
    assert "hkmatch: error: 1 of 3 pairs failed" in err
    # the progress (a log here, not a terminal): shapes, then pairs with failures, rate, ETA
    assert "4/4 shapes" in err and "(bad failed)" in err
    assert "3/3 pairs  1 failed" in err and "pairs/min" in err and "ETA" in err
    rows = records(out)
    errors = [r for r in rows if r["status"] == "error"]
    assert len(rows) == 3 and len(errors) == 1
    assert (errors[0]["source"], errors[0]["target"]) == ("p0", "bad")
    assert str(bad) in errors[0]["error"] and "truncated" in errors[0]["error"]
    check_store(out, expected, pairs=[("p0", "p1"), ("p0", "p2")])
    assert not (out / "maps" / "p0__bad.npy").exists()


def test_changed_options_are_refused(shapes, tmp_path, capsys):
    d, _ = shapes
    out = tmp_path / "out"
    argv = ["batch", str(d), "--template", "p0", "-o", str(out), "--workers", "1", "--quiet"]
    assert main([*argv, "--k", str(K)]) == 0
    before = (out / "results.jsonl").read_bytes()
    capsys.readouterr()
    assert main([*argv, "--k", str(K + 1)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("hkmatch: error: ")
    assert f"other options (k={K}; now k={K + 1})" in err[0] and str(out) in err[0]
    assert (out / "results.jsonl").read_bytes() == before
    assert main([*argv, "--k", str(K), "--option", "threads=1"]) == 0  # threads: same run
    assert (out / "results.jsonl").read_bytes() == before


def test_without_dask_the_default_engine_runs_and_scheduler_says_how_to_install(shapes, tmp_path):
    d, _ = shapes
    script = textwrap.dedent(
        f"""
        import sys
        from hkmatch.cli import main
        argv = ["batch", {str(d / "p0.off")!r}, {str(d / "p1.off")!r}, "--k", "{K}", "--quiet"]
        assert main([*argv, "-o", {str(tmp_path / "a")!r}, "--workers", "2"]) == 0
        assert "dask" not in sys.modules and "distributed" not in sys.modules
        sys.modules["distributed"] = None  # as if not installed
        sys.exit(main([*argv, "-o", {str(tmp_path / "b")!r}, "--scheduler", "local"]))
        """
    )
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    assert p.stderr.splitlines() == [
        "hkmatch: error: a Dask scheduler needs dask.distributed, which is not installed: "
        'pip install "hkmatch[dask]"'
    ]
    assert len(records(tmp_path / "a")) == 2


def test_submit_to_a_pool_broken_before_any_result_was_read():
    """A worker died, and the next submit comes before its future's result is read
    (another task finished first): the engine replaces the pool instead of raising."""
    eng = batch._Futures(1, processes=True)
    try:
        lost = eng.submit(batch_helpers.exit_now, key="crash")
        import concurrent.futures as cf

        cf.wait([lost], timeout=120)
        assert lost.done()
        fut = eng.submit(batch_helpers.add, 2, 3, key="next")
        assert eng.result(fut) == 5
        with pytest.raises(batch._Lost):
            eng.result(lost)
        assert eng.generation == 2
    finally:
        eng.close(cancel=True)


def test_the_shape_stage_computes_the_refinements_spectrum(shapes, tmp_path):
    """With refine_k the per-shape stage solves for refine_k pairs (capped below the
    vertex count), so the pairs find every spectrum they need in the cache."""
    d, _ = shapes
    assert batch._spectrum_k({"k": K}) == (K, K)
    assert batch._spectrum_k({"k": K, "refine_k": 45}) == (K, 45)
    assert batch._spectrum_k({"k": K, "refine_k": 45, "refine": False}) == (K, K)
    cache = tmp_path / "cache"
    got = batch._shape_task("p0", str(d / "p0.off"), str(cache), K, 45)
    assert "error" not in got and got["computed"] is True
    n = got["n_vertices"]
    sh = hkmatch.Shape.load(d / "p0.off", cache_dir=cache)
    assert got["cache_file"] == f"spectrum-{sh._cache_key(45)}.npz"
    assert (cache / got["cache_file"]).exists()
    # more than the shape has: capped like the refinement's schedule
    got = batch._shape_task("p0", str(d / "p0.off"), str(cache), K, 10 * n)
    assert got["cache_file"] == f"spectrum-{sh._cache_key(n - 1)}.npz"
