"""Candidate search: feature points, one-point energies, landmark sets and their energies.

Steps 3-5 of :func:`hkmatch.match`: the HKS feature points of both shapes, the
paper's energy ``E(p, q) = Σ_x min_y ‖Φ_p(x) − Ψ_q(y)‖∞²`` of every feature pair on a
seeded sample of source vertices (the ``candidates`` table), and the landmark sets
built from them (:func:`hkmatch.landmarks.landmark_sets`) ranked by the same energy of
all their landmarks (the ``solutions`` table).  What comes out is the ranked list of
sets; the flip and part-swap choice (:mod:`hkmatch.choice`) picks among its first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .features import features
from .landmarks import biharmonic_distances, landmark_sets
from .propagation import Problem
from .shape import InputError

__all__ = ["CANDIDATE_DTYPE", "Search", "search", "solution_dtype"]

CANDIDATE_DTYPE = np.dtype([("p", np.int64), ("q", np.int64), ("energy", np.float64)])


def solution_dtype(m: int) -> np.dtype:
    """Row type of :attr:`hkmatch.Match.solutions` for landmark sets of ``m`` pairs."""
    return np.dtype(
        [("landmarks", np.int64, (m, 2)), ("energy", np.float64), ("orientation", np.float64)]
    )


@dataclass(frozen=True)
class Search:
    """What the candidate search found.

    Attributes
    ----------
    candidates : structured array (p, q, energy)
        Feature pairs by one-point energy.
    sets : (s, m, 2) int64
        Landmark sets (source, target vertex ids).
    energies : (s,) float64
        ``E`` of every set on the search sample.
    rank : (s,) int64
        Indices of ``sets`` by increasing energy (ties by index).
    sample : (n_sample,) int64
        The source vertices the energies are summed over.
    """

    candidates: np.ndarray
    sets: np.ndarray
    energies: np.ndarray
    rank: np.ndarray
    sample: np.ndarray

    def pool(self, n: int) -> list[int]:
        """The sets the choice judges (indices into ``sets``), lowest energy first.

        The ``n`` lowest-energy distinct sets, then, for each landmark of the best set,
        the lowest-energy set that maps it elsewhere, when that set is not among them.
        The energy alone can fill the pool with the combinations of one ambiguous pair
        (two feet, each to either foot) and never try another image of a landmark
        further down (SCAPE mesh009 -> mesh070: the four lowest sets all send the
        same hand to the other hand; the right set is the fifth by energy).
        """
        out: list[int] = []
        seen: set[tuple] = set()

        def add(r: int) -> None:
            key = tuple(sorted(map(tuple, self.sets[r].tolist())))
            if key not in seen:
                seen.add(key)
                out.append(r)

        order = self.rank.tolist()
        for r in order:
            if len(out) >= n:
                break
            add(r)
        if not out:
            return out
        # every set has the same source landmarks, in the same order
        first = self.sets[out[0]]
        for i in range(first.shape[0]):
            other = next((r for r in order if self.sets[r][i, 1] != first[i, 1]), None)
            if other is not None:
                add(other)
        return out

    def solutions(self, orientation: np.ndarray) -> np.ndarray:
        """The ``solutions`` table: every set by energy, with ``orientation`` per set."""
        sols = np.zeros(len(self.rank), dtype=solution_dtype(self.sets.shape[1]))
        sols["landmarks"] = self.sets[self.rank]
        sols["energy"] = self.energies[self.rank]
        sols["orientation"] = orientation[self.rank]
        return sols


def search(
    pb: Problem,
    prog: Any,
    *,
    threads: int | None,
    seed: int,
    n_sample: int,
    max_features: int,
    exclude_identity: bool,
) -> Search:
    """Features, one-point energies and ranked landmark sets of the pair ``pb``."""
    src, tgt = pb.src, pb.tgt
    with prog.stage("features"):
        P = features(src, k=pb.ss, max_features=max_features)
        Q = features(tgt, k=pb.ts, max_features=max_features)
        if len(P) == 0 or len(Q) == 0:
            raise InputError(
                f"no feature points found on the {'source' if len(P) == 0 else 'target'}; "
                "give `landmarks` explicitly"
            )
    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(pb.s_ids, size=min(n_sample, len(pb.s_ids)), replace=False))
    with prog.stage("landmark search"):
        pp, qq = np.meshgrid(P, Q, indexing="ij")
        pairs = np.stack([pp.ravel(), qq.ravel()], axis=1)
        e1 = pb.energies(pairs[:, None, :], sample, threads)
        if exclude_identity:
            e1 = np.where(pairs[:, 0] == pairs[:, 1], np.inf, e1)
            if not np.any(np.isfinite(e1)):
                raise InputError("no candidate landmark pairs other than the identity")
        order = np.lexsort((pairs[:, 1], pairs[:, 0], e1))
        keep = order[np.isfinite(e1[order])]
        cands = np.zeros(len(keep), dtype=CANDIDATE_DTYPE)
        cands["p"], cands["q"], cands["energy"] = pairs[keep, 0], pairs[keep, 1], e1[keep]
    with prog.stage("landmark sets"):
        sets, _ = landmark_sets(
            e1.reshape(len(P), len(Q)),
            P,
            Q,
            biharmonic_distances(pb.ss, P),
            biharmonic_distances(pb.ts, Q),
            exclude_identity=exclude_identity,
        )
        if len(sets) == 0:
            raise InputError(
                "no candidate landmark sets other than the identity"
                if exclude_identity
                else "no candidate landmark sets; give `landmarks` explicitly"
            )
        e_sets = pb.energies(sets, sample, threads)
        rank = np.lexsort((np.arange(len(e_sets)), e_sets))
    return Search(candidates=cands, sets=sets, energies=e_sets, rank=rank, sample=sample)
