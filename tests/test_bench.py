import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import hkmatch.bench as bench
import numpy as np
import pytest
import trimesh
from hkmatch.groundtruth import load_benchmark
from hkmatch.shape import InputError
from scipy.spatial import cKDTree

DATA = Path(
    os.environ.get("HKMATCH_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)


@dataclass(frozen=True)
class FakeMatch:
    map: np.ndarray
    landmarks: np.ndarray = field(default_factory=lambda: np.array([[0, 0]], dtype=np.int64))
    energy: float = 1.0
    runner_up_ratio: float = 1.5
    orientation: float = 0.9
    timings: dict = field(default_factory=lambda: {"search": 0.01})
    params: dict = field(default_factory=lambda: {"k": 10})


class Matcher:
    """Stand-in for hkmatch.match: maps by nearest position (exact for shared meshes)."""

    def __init__(self, mirror_pairs=()):
        self.calls = []
        self.mirror_pairs = set(mirror_pairs)

    def __call__(self, source, target, **options):
        self.calls.append((source.name, target.name))
        P = source.V.copy()
        if (source.name, target.name) in self.mirror_pairs:
            P[:, 0] *= -1
        _, idx = cKDTree(target.V).query(P)
        return FakeMatch(map=idx.astype(np.int64))


def write_off(path, V, F):
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(V, F, process=False).export(str(path), file_type="off")


def ellipsoid(scale=(1.0, 1.6, 0.8), subdivisions=2):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices) * np.asarray(scale), np.asarray(m.faces)


def shared_dataset(root, pairs=(("a0", "a1"), ("a1", "a2"), ("a2", "a0")), name="scape"):
    d = root / name
    V, F = ellipsoid()
    for i, sx in enumerate([1.0, 1.05, 0.95]):
        write_off(d / "meshes" / f"a{i}.off", V * [sx, 1, 1], F)
    (d / "pairs.tsv").write_text("source\ttarget\n" + "".join(f"{a}\t{b}\n" for a, b in pairs))
    # feature points with a mirror: vertices at +x and -x, one on the plane
    _, idx = cKDTree(V).query([[1, 0.3, 0.2], [-1, 0.3, 0.2], [0, 1.6, 0]])
    (d / "corrs").mkdir()
    (d / "corrs" / "a.pid").write_text("".join(f"{i} 0 0 0\n" for i in idx))
    (d / "corrs" / "a.info").write_text("0: right\n1: left\n2: top\n")
    (d / "corrs" / "a.sym.info").write_text("0 1\n\n2\n")
    return d


def vts_dataset(root, n_rows=(40, 40, 40)):
    d = root / "remeshed"
    V, F = ellipsoid()
    rng = np.random.default_rng(0)
    rows = rng.choice(len(V), 40, replace=False)
    for i in range(3):
        write_off(d / "meshes" / f"b{i}.off", V, F)
        (d / "corres").mkdir(exist_ok=True)
        (d / "corres" / f"b{i}.vts").write_text("".join(f"{r + 1}\n" for r in rows[: n_rows[i]]))
    (d / "pairs.tsv").write_text("b0\tb1\nb1\tb2\n")
    return d


def lines(out):
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


def test_run_benchmark_writes_results_summary_and_curve(tmp_path):
    d = shared_dataset(tmp_path)
    ref = tmp_path / "ref.tsv"
    ref.write_text(
        "set\tsource\ttarget\tmethod\tmean_error\tfrac_below_0.25\tn_samples\ttime_field\n"
        "SCAPE\ta0\ta1\tBIM\t0.05\t0.97\t1024\t1\n"
        "SCAPE\ta1\ta2\tBIM\t0.07\t0.93\t1024\t1\n"
        "SCAPE\ta1\ta2\tHKM-1\t0.3\t0.5\t1024\t1\n"
        "TOSCA\ta0\ta1\tBIM\t0.9\t0.1\t1024\t1\n"
    )
    m = Matcher(mirror_pairs={("a2", "a0")})
    out = tmp_path / "out"
    rows = bench.run_benchmark(d, out, reference=ref, matcher=m, progress=False, n_samples=64)
    assert len(m.calls) == 3 and [(r["source"], r["target"]) for r in rows] == m.calls
    got = lines(out)
    assert len(got) == 3
    r0 = got[0]
    for key in (
        "source target dataset n_points mean median frac_below sym_mean flipped landmarks "
        "energy runner_up_ratio orientation agreement judged timings seconds"
    ).split():
        assert key in r0
    assert r0["agreement"] is None  # the stand-in has no two-way check
    assert r0["dataset"] == "scape" and r0["n_points"] == 64 and r0["mean"] < 0.05
    assert not r0["flipped"] and got[2]["flipped"] and got[2]["mean"] > 0.1
    assert {"load", "match", "evaluate", "search"} <= set(r0["timings"])
    summary = (out / "summary.md").read_text()
    assert "hkmatch" in summary and "BIM (published) | 2 | 0.060" in summary
    assert "| from | two-way agreement | s |" in summary
    assert "HKM-1 (published) | 1 | 0.300" in summary
    assert (out / "curve.png").stat().st_size > 1000


def test_resume_skips_done_pairs_and_repairs_a_truncated_line(tmp_path):
    d = shared_dataset(tmp_path)
    out = tmp_path / "out"
    m = Matcher()
    bench.run_benchmark(d, out, limit=2, matcher=m, progress=False, n_samples=32)
    assert len(m.calls) == 2
    m2 = Matcher()
    rows = bench.run_benchmark(d, out, matcher=m2, progress=False, n_samples=32)
    assert m2.calls == [("a2", "a0")] and len(rows) == 3
    # an interrupted write leaves half a line: it is dropped and that pair is redone
    text = (out / "results.jsonl").read_text()
    (out / "results.jsonl").write_text(text[: len(text) - 40])
    m3 = Matcher()
    rows = bench.run_benchmark(d, out, matcher=m3, progress=False, n_samples=32)
    assert m3.calls == [("a2", "a0")]
    got = lines(out)
    assert len(got) == 3 and (out / "results.jsonl").read_text().endswith("\n")
    m4 = Matcher()
    bench.run_benchmark(d, out, matcher=m4, progress=False, n_samples=32)
    assert m4.calls == []


def test_jobs_gives_the_same_results(tmp_path):
    d = shared_dataset(tmp_path)
    r1 = bench.run_benchmark(d, tmp_path / "o1", matcher=Matcher(), progress=False, n_samples=32)
    m = Matcher()
    r2 = bench.run_benchmark(d, tmp_path / "o2", jobs=3, matcher=m, progress=False, n_samples=32)
    assert sorted(m.calls) == sorted((r["source"], r["target"]) for r in r1)
    assert [r["mean"] for r in r1] == [r["mean"] for r in r2]
    assert len(lines(tmp_path / "o2")) == 3


def test_progress_bar_on_stderr(tmp_path, capsys):
    d = shared_dataset(tmp_path)
    bench.run_benchmark(d, tmp_path / "o", matcher=Matcher(), n_samples=32)
    err = capsys.readouterr().err
    assert "3/3 pairs" in err and "mean error" in err and "ETA" in err


def test_vts_dataset(tmp_path):
    d = vts_dataset(tmp_path)
    b = load_benchmark(d)
    assert b.layout == "vts"
    gt = b.ground_truth("b0", "b1", n_source=162, n_target=162)
    assert gt.source_ids.size == 40 and gt.sym_target_ids is None
    rows = bench.run_benchmark(d, tmp_path / "o", matcher=Matcher(), progress=False)
    assert rows[0]["n_points"] == 40 and rows[0]["mean"] == 0 and rows[0]["sym_mean"] is None


# -- bad input ---------------------------------------------------------------------------
def test_missing_pairs_tsv(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="pairs.tsv"):
        bench.run_benchmark(tmp_path / "empty", tmp_path / "o", matcher=Matcher(), progress=False)


def test_missing_mesh(tmp_path):
    d = shared_dataset(tmp_path, pairs=(("a0", "a1"), ("a1", "nope")))
    with pytest.raises(InputError, match=r"nope.*nope\.off"):
        bench.run_benchmark(d, tmp_path / "o", matcher=Matcher(), progress=False)


def test_out_of_range_ids_stop_with_finished_pairs_kept(tmp_path):
    d = vts_dataset(tmp_path)
    (d / "corres" / "b2.vts").write_text("1\n" * 39 + "9999\n")
    m = Matcher()
    with pytest.raises(InputError, match=r"b2\.vts.*9999"):
        bench.run_benchmark(d, tmp_path / "o", matcher=m, progress=False)
    got = lines(tmp_path / "o")
    assert [(r["source"], r["target"]) for r in got] == [("b0", "b1")]


def test_out_of_range_pid(tmp_path):
    d = shared_dataset(tmp_path)
    (d / "corrs" / "a.pid").write_text("1 0 0 0\n5000 0 0 0\n3 0 0 0\n")
    with pytest.raises(InputError, match=r"a\.pid"):
        bench.run_benchmark(d, tmp_path / "o", matcher=Matcher(), progress=False)


def test_vts_row_count_mismatch(tmp_path):
    d = vts_dataset(tmp_path, n_rows=(40, 40, 30))
    with pytest.raises(InputError, match=r"b2\.vts.*30 rows"):
        bench.run_benchmark(d, tmp_path / "o", matcher=Matcher(), progress=False, jobs=2)
    assert len(lines(tmp_path / "o")) == 1


def test_cli_parser(tmp_path, monkeypatch):
    d = shared_dataset(tmp_path)
    m = Matcher()
    monkeypatch.setattr(bench, "_default_matcher", lambda: m)
    parser = argparse.ArgumentParser(prog="hkmatch")
    sub = parser.add_subparsers(dest="command")
    bench.add_parser(sub)
    args = parser.parse_args(
        ["bench", str(d), "-o", str(tmp_path / "o"), "--limit", "1", "--k", "12", "--quiet"]
        + ["--times", "5", "--option", "seed=3", "--samples", "16"]
    )
    assert args.func(args) == 0
    assert m.calls == [("a0", "a1")]
    assert lines(tmp_path / "o")[0]["n_points"] == 16


def figure_dataset(root, pairs="s\tt\n"):
    """Two poses s, t of the small articulated figure (exact ground truth)."""
    from hkmatch.datasets import articulated_pair

    pair = articulated_pair(400, seed=1, permute=False)
    d = root / "fig"
    write_off(d / "meshes" / "s.off", pair.source_V, pair.source_F)
    write_off(d / "meshes" / "t.off", pair.target_V, pair.target_F)
    (d / "pairs.tsv").write_text(pairs)
    return d


def test_real_matcher_on_a_tiny_dataset(tmp_path):
    pytest.importorskip("hkmatch._core")
    d = figure_dataset(tmp_path)
    rows = bench.run_benchmark(d, tmp_path / "o", progress=False, match_options={"k": 30})
    assert rows[0]["n_points"] > 0 and rows[0]["mean"] is not None
    assert len(rows[0]["landmarks"]) >= 1


@pytest.mark.data
@pytest.mark.skipif(not (DATA / "scape").is_dir(), reason="benchmark data absent")
def test_real_scape_pair_ground_truth(tmp_path):
    m = Matcher()  # nearest position is not the truth across poses; use the truth itself

    def truth_matcher(source, target, **_):
        m.calls.append((source.name, target.name))
        return FakeMatch(map=np.arange(source.n_vertices))

    rows = bench.run_benchmark(
        DATA / "scape", tmp_path / "o", limit=1, matcher=truth_matcher, progress=False
    )
    r = rows[0]
    assert r["n_points"] == 1024 and r["mean"] == 0 and r["sym_mean"] > 0.1 and not r["flipped"]


# -- pictures of the worst pairs, options of a results folder -------------------------------
def test_pictures_of_the_worst_pairs(tmp_path):
    import matplotlib.image as mpimg

    d = shared_dataset(tmp_path)
    out = tmp_path / "out"
    rows = bench.run_benchmark(
        d,
        out,
        matcher=Matcher(mirror_pairs={("a2", "a0")}),
        progress=False,
        n_samples=64,
        pictures=2,
    )
    worst = sorted(rows, key=lambda r: -r["mean"])[:2]
    assert worst[0]["source"] == "a2"  # the mirrored pair is the worst
    got = sorted(p.name for p in (out / "pairs").iterdir())
    assert got == sorted(f"{r['source']}__{r['target']}.png" for r in worst)
    img = mpimg.imread(str(out / "pairs" / "a2__a0.png"))
    assert img.shape[:2] == (1000 + 26, 1550) and np.ptp(img[..., :3]) > 0.5
    # the store of hkmatch batch: the map in maps/, the evaluated points and errors in errors/
    assert np.load(out / "maps" / "a0__a1.npy").shape == (162,)
    with np.load(out / "errors" / "a0__a1.npz") as z:
        assert z["points"].shape == z["errors"].shape == (64,)
    # fewer pictures on a re-run: the surplus one goes
    bench.run_benchmark(d, out, matcher=Matcher(), progress=False, n_samples=64, pictures=1)
    assert [p.name for p in (out / "pairs").iterdir()] == ["a2__a0.png"]


def test_resume_with_other_options_is_refused(tmp_path):
    d = shared_dataset(tmp_path)
    out = tmp_path / "out"
    m = Matcher()
    bench.run_benchmark(
        d,
        out,
        limit=1,
        matcher=m,
        progress=False,
        n_samples=64,
        match_options={"k": 30},
        pictures=0,
    )
    before = (out / "results.jsonl").read_bytes()
    for opts, samples, pattern in [
        ({"k": 40}, 64, r"k=30, samples=64; now k=40, samples=64"),
        ({}, 64, r"now samples=64"),
        ({"k": 30}, 128, r"now k=30, samples=128"),
    ]:
        with pytest.raises(InputError, match=pattern) as exc:
            bench.run_benchmark(
                d, out, matcher=m, progress=False, n_samples=samples, match_options=opts, pictures=0
            )
        assert str(out) in str(exc.value) and "\n" not in str(exc.value)
    assert (out / "results.jsonl").read_bytes() == before and len(m.calls) == 1
    # the same options resume
    bench.run_benchmark(
        d, out, matcher=m, progress=False, n_samples=64, match_options={"k": 30}, pictures=0
    )
    assert len(m.calls) == 3


def test_resume_of_a_folder_from_before_options_json(tmp_path):
    d = shared_dataset(tmp_path)
    out = tmp_path / "out"

    def matcher(source, target, **options):
        r = Matcher()(source, target)
        return FakeMatch(map=r.map, params={"k": options.get("k", 100)})

    bench.run_benchmark(
        d,
        out,
        limit=1,
        matcher=matcher,
        progress=False,
        n_samples=64,
        match_options={"k": 30},
        pictures=0,
    )
    (out / "options.json").unlink()
    with pytest.raises(InputError, match=r"other options \(k=30; now k=40"):
        bench.run_benchmark(
            d,
            out,
            matcher=matcher,
            progress=False,
            n_samples=64,
            match_options={"k": 40},
            pictures=0,
        )
    rows = bench.run_benchmark(
        d, out, matcher=matcher, progress=False, n_samples=64, match_options={"k": 30}, pictures=0
    )
    assert len(rows) == 3 and (out / "options.json").exists()


def test_cli_refuses_other_options_in_one_line(tmp_path, monkeypatch, capsys):
    from hkmatch.cli import main

    d = shared_dataset(tmp_path)
    monkeypatch.setattr(bench, "_default_matcher", lambda: Matcher())
    out = tmp_path / "o"
    argv = ["bench", str(d), "-o", str(out), "--limit", "1", "--quiet", "--samples", "16"]
    assert main([*argv, "--k", "12"]) == 0
    assert main([*argv, "--k", "13"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("hkmatch: error: ") and "k=12" in err[0]


def test_bench_runs_on_a_local_dask_cluster(tmp_path):
    """One loop: bench is batch plus scoring, on any engine (scored on the worker)."""
    pytest.importorskip("hkmatch._core")
    pytest.importorskip("distributed")
    import hkmatch

    d = figure_dataset(tmp_path, pairs="s\tt\nt\ts\n")
    out = tmp_path / "o"
    rows = bench.run_benchmark(
        d, out, progress=False, match_options={"k": 30}, scheduler="local", workers=2, pictures=0
    )
    assert [(r["source"], r["target"]) for r in rows] == [("s", "t"), ("t", "s")]
    assert all(r["status"] == "ok" and r["n_points"] > 0 and r["mean"] is not None for r in rows)
    expected = hkmatch.match(str(d / "meshes" / "s.off"), str(d / "meshes" / "t.off"), k=30).map
    np.testing.assert_array_equal(np.load(out / "maps" / "s__t.npy"), expected)
    with np.load(out / "errors" / "s__t.npz") as z:
        assert z["errors"].shape == (rows[0]["n_points"],)
    assert json.loads((out / "summary.json").read_text())["engine"].startswith("dask")
