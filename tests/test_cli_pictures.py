"""Drawing commands of the CLI: match --png, show, demo --png, bench pictures; headless."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np
import pytest
import trimesh
from conftest import permuted_copy
from hkmatch.cli import main
from hkmatch.datasets import articulated_pair

K = "30"


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("pic-meshes")
    pair = articulated_pair(800, seed=0)
    V, F = pair.source
    V2, F2, truth = permuted_copy(V, F, seed=3)
    trimesh.Trimesh(V, F, process=False).export(str(d / "src.off"))
    trimesh.Trimesh(V2, F2, process=False).export(str(d / "tgt.off"))
    np.savetxt(d / "truth.txt", truth, fmt="%d")
    np.save(d / "truth.npy", truth)
    return {"src": d / "src.off", "tgt": d / "tgt.off", "truth": truth, "n": len(V), "dir": d}


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HKMATCH_CACHE", str(tmp_path_factory.getbasetemp() / "pic-cache"))


def run(argv):
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return int(exc.code or 0)


def image(path):
    return np.asarray(mpimg.imread(str(path))[..., :3], dtype=np.float64)


def non_blank(img):
    return np.mean(np.any(img < 0.97, axis=-1)) > 0.03 and np.ptp(img) > 0.5


def one_error_line(capsys, pattern):
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hkmatch: error:"), err
    assert "Traceback" not in err and re.search(pattern, lines[0]), lines[0]


def test_match_png(meshes, tmp_path, capsys):
    out, pic = tmp_path / "map.txt", tmp_path / "pic.png"
    argv = ["match", meshes["src"], meshes["tgt"], "-o", out, "--k", K, "--quiet"]
    assert run([*argv, "--png", pic, "--size", "700x400", "--views", "front"]) == 0
    assert capsys.readouterr().err == ""
    assert len(out.read_text().splitlines()) == meshes["n"]
    img = image(pic)
    assert img.shape == (400, 700, 3) and non_blank(img)
    assert oct(pic.stat().st_mode & 0o777) == "0o644"


@pytest.mark.parametrize(
    "extra, pattern",
    [
        (["--png", "{d}/pic.jpg"], r"pic\.jpg.*PNG"),
        (["--png", "{d}/no/dir/pic.png"], r"does not exist"),
        (["--png", "{d}/pic.png", "--views", "front,sideways"], r"--views"),
        (["--png", "{d}/pic.png", "--size", "big"], r"--size"),
        (["--png", "{d}/pic.png", "--size", "10x10"], r"`size`"),
    ],
)
def test_match_png_bad_input_leaves_no_output(meshes, tmp_path, capsys, extra, pattern):
    out = tmp_path / "map.txt"
    extra = [x.format(d=tmp_path) for x in extra]
    code = run(["match", meshes["src"], meshes["tgt"], "-o", out, "--k", K, "--quiet", *extra])
    assert code == 2
    one_error_line(capsys, pattern)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("suffix", [".txt", ".npy"])
def test_show_draws_a_map_file(meshes, tmp_path, capsys, suffix):
    pic = tmp_path / "show.png"
    mapfile = meshes["dir"] / f"truth{suffix}"
    assert run(["show", meshes["src"], meshes["tgt"], mapfile, "-o", pic, "--quiet"]) == 0
    img = image(pic)
    assert img.shape == (1000, 960, 3) and non_blank(img)
    # the true map of a permuted copy: the target picture looks like the source's
    s, t = img[26:500, :480], img[26:500, 480:]
    assert np.mean(np.abs(s - t)) < 0.003


def _bad_maps(meshes, d):
    n = meshes["n"]
    (d / "short.txt").write_text("0\n1\n")
    (d / "word.txt").write_text("0\n1\nabc\n" + "0\n" * (n - 3))
    (d / "two.txt").write_text("0 1\n" * n)
    (d / "range.txt").write_text("0\n" * (n - 1) + f"{n + 5}\n")
    np.save(d / "float.npy", np.zeros(n))
    (d / "junk.npy").write_text("not numpy")
    return {
        "short.txt": r"short\.txt: has 2 ids but the source has \d+ vertices",
        "word.txt": r"word\.txt:3: not an integer vertex id: 'abc'",
        "two.txt": r"two\.txt:1: expected one vertex id per line",
        "range.txt": rf"range\.txt: id {n + 5} for source vertex {n - 1} is outside -1",
        "float.npy": r"float\.npy: must hold a 1-d integer array",
        "junk.npy": r"junk\.npy: cannot be read",
        "missing.txt": r"missing\.txt: no such file",
    }


def test_show_bad_map_files(meshes, tmp_path, capsys):
    src_dir = tmp_path / "maps"
    src_dir.mkdir()
    outdir = tmp_path / "out"
    outdir.mkdir()
    for name, pattern in _bad_maps(meshes, src_dir).items():
        code = run(["show", meshes["src"], meshes["tgt"], src_dir / name, "-o", outdir / "x.png"])
        assert code == 2, name
        one_error_line(capsys, pattern)
        assert list(outdir.iterdir()) == []


def test_demo_png(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run(["demo", "--n-vertices", "600", "--k", K, "--quiet", "--png"]) == 0
    assert "hkmatch-demo.png" in capsys.readouterr().out
    img = image(tmp_path / "hkmatch-demo.png")
    assert img.shape == (1000 + 26, 1550, 3) and non_blank(img)


def _clean_env(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(
        MPLBACKEND="TkAgg",  # a GUI backend: drawing must not need it
        MPLCONFIGDIR=str(tmp_path / "mplconfig"),
        HOME=str(tmp_path / "home"),
        PYTHONWARNINGS="error",
        HKMATCH_CACHE=str(tmp_path / "cache"),
    )
    return env


def test_every_drawing_command_headless(meshes, tmp_path):
    """`python -m hkmatch` in a fresh process without a display or matplotlib config."""
    (tmp_path / "home").mkdir()
    env = _clean_env(tmp_path)
    exe = [sys.executable, "-m", "hkmatch"]
    ds = tmp_path / "ds"
    (ds / "meshes").mkdir(parents=True)
    for name in ("src", "tgt"):
        (ds / "meshes" / f"{name}.off").write_bytes(meshes[name].read_bytes())
    (ds / "pairs.tsv").write_text("src\tsrc\n")  # shared numbering: truth = identity
    commands = {
        "match.png": [
            "match",
            meshes["src"],
            meshes["tgt"],
            "-o",
            tmp_path / "m.txt",
            "--k",
            K,
            "--png",
            tmp_path / "match.png",
        ],
        "show.png": [
            "show",
            meshes["src"],
            meshes["tgt"],
            meshes["dir"] / "truth.txt",
            "-o",
            tmp_path / "show.png",
        ],
        "demo.png": ["demo", "--n-vertices", "600", "--k", K, "--png", tmp_path / "demo.png"],
        "bench/pairs/src__src.png": [
            "bench",
            ds,
            "-o",
            tmp_path / "bench",
            "--k",
            K,
            "--samples",
            "64",
        ],
    }
    for pic, argv in commands.items():
        r = subprocess.run(
            [*exe, *map(str, argv), "--quiet"],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
            cwd=tmp_path,
        )
        assert r.returncode == 0, (pic, r.stderr)
        assert "Traceback" not in r.stderr and "warning" not in r.stderr.lower(), r.stderr
        assert non_blank(image(tmp_path / pic)), pic
    assert non_blank(image(tmp_path / "bench" / "curve.png"))


def test_without_matplotlib_the_other_outputs_stay(meshes, tmp_path):
    """Should matplotlib be missing, drawing says so in one line; the map is still written."""
    argv = ["match", meshes["src"], meshes["tgt"], "-o", tmp_path / "m.txt", "--k", K]
    argv = [str(a) for a in [*argv, "--quiet", "--png", tmp_path / "p.png"]]
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        f"from hkmatch.cli import main\nsys.exit(main({argv!r}))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "HKMATCH_CACHE": str(tmp_path / "c")},
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hkmatch: warning: --png not drawn")
    assert "pip install matplotlib" in lines[0]
    assert (tmp_path / "m.txt").exists() and not (tmp_path / "p.png").exists()


def test_python_m_hkmatch_and_version():
    import hkmatch

    r = subprocess.run(
        [sys.executable, "-m", "hkmatch", "--version"], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip() == f"hkmatch {hkmatch.__version__}"
    r = subprocess.run(
        [sys.executable, "-m", "hkmatch", "show"], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2 and r.stderr.startswith("hkmatch: error:")
    assert len(r.stderr.splitlines()) == 1


def test_readme_documents_every_json_field(meshes, tmp_path):
    import json
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("### `hkmatch match --json REPORT`", 1)[1].split("\n## ", 1)[0]
    documented = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            documented |= set(re.findall(r"`(\w+)`", line.split("|")[1]))
    rep = tmp_path / "r.json"
    argv = ["match", meshes["src"], meshes["tgt"], "-o", tmp_path / "m.txt", "--k", K]
    assert run([*argv, "--quiet", "--json", rep]) == 0
    assert set(json.loads(rep.read_text())) == documented
