"""Propagation: from landmarks (or a functional map) to a vertex map.

The paper's propagation gives every source vertex the target vertex nearest to it
in heat-kernel-map space, ``argmin_y ‖Φ(x) − Ψ(y)‖∞`` (Rust core); a functional map
``C`` gives it the target vertex nearest in spectral coordinates,
``argmin_y ‖Φs[x] C − Φt[y]‖₂`` (:func:`pointwise`).  :class:`Problem` holds both
spectra restricted to the vertices some triangle uses, in the layout the Rust core
takes, and the heat-kernel energies of landmark sets.
"""

from __future__ import annotations

import contextvars
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from .heat import _check_times, default_times
from .shape import Shape, Spectrum

__all__ = ["Problem", "pointwise", "residuals"]

#: Largest shape (vertices) whose spectrum is computed side by side with the other's.
#: Above it each eigensolve uses the whole budget well by itself (its block solves
#: run in parallel), and two at once would need twice the memory (5.3 GiB for one at
#: 500k vertices).
SIDE_BY_SIDE_MAX = 100_000


def both_spectra(src: Shape, tgt: Shape, k: int) -> tuple[Spectrum, Spectrum]:
    """``(src.spectrum(k), tgt.spectrum(k))``, side by side when that pays.

    At the sizes of :data:`SIDE_BY_SIDE_MAX` and below, one eigensolve gains little
    from a second thread (12.5k vertices: 0.82 s on two threads, 1.02 s on one), so
    with a budget of two or more the two shapes are solved at once on half of it
    each: the same spectra bit for bit (they do not depend on the thread count),
    0.55-0.75 s for both instead of 0.81-0.84 s.  One BLAS thread is held for the
    whole section, so neither solve's own limit can lift the other's.
    """
    from . import _threads

    budget = _threads.current() or _threads.default_budget()
    if src is tgt or budget < 2 or max(src.n_vertices, tgt.n_vertices) > SIDE_BY_SIDE_MAX:
        return src.spectrum(k), tgt.spectrum(k)
    half = budget // 2
    with _threads.serial_blas(), ThreadPoolExecutor(2) as pool:
        jobs = [
            pool.submit(contextvars.copy_context().run, sh.spectrum, k, threads=n)
            for sh, n in ((src, budget - half), (tgt, half))
        ]
        return jobs[0].result(), jobs[1].result()


class Problem:
    """Both spectra restricted to referenced vertices, ready for the Rust core."""

    def __init__(self, src: Shape, tgt: Shape, k: int, n_times: int, times: Any) -> None:
        self.src, self.tgt = src, tgt
        self.ss, self.ts = both_spectra(src, tgt, k)
        if times is None:
            self.times = default_times(self.ss, n_times)
        else:
            self.times = _check_times(times)
        self._full: dict[tuple[bytes, bool], tuple[np.ndarray, np.ndarray]] = {}
        # compact ids: only vertices some triangle uses take part
        self.s_ids = np.flatnonzero(src.referenced)
        self.t_ids = np.flatnonzero(tgt.referenced)
        self.s_full = len(self.s_ids) == src.n_vertices
        self.t_full = len(self.t_ids) == tgt.n_vertices
        self.s_evecs = (
            self.ss.evecs if self.s_full else np.ascontiguousarray(self.ss.evecs[self.s_ids])
        )
        self.t_evecs = (
            self.ts.evecs if self.t_full else np.ascontiguousarray(self.ts.evecs[self.t_ids])
        )
        self.s_pos = np.full(src.n_vertices, -1, dtype=np.int64)
        self.s_pos[self.s_ids] = np.arange(len(self.s_ids))
        self.t_pos = np.full(tgt.n_vertices, -1, dtype=np.int64)
        self.t_pos[self.t_ids] = np.arange(len(self.t_ids))

    def compact(self, lm: np.ndarray) -> np.ndarray:
        """Landmark pairs (..., 2) in file ids → compact ids."""
        out = lm.copy()
        out[..., 0] = self.s_pos[lm[..., 0]]
        out[..., 1] = self.t_pos[lm[..., 1]]
        return np.ascontiguousarray(out, dtype=np.int64)

    def energies(
        self, cands: np.ndarray, sample: np.ndarray | None, threads: int | None
    ) -> np.ndarray:
        """``E`` of every landmark set of ``cands`` (c, m, 2) on ``sample`` (all when None)."""
        from . import _core

        s = None if sample is None else np.ascontiguousarray(self.s_pos[sample])
        return _core.landmark_energies(
            self.s_evecs,
            self.ss.evals,
            self.t_evecs,
            self.ts.evals,
            self.times,
            self.compact(cands),
            s,
            hks=False,
            threads=threads,
        )

    def propagate_all(
        self, lm: np.ndarray, hks: bool, threads: int | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`propagate` of every referenced source vertex, remembered per landmark set."""
        key = (np.asarray(lm, dtype=np.int64).tobytes(), bool(hks))
        if key not in self._full:
            self._full[key] = self.propagate(lm, hks, None if self.s_full else self.s_ids, threads)
        return self._full[key]

    def propagate(
        self, lm: np.ndarray, hks: bool, query: np.ndarray | None, threads: int | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Map source vertices (file ids; all when None) → target file ids and residuals."""
        from . import _core

        q = None if query is None else np.ascontiguousarray(self.s_pos[query])
        idx, dist = _core.propagate(
            self.s_evecs,
            self.ss.evals,
            self.t_evecs,
            self.ts.evals,
            self.times,
            self.compact(lm),
            hks=hks,
            query=q,
            threads=threads,
        )
        return self.t_ids[idx], dist


#: above this many (source x target) vertex pairs, :func:`pointwise` of every vertex
#: searches exhaustively only for POINTWISE_SAMPLES samples and descends from there
POINTWISE_DIRECT = 20_000**2
#: samples per shape of that search
POINTWISE_SAMPLES = 5000


def pointwise(pb: Problem, C: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Vertex map (file ids, -1 where unreferenced) of the functional map ``C``.

    Every source vertex ``x`` takes ``argmin_y ‖Φs[x] C − Φt[y]‖₂``.  ``rows``
    (referenced source ids): map only those; every other referenced vertex gets a
    placeholder (the first referenced target vertex), for a consumer that reads
    the map on ``rows`` alone.  On large pairs (more than ``POINTWISE_DIRECT``
    vertex pairs) the exhaustive search runs on ``POINTWISE_SAMPLES`` samples of
    each shape; every vertex starts from the image of its nearest sample (in 3-D)
    and descends on the target's edge graph, ``O(n)`` instead of ``O(n_s n_t)``.
    """
    from .refine import _from_samples, _nearest, _Rows, _sample

    kf = C.shape[0]
    full = np.full(pb.src.n_vertices, -1, dtype=np.int64)
    phi_t = pb.ts.evecs[:, :kf]
    if rows is not None:
        full[pb.s_ids] = pb.t_ids[0]
        full[rows] = pb.t_ids[_nearest(pb.ss.evecs[rows, :kf] @ C, phi_t[pb.t_ids])]
        return full
    if len(pb.s_ids) * len(pb.t_ids) <= POINTWISE_DIRECT:
        full[pb.s_ids] = pb.t_ids[_nearest(pb.ss.evecs[pb.s_ids, :kf] @ C, phi_t[pb.t_ids])]
        return full
    ss = _sample(pb.src, pb.s_ids, POINTWISE_SAMPLES)
    ts = _sample(pb.tgt, pb.t_ids, POINTWISE_SAMPLES)
    # the target samples' groups on the whole spectrum: those of the refinement's samples
    data = _Rows(pb.tgt, pb.ts.evecs, ts, pb.ts.evecs.shape[1])
    full[pb.s_ids] = _from_samples(pb.src, pb.tgt, pb.ss.evecs, pb.ts.evecs, C, ss, data, pb.s_ids)
    return full


#: rows per block of :func:`residuals`
RESIDUAL_BLOCK = 16384


def residuals(
    pb: Problem, lm: np.ndarray, hks: bool, image: np.ndarray, threads: int | None
) -> np.ndarray:
    """L∞ residual ``‖Φ(x) − Ψ(image[x])‖∞`` of every referenced source vertex."""
    from . import _core

    c = pb.compact(lm)
    phi = _core.heat_kernel_map(
        pb.s_evecs, pb.ss.evals, pb.times, np.ascontiguousarray(c[:, 0]), hks=hks, threads=threads
    )
    psi = _core.heat_kernel_map(
        pb.t_evecs, pb.ts.evals, pb.times, np.ascontiguousarray(c[:, 1]), hks=hks, threads=threads
    )
    # in blocks of rows: the same maxima without three (n, columns) temporaries (about
    # 1 GB at 500k vertices, most of the 2 s this took there)
    rows = pb.t_pos[image]
    out = np.empty(phi.shape[0])
    for a in range(0, phi.shape[0], RESIDUAL_BLOCK):
        b = a + RESIDUAL_BLOCK
        out[a:b] = np.max(np.abs(phi[a:b] - psi[rows[a:b]]), axis=1)
    return out
