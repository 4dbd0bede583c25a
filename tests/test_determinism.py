"""Determinism: the same inputs give byte-identical maps for any thread count and
across runs (fresh shapes, and a separate process through the CLI)."""

from __future__ import annotations

import os
import subprocess
import sys

import hkmatch
import numpy as np
import pytest
import trimesh
from conftest import K_FIGURE
from hkmatch.datasets import articulated_pair

N_DET = 1200


@pytest.fixture(scope="module")
def pair():
    return articulated_pair(N_DET, seed=3)


def _match(pair, threads):
    # fresh shapes every time: the spectra are recomputed, nothing is shared
    s = hkmatch.Shape(*pair.source, name="source")
    t = hkmatch.Shape(*pair.target, name="target")
    return hkmatch.match(s, t, k=K_FIGURE, threads=threads)


def _same(a, b):
    assert a.map.tobytes() == b.map.tobytes()
    assert a.distance.tobytes() == b.distance.tobytes()
    assert a.landmarks.tobytes() == b.landmarks.tobytes()
    assert a.energy == b.energy and a.orientation == b.orientation


def test_threads_and_runs_give_identical_maps(pair):
    one = _match(pair, 1)
    _same(one, _match(pair, 2))
    _same(one, _match(pair, 1))  # a second run
    # a sane map, so that the comparison is not between two degenerate answers
    assert np.mean(one.map == pair.truth) > 0.9


def test_identical_map_in_another_process(pair, tmp_path):
    src, tgt, out = tmp_path / "s.ply", tmp_path / "t.ply", tmp_path / "map.npy"
    trimesh.Trimesh(*pair.source, process=False).export(str(src), encoding="binary")
    trimesh.Trimesh(*pair.target, process=False).export(str(tgt), encoding="binary")
    env = {**os.environ, "RAYON_NUM_THREADS": "2"}
    env.pop("HKMATCH_CACHE", None)
    argv = ["match", str(src), str(tgt), "-o", str(out), "--k", str(K_FIGURE)]
    subprocess.run(
        [sys.executable, "-m", "hkmatch.cli", *argv, "--threads", "2", "--quiet"],
        check=True,
        env=env,
        capture_output=True,
        timeout=300,
    )
    here = hkmatch.match(hkmatch.Shape.load(src), hkmatch.Shape.load(tgt), k=K_FIGURE, threads=1)
    assert np.load(out).tobytes() == here.map.tobytes()


@pytest.mark.data
def test_real_pair_threads_give_identical_maps(data_dir):
    meshes = data_dir / "tosca_r" / "meshes"
    if not (meshes / "cat0.off").is_file():
        pytest.skip(f"tosca_r not in {data_dir}")
    s, t = (hkmatch.Shape.load(meshes / f"cat{i}.off") for i in (0, 1))
    one = hkmatch.match(s, t, threads=1)
    two = hkmatch.match(s, t, threads=2)  # (spectra cached in the shapes: same input)
    _same(one, two)
    s2, t2 = (hkmatch.Shape.load(meshes / f"cat{i}.off") for i in (0, 1))
    _same(one, hkmatch.match(s2, t2, threads=2))
