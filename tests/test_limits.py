"""Resource limits: the eigensolve is refused before it starts when it would not fit in
memory, and an eigensolver failure is retried once with a safer shift, then reported."""

from __future__ import annotations

import hkmatch
import hkmatch.shape as shape_mod
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg as spla
from conftest import icosphere
from hkmatch import InputError, Shape
from hkmatch.cli import main


def _wavy(subdiv: int, seed: int = 0):
    V, F = icosphere(subdiv)
    rng = np.random.default_rng(seed)
    return V * (1 + 0.05 * rng.standard_normal(len(V)))[:, None], F


def test_memory_estimate_matches_the_measured_peaks():
    # measured here (see eigensolve_bytes): 47, 200, 940 MiB at k = 100; 112 MiB at k = 30
    for n, k, mib in [(10242, 100, 47), (40962, 100, 200), (163842, 100, 940), (40962, 30, 112)]:
        est = shape_mod.eigensolve_bytes(n, k) / 2**20
        assert 0.9 * mib < est < 1.3 * mib
    assert shape_mod.eigensolve_bytes(10**6, 100) > shape_mod.eigensolve_bytes(10**6, 50)
    # the library's own reading of /proc/meminfo
    have = shape_mod.available_memory()
    assert have is None or have > 0


def test_eigensolve_that_does_not_fit_is_refused_before_it_starts(monkeypatch):
    s = Shape(*_wavy(4), name="big-sphere")  # 2562 vertices: the sparse path
    need = shape_mod.eigensolve_bytes(s.n_vertices, 100)
    monkeypatch.setattr(shape_mod, "available_memory", lambda: need // 2)

    def no_solve(*args, **kwargs):
        raise AssertionError("the eigensolver was started")

    monkeypatch.setattr(shape_mod.spla, "eigsh", no_solve)
    with pytest.raises(InputError) as info:
        s.spectrum(100)
    msg = str(info.value)
    assert msg.startswith("big-sphere: the eigensolve of 2562 vertices with k=100 needs about ")
    assert " MiB of memory are available; use a smaller `k` (k=" in msg
    fits = int(msg.split("(k=")[1].split(" ")[0])
    assert shape_mod.eigensolve_bytes(2562, fits) <= need // 2
    assert shape_mod.eigensolve_bytes(2562, fits + 1) > need // 2
    monkeypatch.setattr(shape_mod, "available_memory", lambda: 1000)
    with pytest.raises(InputError, match=r"even k=2 does not fit: use a coarser mesh"):
        s.spectrum(100)


def test_unknown_available_memory_does_not_block(monkeypatch):
    monkeypatch.setattr(shape_mod, "available_memory", lambda: None)
    s = Shape(*_wavy(4))
    assert s.spectrum(10).k == 10


def test_cli_memory_error_is_one_line_and_no_output(tmp_path, capsys, monkeypatch):
    import trimesh

    monkeypatch.setattr(shape_mod, "available_memory", lambda: 5 * 2**20)
    V, F = _wavy(4)
    src = tmp_path / "s.off"
    trimesh.Trimesh(V, F, process=False).export(str(src))
    out = tmp_path / "map.txt"
    code = main(["match", str(src), str(src), "-o", str(out), "--k", "50", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith(f"hkmatch: error: {src}: the eigensolve of")
    assert "smaller `k`" in err and not out.exists()


def _counting_eigsh(monkeypatch, fail_times: int, exc: Exception):
    real = spla.eigsh
    calls: list[float] = []

    def fake(*args, **kwargs):
        calls.append(kwargs["sigma"])
        if len(calls) <= fail_times:
            raise exc
        return real(*args, **kwargs)

    monkeypatch.setattr(shape_mod.spla, "eigsh", fake)
    return calls


@pytest.mark.parametrize(
    "exc",
    [
        spla.ArpackNoConvergence("ARPACK error -1: No convergence", np.zeros(0), np.zeros((0, 0))),
        RuntimeError("Factor is exactly singular"),
    ],
    ids=["no-convergence", "singular"],
)
def test_eigensolver_failure_is_retried_with_a_safer_shift(monkeypatch, exc):
    V, F = _wavy(4)
    ref = Shape(V, F).spectrum(12)
    calls = _counting_eigsh(monkeypatch, 1, exc)
    spec = Shape(V, F).spectrum(12)
    assert calls == [shape_mod._SIGMA, shape_mod._SIGMA_RETRY]
    np.testing.assert_allclose(spec.evals, ref.evals, rtol=1e-8, atol=1e-9)
    # same eigenspaces (up to sign): |<φ_i, φ_i'>_M| = 1 for the simple eigenvalues
    M = Shape(V, F).laplacian()[1]
    overlap = np.abs(np.einsum("ij,ij->j", spec.evecs, M @ ref.evecs))
    simple = np.r_[True, np.diff(ref.evals) > 1e-3 * ref.evals[-1]]
    simple &= np.r_[np.diff(ref.evals) > 1e-3 * ref.evals[-1], True]
    np.testing.assert_allclose(overlap[simple], 1.0, atol=1e-6)


def test_eigensolver_failing_twice_names_the_shape(monkeypatch):
    calls = _counting_eigsh(monkeypatch, 2, RuntimeError("Factor is exactly singular"))
    s = Shape(*_wavy(4), name="scan7")
    with pytest.raises(InputError) as info:
        s.spectrum(12)
    msg = str(info.value)
    assert len(calls) == 2
    assert msg.startswith("scan7: the eigensolver failed for k=12 (σ=-1e-05: RuntimeError: ")
    assert "then σ=-0.01: RuntimeError: Factor is exactly singular" in msg
    assert "try a smaller `k`" in msg and "\n" not in msg


def test_dense_eigensolver_failure_falls_back_to_the_scaled_problem(monkeypatch):
    V, F = _wavy(2)  # 162 vertices: the dense path
    ref = Shape(V, F).spectrum(10)
    real = scipy.linalg.eigh

    def fake(a, b=None, **kwargs):
        if b is not None:
            raise np.linalg.LinAlgError("the leading minor of order 3 is not positive")
        return real(a, **kwargs)

    monkeypatch.setattr(shape_mod.scipy.linalg, "eigh", fake)
    spec = Shape(V, F).spectrum(10)
    np.testing.assert_allclose(spec.evals, ref.evals, rtol=1e-8, atol=1e-9)
    M = Shape(V, F).laplacian()[1]
    np.testing.assert_allclose(spec.evecs.T @ (M @ spec.evecs), np.eye(10), atol=1e-9)

    def always(a, b=None, **kwargs):
        raise np.linalg.LinAlgError("broken")

    monkeypatch.setattr(shape_mod.scipy.linalg, "eigh", always)
    with pytest.raises(InputError, match=r"^tiny: the eigensolver failed for k=10 \(LinAlgError"):
        Shape(V, F, name="tiny").spectrum(10)


def test_match_reports_the_eigensolver_failure(monkeypatch, figure_pair):
    _counting_eigsh(monkeypatch, 10, RuntimeError("Factor is exactly singular"))
    with pytest.raises(InputError, match=r"^source: the eigensolver failed"):
        hkmatch.match(hkmatch.Shape(*figure_pair.source, name="source"), figure_pair.target, k=20)
