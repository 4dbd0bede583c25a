"""Fuzzing the mesh readers: every mutated file ends in a valid Shape or an InputError
naming the file, within a time limit; the CLI exits 0 or 2 with one stderr line.

The mutations live in ``fuzz_cases.py`` (shared with ``benchmarks/fuzz_readers.py``,
which runs many more cases and prints the counts).
"""

from __future__ import annotations

import random
import re
import struct
import time
import warnings

import hkmatch
import numpy as np
import pytest
from fuzz_cases import FORMATS, MUTATIONS, check_load, make_case, valid_file
from hkmatch import InputError, Shape
from hkmatch.cli import main
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

FUZZ = settings(
    max_examples=60,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_valid_files_load(tmp_path, fmt):
    for i in range(3):
        path = tmp_path / f"m{i}{FORMATS[fmt][0]}"
        path.write_bytes(valid_file(fmt, i))
        assert check_load(path) == "valid"


@pytest.mark.parametrize("fmt", sorted(FORMATS))
@FUZZ
@given(rng=st.randoms(use_true_random=False), mesh=st.integers(0, 2))
def test_fuzzed_file_is_a_shape_or_names_itself(tmp_path, fmt, rng, mesh):
    # 6 formats x 60 cases: each one mutation or a chain of up to three
    data = valid_file(fmt, mesh)
    names = [rng.choice(sorted(MUTATIONS)) for _ in range(rng.choice([1, 1, 2, 3]))]
    for name in names:
        data = MUTATIONS[name](data, rng)
    path = tmp_path / f"case{FORMATS[fmt][0]}"
    path.write_bytes(data)
    assert check_load(path, seconds=10.0) in ("valid", "input-error"), (names, data[:200])


# -- the messages the issue named, and the ones fuzzing made clearer -------------------
def _err(path) -> str:
    with pytest.raises(InputError) as info:
        Shape.load(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    return msg


def test_random_bytes_named_off(tmp_path):
    path = tmp_path / "noise.off"
    rng = np.random.default_rng(0)
    path.write_bytes(rng.integers(0, 256, 3000, dtype=np.uint8).tobytes())
    msg = _err(path)
    assert "charset_normalizer" not in msg
    assert "is a binary file, not a text OFF file" in msg
    # not UTF-8 but without NUL bytes: read as latin-1, then refused by the parser
    path.write_bytes(bytes(rng.integers(128, 256, 3000, dtype=np.uint8)))
    msg = _err(path)
    assert "charset_normalizer" not in msg and "cannot be read as a mesh (OFF: " in msg


def test_latin1_comment_in_off_is_read(tmp_path):
    path = tmp_path / "latin.off"
    path.write_bytes(b"OFF\n# caf\xe9 scan\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n")
    s = Shape.load(path)
    assert (s.n_vertices, s.n_faces) == (4, 2)


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian"])
def test_ply_point_cloud_says_it_has_vertices_but_no_faces(tmp_path, encoding):
    path = tmp_path / "cloud.ply"
    head = (
        f"ply\nformat {encoding} 1.0\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n"
    ).encode()
    pts = np.eye(3, dtype="<f4")
    body = b"".join(b"%g %g %g\n" % tuple(p) for p in pts) if encoding == "ascii" else pts.tobytes()
    path.write_bytes(head + body)
    msg = _err(path)
    assert "has 3 vertices but no faces" in msg and "empty" not in msg


def test_off_with_vertices_and_no_faces(tmp_path):
    path = tmp_path / "pts.off"
    path.write_text("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n")
    assert "has 3 vertices but no faces" in _err(path)


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_empty_files(tmp_path, fmt):
    path = tmp_path / f"empty{FORMATS[fmt][0]}"
    for content in (b"", b"\n\n", b"   "):
        path.write_bytes(content)
        assert "the file is empty" in _err(path)


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"OFF\n2000000000 1 0\n0 0 0\n", r"declares 2000000000 vertices and 1 faces.*at least"),
        (b"OFF\n-5 1 0\n0 0 0\n", r"negative vertex or face count"),
        (b"OFF\n3 99999999999999 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", r"declares 3 vertices"),
    ],
)
def test_absurd_off_counts_are_refused_before_parsing(tmp_path, content, expected):
    path = tmp_path / "big.off"
    path.write_bytes(content)
    t0 = time.perf_counter()
    msg = _err(path)
    assert time.perf_counter() - t0 < 1.0
    assert re.search(expected, msg), msg


@pytest.mark.parametrize("fmt", ["ply-ascii", "ply-binary"])
def test_absurd_ply_counts_are_refused_before_parsing(tmp_path, fmt):
    data = valid_file(fmt, 2).replace(b"element face 80", b"element face 4294967295")
    path = tmp_path / "big.ply"
    path.write_bytes(data)
    t0 = time.perf_counter()
    msg = _err(path)
    assert time.perf_counter() - t0 < 1.0
    assert "4294967295 'face' elements" in msg and "truncated, or a corrupt header" in msg
    path.write_bytes(data.replace(b"element face 4294967295", b"element face -3"))
    assert "negative element count" in _err(path)


@pytest.mark.parametrize("line", [b"property \n", b"property float\n", b"property list int\n"])
def test_malformed_ply_property_lines(tmp_path, line):
    # found by benchmarks/fuzz_readers.py --seed 1 (case 18640): an IndexError before
    data = valid_file("ply-binary", 0).replace(b"property float z\n", line)
    path = tmp_path / "bad.ply"
    path.write_bytes(data)
    assert f"malformed PLY header line {line.decode().strip()!r}" in _err(path)


def test_truncated_and_corrupt_binary_stl(tmp_path):
    data = valid_file("stl-binary", 2)
    path = tmp_path / "t.stl"
    path.write_bytes(data[: len(data) // 2])
    msg = _err(path)
    assert "declares 80 triangles (4084 bytes) but the file has 2042 bytes" in msg
    path.write_bytes(data[:80] + struct.pack("<I", 2**32 - 1) + data[84:])
    assert "declares 4294967295 triangles" in _err(path)
    path.write_bytes(data[:50])
    assert "neither an ASCII STL" in _err(path)


def test_truncated_text_files_say_so(tmp_path):
    data = valid_file("off", 2)
    path = tmp_path / "t.off"
    cut = data.rfind(b"\n3 ", 0, len(data) - 40)
    path.write_bytes(data[:cut])
    msg = _err(path)
    assert "declares 80 faces but only" in msg and "truncated" in msg


def test_huge_coordinates_are_refused(tmp_path):
    path = tmp_path / "huge.off"
    path.write_text("OFF\n3 1 0\n0 0 0\n1e300 0 0\n0 1 0\n3 0 1 2\n")
    msg = _err(path)
    assert "coordinates too large" in msg and "vertex 1" in msg


def test_trimesh_logs_nothing_to_stderr(tmp_path, capfd):
    # trimesh logs parse failures (with a traceback) through `logging`; the CLI must
    # print one line only
    data = valid_file("stl-ascii", 0)
    path = tmp_path / "bad.stl"
    path.write_bytes(data.replace(b"vertex", b"vertex nan x", 1))
    with pytest.raises(InputError):
        Shape.load(path)
    assert capfd.readouterr().err == ""


# -- the command line on fuzzed sources -------------------------------------------------
def test_cli_on_fuzzed_files(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HKMATCH_CACHE", str(tmp_path / "cache"))
    target = tmp_path / "target.off"
    target.write_bytes(valid_file("off", 2))
    outcomes = []
    for seed in range(24):
        fmt, names, data = make_case(random.Random(1000 + seed))
        d = tmp_path / f"c{seed}"
        d.mkdir()
        src = d / f"src{FORMATS[fmt][0]}"
        src.write_bytes(data)
        out = d / "map.txt"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # (valid tiny meshes warn; --quiet hides it)
            code = main(["match", str(src), str(target), "-o", str(out), "--k", "8", "--quiet"])
        cap = capsys.readouterr()
        assert code in (0, 2), (fmt, names, cap.err)
        assert cap.out == ""
        if code == 2:
            lines = cap.err.splitlines()
            assert len(lines) == 1 and lines[0].startswith("hkmatch: error: "), cap.err
            assert sorted(p.name for p in d.iterdir()) == [src.name]  # no partial output
        else:
            assert cap.err == ""
            ids = np.loadtxt(out, dtype=np.int64, ndmin=1)
            assert ids.max() < 42
        outcomes.append(code)
    assert outcomes.count(2) > 0


def test_fuzz_module_reports_other_outcomes(tmp_path, monkeypatch):
    # the harness itself: a reader that raises something else is reported, not hidden
    path = tmp_path / "x.off"
    path.write_bytes(valid_file("off", 0))

    def boom(*args, **kwargs):
        raise RuntimeError("kaputt")

    monkeypatch.setattr(hkmatch.Shape, "load", classmethod(lambda cls, p: boom()))
    assert check_load(path) == "other: RuntimeError: kaputt"
