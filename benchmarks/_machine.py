"""Shared helpers of the benchmark scripts: where the data is, what machine the numbers
come from, timed matches, the closing line of a before/after table."""

from __future__ import annotations

import os
import platform
import time
import warnings
from pathlib import Path

#: the benchmark meshes: $HKMATCH_DATA, default ../shared/data beside the repository
DATA = Path(os.environ.get("HKMATCH_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (or platform's guess)."""
    cpu = platform.processor() or "unknown cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def timed_match(source, target):
    """``(hkmatch.match(source, target), seconds)`` with the defaults, warnings silenced."""
    import hkmatch

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = hkmatch.match(source, target)
    return m, time.perf_counter() - t0


def shape_loader(b):
    """``load(name)``: the benchmark ``b``'s mesh ``name`` as a Shape, loaded once and
    kept (its warnings silenced), for the scripts that meet a shape in several pairs."""
    from hkmatch.shape import Shape

    kept: dict = {}

    def load(name: str):
        if name not in kept:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                kept[name] = Shape.load(b.mesh_path(name))
        return kept[name]

    return load


#: two maps of one pair (as given and changed: subdivided, renumbered) agree when their
#: mean errors are within this (issue 6's bar)
BAR = 0.02


def agreement_line(rows: list, label: str, digits: int) -> str:
    """The closing line of a before/after table from its ``(error, error', flipped,
    flipped')`` rows: both means (``digits`` decimals, the second marked ``label``), the
    flips, and how many pairs agree within :data:`BAR`."""
    import numpy as np

    r = np.array(rows, dtype=float)
    within = int(np.sum(np.abs(r[:, 1] - r[:, 0]) <= BAR))
    return (
        f"\n{len(r)} pairs: mean {r[:, 0].mean():.{digits}f} → {r[:, 1].mean():.{digits}f} "
        f"({label}); flips {int(r[:, 2].sum())} → {int(r[:, 3].sum())}; within {BAR} of "
        f"each other: {within}/{len(r)}"
    )


def add_pair_options(ap, every: int) -> None:
    """The dataset and pair options of the per-pair benchmarks (dataset, --every,
    --limit, --pair); read them with :func:`selected_pairs`."""
    ap.add_argument("dataset", help="folder name under $HKMATCH_DATA (e.g. scape, tosca_r)")
    ap.add_argument("--every", type=int, default=every, help=f"every K-th pair (default {every})")
    ap.add_argument("--limit", type=int, help="at most N pairs")
    ap.add_argument(
        "--pair", action="append", default=[], metavar="SRC:TGT", help="these pairs instead"
    )


def selected_pairs(ap, a):
    """``(benchmark, pairs)`` of the options of :func:`add_pair_options`: the ``--pair``
    pairs, else every K-th pair of the dataset's ``pairs.tsv``, at most ``--limit``."""
    from hkmatch.groundtruth import load_benchmark

    if a.every < 1:
        ap.error("--every must be at least 1")
    b = load_benchmark(DATA / a.dataset)
    return b, [tuple(p.split(":", 1)) for p in a.pair] or b.pairs[:: a.every][: a.limit]
