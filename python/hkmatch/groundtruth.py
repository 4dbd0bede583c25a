"""Ground truth of the benchmark datasets, and a dataset folder as one benchmark.

A dataset folder holds ``pairs.tsv`` (the query pairs, ``source<TAB>target``, an optional
header line), ``meshes/<name>.off`` (or .ply/.obj/.stl) and one of two ground-truth layouts:

shared numbering (Princeton SCAPE, TOSCA)
    vertex ``i`` of the source corresponds to vertex ``i`` of the target.  Optional
    feature points in ``corrs/<class>.pid`` (first column: 0-based vertex id),
    ``<class>.info`` (their labels) and ``<class>.sym.info`` (mirror partners: two labels
    on a line are partners, a single label lies on the symmetry plane) give the mirrored
    truth *at the feature points only*: feature ``i`` maps to its partner's vertex.
    ``<class>`` is the mesh name without its trailing digits (``cat3`` -> ``cat``), or
    the only ``.pid`` of the folder (SCAPE's ``1.pid``).
    Default evaluation points: 1024 farthest-point samples of the source.
row-paired ``.vts`` files (faust_r, tosca_r)
    ``corres/<name>.vts`` holds 1-based vertex ids into that mesh; row ``k`` of
    ``A.vts`` corresponds to row ``k`` of ``B.vts``.  ``<name>.sym.vts`` is the mirrored
    truth, so ``A.vts[k]`` mirrors to ``B.sym.vts[k]``.  Default evaluation points: 1024
    farthest-point samples among the rows' source vertices (one row each).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .shape import InputError

__all__ = [
    "REFERENCE_SETS",
    "Benchmark",
    "GroundTruth",
    "load_benchmark",
    "read_pid",
    "read_sym_info",
    "read_vts",
]

MESH_SUFFIXES = (".off", ".ply", ".obj", ".stl")
#: dataset folder name -> set name in the Princeton benchmark's result files
REFERENCE_SETS = {"scape": "SCAPE", "tosca": "TOSCA"}


@dataclass(frozen=True)
class GroundTruth:
    """Known correspondences of one (source, target) pair.

    Attributes
    ----------
    source_ids, target_ids : (r,) int64
        Row-paired: source vertex ``source_ids[k]`` corresponds to ``target_ids[k]``.
        For shared numbering, every vertex.
    sym_target_ids : (s,) int64 or None
        The mirrored truth: ``sym_source_ids[k]`` (or ``source_ids[k]`` when
        ``sym_source_ids`` is None) mirrors to ``sym_target_ids[k]``.
    sym_source_ids : (s,) int64 or None
        Source vertices of the mirrored truth when it is known only at some points
        (feature points); None when it is row-paired with ``source_ids``.
    layout : str
        ``"shared"`` or ``"vts"``.
    """

    source_ids: np.ndarray
    target_ids: np.ndarray
    sym_target_ids: np.ndarray | None = None
    sym_source_ids: np.ndarray | None = None
    layout: str = "shared"


# -- file readers ------------------------------------------------------------------------
def _read_int_column(path: Path, *, what: str) -> np.ndarray:
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    out = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            v = float(parts[0])
        except ValueError:
            raise InputError(f"{path}:{lineno}: expected a {what}, got {parts[0]!r}") from None
        if not np.isfinite(v) or v != int(v):
            raise InputError(f"{path}:{lineno}: expected an integer {what}, got {parts[0]!r}")
        out.append(int(v))
    return np.asarray(out, dtype=np.int64)


def read_vts(path: str | Path, n_vertices: int | None = None) -> np.ndarray:
    """Read a ``.vts`` file (1-based vertex ids, one per row) as 0-based int64 ids.

    Raises
    ------
    InputError
        When the file is unreadable, empty or has an id outside ``1..n_vertices``.
    """
    p = Path(path)
    ids = _read_int_column(p, what="vertex id") - 1
    if ids.size == 0:
        raise InputError(f"{p}: holds no vertex ids")
    _check_range(ids, n_vertices, p, base=1)
    return ids


def read_pid(path: str | Path, n_vertices: int | None = None) -> np.ndarray:
    """Read a Princeton ``.pid`` file: first column of each line, a 0-based vertex id."""
    p = Path(path)
    ids = _read_int_column(p, what="vertex id")
    _check_range(ids, n_vertices, p, base=0)
    return ids


def read_sym_info(path: str | Path, n_labels: int) -> np.ndarray:
    """Read a ``.sym.info`` file into ``partner (n_labels,) int64`` (-1 = unknown).

    Two labels on a line are mirror partners; a single label is its own partner.
    """
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{p}: cannot be read ({exc.strerror or exc})") from None
    partner = np.full(n_labels, -1, dtype=np.int64)
    for lineno, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) > 2 or not all(re.fullmatch(r"\d+", x) for x in parts):
            raise InputError(
                f"{p}:{lineno}: expected one or two feature labels, got {line.strip()!r}"
            )
        a, b = int(parts[0]), int(parts[-1])
        for x in (a, b):
            if x >= n_labels:
                raise InputError(
                    f"{p}:{lineno}: feature label {x} is out of range "
                    f"(there are {n_labels} features)"
                )
        partner[a], partner[b] = b, a
    return partner


def _check_range(ids: np.ndarray, n: int | None, path: Path, *, base: int) -> None:
    if ids.size == 0:
        return
    lo, hi = int(ids.min()), int(ids.max())
    if lo < 0 or (n is not None and hi >= n):
        bad = lo if lo < 0 else hi
        limit = f"{base}..{n - 1 + base}" if n is not None else f">= {base}"
        raise InputError(
            f"{path}: vertex id {bad + base} is out of range (the mesh has "
            f"{n if n is not None else '?'} vertices; ids must be {limit})"
        )


# -- benchmark folder ---------------------------------------------------------------------
@dataclass
class Benchmark:
    """One dataset folder: its pairs, meshes and ground truth.

    Attributes
    ----------
    name : str
        The folder name (``scape``, ``tosca_r`` ...).
    root : Path
    pairs : list of (str, str)
        The (source, target) mesh names of ``pairs.tsv``, in file order.
    layout : str
        ``"shared"`` or ``"vts"``.
    reference_set : str or None
        The set name of this dataset in the Princeton result files, when known.
    """

    name: str
    root: Path
    pairs: list[tuple[str, str]]
    layout: str
    reference_set: str | None = None
    _vts: dict[str, Path] = field(default_factory=dict, repr=False)

    @property
    def mesh_dir(self) -> Path:
        """Folder of the meshes (``meshes/`` when present, else the root)."""
        d = self.root / "meshes"
        return d if d.is_dir() else self.root

    def mesh_path(self, name: str) -> Path:
        """Path of mesh ``name``; InputError naming the expected file when missing."""
        for suf in MESH_SUFFIXES:
            p = self.mesh_dir / f"{name}{suf}"
            if p.is_file():
                return p
        raise InputError(
            f"{self.root / 'pairs.tsv'}: mesh {name!r} not found "
            f"(expected {self.mesh_dir / (name + '.off')})"
        )

    def shape_names(self) -> list[str]:
        """Every mesh name used by the pairs, in first-use order."""
        seen: dict[str, None] = {}
        for a, b in self.pairs:
            seen.setdefault(a)
            seen.setdefault(b)
        return list(seen)

    # -- ground truth --
    def ground_truth(
        self, source: str, target: str, *, n_source: int, n_target: int
    ) -> GroundTruth:
        """Ground truth of a pair, validated against the meshes' vertex counts.

        Raises
        ------
        InputError
            Naming the file: ids out of range, ``.vts`` row counts that differ, vertex
            counts that differ under shared numbering.
        """
        if self.layout == "vts":
            return self._gt_vts(source, target, n_source, n_target)
        return self._gt_shared(source, target, n_source, n_target)

    def _vts_path(self, name: str, sym: bool = False) -> Path | None:
        p = self._vts.get(name + (".sym" if sym else ""))
        if p is None and not sym:
            raise InputError(f"{self.root}: no ground truth file {name}.vts for mesh {name!r}")
        return p

    def _gt_vts(self, source: str, target: str, ns: int, nt: int) -> GroundTruth:
        pa, pb = self._vts_path(source), self._vts_path(target)
        assert pa is not None and pb is not None
        a = read_vts(pa, ns)
        b = read_vts(pb, nt)
        if a.size != b.size:
            raise InputError(
                f"{pb}: has {b.size} rows but its partner {pa} has {a.size}; "
                "row-paired .vts files must have the same number of rows"
            )
        sym = None
        ps = self._vts_path(target, sym=True)
        if ps is not None:
            sym = read_vts(ps, nt)
            if sym.size != a.size:
                raise InputError(
                    f"{ps}: has {sym.size} rows but its partner {pa} has {a.size}; "
                    "row-paired .vts files must have the same number of rows"
                )
        return GroundTruth(a, b, sym, None, "vts")

    def _features(self, name: str) -> tuple[Path, Path | None] | None:
        d = self.root / "corrs"
        if not d.is_dir():
            return None
        cls = re.sub(r"\d+$", "", name)
        pid = d / f"{cls}.pid"
        if not pid.is_file():
            pids = sorted(d.glob("*.pid"))
            if len(pids) != 1:
                return None
            pid = pids[0]
        stem = pid.name[: -len(".pid")]
        sym = d / f"{stem}.sym.info"
        return pid, (sym if sym.is_file() else None)

    def _gt_shared(self, source: str, target: str, ns: int, nt: int) -> GroundTruth:
        if ns != nt:
            raise InputError(
                f"{self.mesh_path(target)}: has {nt} vertices but {self.mesh_path(source)} has "
                f"{ns}; shared vertex numbering needs equal counts"
            )
        ids = np.arange(ns, dtype=np.int64)
        feats = self._features(source)
        if feats is None or feats[1] is None:
            return GroundTruth(ids, ids.copy(), None, None, "shared")
        pid_path, sym_path = feats
        pid = read_pid(pid_path, ns)
        assert sym_path is not None
        partner = read_sym_info(sym_path, pid.size)
        known = np.flatnonzero(partner >= 0)
        return GroundTruth(ids, ids.copy(), pid[partner[known]], pid[known], "shared")


def _read_pairs(path: Path) -> list[tuple[str, str]]:
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    pairs = []
    for lineno, line in enumerate(lines, 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 2:
            raise InputError(f"{path}:{lineno}: expected 'source<TAB>target', got {line.strip()!r}")
        if lineno == 1 and [x.lower() for x in parts] == ["source", "target"]:
            continue
        pairs.append((parts[0], parts[1]))
    if not pairs:
        raise InputError(f"{path}: lists no pairs")
    return pairs


def load_benchmark(dataset_dir: str | os.PathLike[str]) -> Benchmark:
    """Read a dataset folder (see the module docstring for the layouts).

    Raises
    ------
    InputError
        When the folder or its ``pairs.tsv`` is missing or malformed.
    """
    root = Path(dataset_dir)
    if not root.is_dir():
        raise InputError(f"{root}: no such dataset folder")
    pairs_path = root / "pairs.tsv"
    if not pairs_path.is_file():
        raise InputError(
            f"{pairs_path}: missing; a dataset folder needs a pairs.tsv of (source, target) names"
        )
    pairs = _read_pairs(pairs_path)
    vts: dict[str, Path] = {}
    for sub in ("corres", "corrs"):
        d = root / sub
        if d.is_dir():
            for p in sorted(d.glob("*.vts")):
                vts.setdefault(p.name[: -len(".vts")], p)
    layout = "vts" if vts else "shared"
    name = root.resolve().name
    return Benchmark(name, root, pairs, layout, REFERENCE_SETS.get(name.lower()), vts)
