"""The ``hkmatch`` command line, in-process through ``hkmatch.cli.main`` and as a console script."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import hkmatch
import numpy as np
import pytest
import trimesh
from conftest import permuted_copy
from hkmatch.cli import main
from hkmatch.datasets import articulated_pair

N_CLI = 800
K_CLI = "30"


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """OFF files of a small articulated figure, its permuted copy and the mirror shape."""
    d = tmp_path_factory.mktemp("cli-meshes")
    pair = articulated_pair(N_CLI, seed=0)
    V, F = pair.source
    V2, F2, truth = permuted_copy(V, F, seed=3)
    trimesh.Trimesh(V, F, process=False).export(str(d / "src.off"))
    trimesh.Trimesh(V2, F2, process=False).export(str(d / "tgt.off"))
    (d / "garbage.off").write_text("this is not a mesh\n")
    return {
        "src": d / "src.off",
        "tgt": d / "tgt.off",
        "garbage": d / "garbage.off",
        "truth": truth,
        "n": len(V),
        "dir": d,
    }


@pytest.fixture(autouse=True)
def _spectrum_cache(tmp_path_factory, monkeypatch):
    # every CLI call builds its shapes afresh; a shared disk cache keeps them cheap
    monkeypatch.setenv("HKMATCH_CACHE", str(tmp_path_factory.getbasetemp() / "cli-cache"))


def run(argv):
    """``main(argv)`` → exit status, also for argparse's SystemExit."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return int(exc.code or 0)


def test_match_writes_one_id_per_line(meshes, tmp_path, capsys):
    out = tmp_path / "map.txt"
    assert run(["match", meshes["src"], meshes["tgt"], "-o", out, "--k", K_CLI, "--quiet"]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == meshes["n"]
    ids = np.array([int(x) for x in lines])
    assert ids.min() >= 0 and ids.max() < meshes["n"]
    assert np.mean(ids == meshes["truth"]) >= 0.99
    assert out.read_text().endswith("\n")
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""  # --quiet: no progress, no summary
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.txt"]


def test_match_refine_k_reaches_the_pipeline(meshes, tmp_path, monkeypatch):
    from hkmatch import matching

    seen = []
    final = matching._final_refinement

    def spy(src, tgt, initial, opt, trusted, term=None):
        seen.append(opt.refine_schedule(src, tgt))
        return final(src, tgt, initial, opt, trusted, term)

    monkeypatch.setattr(matching, "_final_refinement", spy)
    out, rep = tmp_path / "map.npy", tmp_path / "report.json"
    argv = ["match", meshes["src"], meshes["tgt"], "-o", out, "--k", K_CLI, "--refine-k", "45"]
    assert run([*argv, "--json", rep, "--quiet"]) == 0
    assert seen and seen[0] == (45, 6, 1)  # from k // 5 in steps of k // 50 up to 45
    assert json.loads(rep.read_text())["params"]["refine_k"] == 45
    assert np.mean(np.load(out) == meshes["truth"]) >= 0.99


def test_match_npy_and_json(meshes, tmp_path, capsys):
    out = tmp_path / "map.npy"
    rep = tmp_path / "report.json"
    argv = [
        "match",
        meshes["src"],
        meshes["tgt"],
        "-o",
        out,
        "--k",
        K_CLI,
        "--times",
        "8",
        "--json",
        rep,
        "--threads",
        "1",
    ]
    assert run(argv) == 0
    m = np.load(out)
    assert m.dtype == np.int64 and m.shape == (meshes["n"],)
    assert np.mean(m == meshes["truth"]) >= 0.99
    r = json.loads(rep.read_text())
    for key in ("landmarks", "energy", "runner_up_ratio", "timings", "params", "versions"):
        assert key in r, key
    assert isinstance(r["landmarks"], list) and all(len(pq) == 2 for pq in r["landmarks"])
    # NaN (no clearly different alternative, as for this exact copy on some CPUs' BLAS)
    # is written as null; a ratio is >= 1 by definition
    assert r["energy"] >= 0
    assert r["runner_up_ratio"] is None or r["runner_up_ratio"] >= 1
    # the two runs of step 9 agree on this exact copy
    assert 0.8 <= r["agreement"] <= 1 and r["judged"] is False
    assert r["params"]["k"] == int(K_CLI) and r["params"]["n_times"] == 8
    assert "total" in r["timings"]
    assert r["versions"]["hkmatch"] == hkmatch.__version__
    assert {"numpy", "scipy", "trimesh", "python"} <= set(r["versions"])
    assert len(r["times"]) == 8
    err = capsys.readouterr().err
    assert f"wrote {out}" in err  # the summary when not --quiet


def test_match_with_landmarks(meshes, tmp_path):
    truth = meshes["truth"]
    out = tmp_path / "map.npy"
    rep = tmp_path / "r.json"
    p1, p2 = 10, 500
    argv = [
        "match",
        meshes["src"],
        meshes["tgt"],
        "-o",
        out,
        "--k",
        K_CLI,
        "--quiet",
        "--landmark",
        f"{p1}:{truth[p1]}",
        "--landmark",
        f"{p2}:{truth[p2]}",
        "--json",
        rep,
    ]
    assert run(argv) == 0
    r = json.loads(rep.read_text())
    assert r["landmarks"] == [[p1, int(truth[p1])], [p2, int(truth[p2])]]
    assert r["params"]["landmarks_given"] is True
    assert r["runner_up_ratio"] is None  # no search, no runner-up
    assert np.mean(np.load(out) == truth) >= 0.99


def test_symmetry(mirror_shape, tmp_path):
    path = tmp_path / "mirror.ply"
    trimesh.Trimesh(mirror_shape.V, mirror_shape.F, process=False).export(str(path))
    out = tmp_path / "sym.txt"
    rep = tmp_path / "sym.json"
    assert run(["symmetry", path, "-o", out, "--k", "30", "--quiet", "--json", rep]) == 0
    ids = np.loadtxt(out, dtype=np.int64)
    expected = hkmatch.symmetry(mirror_shape, k=30).map
    np.testing.assert_array_equal(ids, expected)
    assert np.mean(ids == np.arange(len(ids))) < 0.2
    r = json.loads(rep.read_text())
    assert r["shape"] == str(path) and r["orientation"] < 0


def test_demo_prints_fractions(capsys):
    assert run(["demo", "--n-vertices", "600", "--k", K_CLI, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "exact vertex" in out
    assert "geodesic error<=0.01" in out and "geodesic error<=0.05" in out
    assert "timings (s):" in out
    agree = [ln for ln in out.splitlines() if "two-way agreement" in ln]
    assert len(agree) == 1 and 0.8 <= float(agree[0].split()[-1]) <= 1
    fractions = [
        float(line.split()[-1].rstrip("%"))
        for line in out.splitlines()
        if "exact vertex" in line or "geodesic error<=" in line
    ]
    assert len(fractions) == 3 and all(0 <= f <= 100 for f in fractions)
    assert fractions[2] >= 50  # the demo works: most vertices within 0.05


def _bad_cases(meshes):
    src, tgt, n = meshes["src"], meshes["tgt"], meshes["n"]
    missing = meshes["dir"] / "missing.off"
    return {
        "missing file": (["match", missing, tgt], r"missing\.off"),
        "not a mesh": (["match", src, meshes["garbage"]], r"garbage\.off"),
        "txt suffix": (["match", src, meshes["dir"] / "x.txt"], r"x\.txt"),
        "landmark syntax": (["match", src, tgt, "--landmark", "3-4"], r"--landmark"),
        "landmark not int": (["match", src, tgt, "--landmark", "a:b"], r"--landmark"),
        "landmark range": (["match", src, tgt, "--landmark", f"0:{n + 7}"], rf"{n + 7}"),
        "landmark negative": (["match", src, tgt, "--landmark=-1:0"], r"vertex id -1"),
        "k too large": (["match", src, tgt, "--k", str(n + 1)], r"`k`"),
        "refine-k below k": (
            ["match", src, tgt, "--k", K_CLI, "--refine-k", "10"],
            rf"`refine_k` \(10\) must not be smaller than `k` \({K_CLI}\)",
        ),
        "symmetry missing": (["symmetry", missing], r"missing\.off"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing file",
        "not a mesh",
        "txt suffix",
        "landmark syntax",
        "landmark not int",
        "landmark range",
        "landmark negative",
        "k too large",
        "refine-k below k",
        "symmetry missing",
    ],
)
@pytest.mark.parametrize("suffix", [".txt", ".npy"])
def test_bad_input_exits_2_with_one_line(meshes, tmp_path, capsys, case, suffix):
    (meshes["dir"] / "x.txt").write_text("hello\n")
    argv, pattern = _bad_cases(meshes)[case]
    outdir = tmp_path / "out"
    outdir.mkdir()
    out = outdir / f"map{suffix}"
    rep = outdir / "report.json"
    extra = ["--json", rep] if argv[0] == "match" else []
    code = run(
        [*argv, "-o", out, "--k", K_CLI, *extra]
        if "--k" not in argv
        else [*argv, "-o", out, *extra]
    )
    cap = capsys.readouterr()
    assert code == 2
    lines = cap.err.splitlines()
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("hkmatch: error:")
    assert "Traceback" not in cap.err
    import re

    assert re.search(pattern, lines[0]), lines[0]
    assert not out.exists() and not rep.exists()
    assert list(outdir.iterdir()) == []  # no temporary files either


def test_output_folder_missing(meshes, tmp_path, capsys):
    out = tmp_path / "no" / "such" / "dir" / "map.txt"
    code = run(["match", meshes["src"], meshes["tgt"], "-o", out, "--k", K_CLI, "--quiet"])
    cap = capsys.readouterr()
    assert code == 2
    assert cap.err.startswith("hkmatch: error:") and len(cap.err.splitlines()) == 1
    assert not (tmp_path / "no").exists()


def test_console_script(meshes, tmp_path):
    exe = shutil.which("hkmatch") or os.path.join(os.path.dirname(sys.executable), "hkmatch")
    if not os.path.exists(exe):
        pytest.fail("the `hkmatch` console script is not installed next to this Python")
    outdir = tmp_path / "out"
    outdir.mkdir()
    out = outdir / "map.txt"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    bad = subprocess.run(
        [exe, "match", str(meshes["dir"] / "missing.off"), str(meshes["tgt"]), "-o", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert bad.returncode == 2
    assert bad.stdout == ""
    assert bad.stderr.startswith("hkmatch: error:") and len(bad.stderr.splitlines()) == 1
    assert "Traceback" not in bad.stderr and "missing.off" in bad.stderr
    assert list(outdir.iterdir()) == []
    good = subprocess.run(
        [
            exe,
            "match",
            str(meshes["src"]),
            str(meshes["tgt"]),
            "-o",
            str(out),
            "--k",
            K_CLI,
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert good.returncode == 0, good.stderr
    assert good.stderr == "" and good.stdout == ""
    assert len(out.read_text().splitlines()) == meshes["n"]
    version = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and hkmatch.__version__ in version.stdout
