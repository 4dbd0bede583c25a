"""Shapes: loading, validation, area normalisation and the cached Laplace spectrum."""

from __future__ import annotations

import hashlib
import io
import logging
import os
import re
import struct
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .laplacian import (
    degenerate_faces,
    face_areas,
    face_normals,
    filled_laplacian,
    hole_loops,
)

__all__ = ["InputError", "Shape", "ShapeWarning", "Spectrum", "as_shape"]

#: bump when the spectrum computation changes, so stale cache files are not reused
_CACHE_VERSION = "1"
#: ``Shape.spectrum(solver=...)``: the multilevel subspace iteration (``hkmatch._eigen``),
#: the exact shift-invert Lanczos solve, or "auto" (fast from ``_FAST_MIN`` vertices on)
_SOLVERS = ("auto", "fast", "exact")
#: below this many (referenced) vertices "auto" uses the exact solve (it is as fast there)
_FAST_MIN = 8000
#: below this many vertices the generalised eigenproblem is solved densely
_DENSE_LIMIT = 300
_SUFFIXES = {".off", ".ply", ".obj", ".stl"}
#: the discrete Laplacians of ``Shape(laplacian=...)``
_LAPLACIANS = ("cotangent", "robust")
#: larger coordinates would overflow squared lengths and areas in float64
_MAX_COORDINATE = 1e150


class InputError(ValueError):
    """Bad user input: a mesh, an array or an option that cannot be used."""


class ShapeWarning(UserWarning):
    """A mesh is usable but has a defect that changes the result (documented behaviour)."""


@dataclass(frozen=True)
class Spectrum:
    """The ``k`` smallest eigenpairs of ``L φ = λ M φ`` on the area-normalised shape.

    Attributes
    ----------
    evals : (k,) float64
        Eigenvalues, ascending, clipped at 0.
    evecs : (n, k) float64
        M-orthonormal eigenvectors (rows of unreferenced vertices are zero; welded
        copies repeat the row of the vertex they coincide with).
    n_zero : int
        Number of (numerically) zero eigenvalues: one per connected component.
    """

    evals: np.ndarray
    evecs: np.ndarray
    n_zero: int

    @property
    def k(self) -> int:
        """Number of eigenpairs."""
        return int(self.evals.shape[0])

    @property
    def first_nonzero(self) -> float:
        """The smallest non-zero eigenvalue (``λ_1`` of a connected shape)."""
        if self.n_zero >= self.k:
            raise InputError("the spectrum has no non-zero eigenvalue: increase `k`")
        return float(self.evals[self.n_zero])


def _check_arrays(V: Any, F: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    V = np.asarray(V)
    F = np.asarray(F)
    if V.size == 0 or F.size == 0:
        raise InputError(
            f"{name}: the mesh is empty ({V.shape[0] if V.ndim else 0} vertices, "
            f"{F.shape[0] if F.ndim else 0} faces)"
        )
    if V.ndim != 2 or V.shape[1] != 3:
        raise InputError(f"{name}: `V` must have shape (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"{name}: `F` must have shape (m, 3) (triangles only), got {F.shape}")
    if not np.issubdtype(V.dtype, np.number) or np.iscomplexobj(V):
        raise InputError(f"{name}: `V` must be real numbers, got dtype {V.dtype}")
    V = np.ascontiguousarray(V, dtype=np.float64)
    if not np.all(np.isfinite(V)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(V), axis=1))[0])
        raise InputError(f"{name}: `V` has non-finite coordinates (first at vertex {bad})")
    big = np.abs(V).max(axis=1) > _MAX_COORDINATE
    if big.any():
        bad = int(np.flatnonzero(big)[0])
        raise InputError(
            f"{name}: `V` has coordinates too large to compute areas with (|x| > "
            f"{_MAX_COORDINATE:g}, first at vertex {bad}: {V[bad].tolist()})"
        )
    if not np.issubdtype(F.dtype, np.integer):
        if (
            np.issubdtype(F.dtype, np.floating)
            and np.all(np.isfinite(F))
            and np.all(F == np.round(F))
        ):
            F = F.astype(np.int64)
        else:
            raise InputError(f"{name}: `F` must hold integer vertex ids, got dtype {F.dtype}")
    F = np.ascontiguousarray(F, dtype=np.int64)
    lo, hi = int(F.min()), int(F.max())
    if lo < 0:
        raise InputError(f"{name}: `F` has a negative vertex id ({lo})")
    if hi >= V.shape[0]:
        raise InputError(
            f"{name}: `F` refers to vertex {hi} but there are only {V.shape[0]} vertices"
        )
    return V, F


#: ``Shape._derived`` entries that are not pickled: objects of the Rust core, rebuilt
#: from the mesh when asked for again
_UNPICKLED = frozenset({"core_edge_graph"})


class Shape:
    """A triangle mesh with its Laplace–Beltrami spectrum, computed once and cached.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions.
    F : (m, 3) int64
        Triangles (0-based vertex ids).
    name : str, optional
        A label used in messages and reports.
    cache_dir : str or Path, optional
        Where spectra are cached on disk (default: the ``HKMATCH_CACHE``
        environment variable; no disk cache when unset).
    label : str, optional
        How error messages and warnings name the shape (default: ``name``; the
        file path for :meth:`load`).
    min_component_area : float
        Connected components whose area is below this fraction of the total
        are left out of the computation (default 0.01); the largest component
        is always kept.  0 keeps every component.
    laplacian : {"cotangent", "robust"}
        The discrete Laplacian: the cotangent Laplacian with a lumped mass
        (default), or the intrinsic Delaunay "tufted" Laplacian of Sharp and
        Crane (2020) from the optional ``robust-laplacian`` package (``pip
        install robust-laplacian``), which stays a proper (positive-weight)
        Laplacian on needle triangles and non-manifold meshes.
    eigensolver : {"auto", "fast", "exact"}, optional
        The default ``solver`` of :meth:`spectrum` for this shape.
    close_holes : bool
        Close small holes for the cotangent Laplacian (default; see :attr:`holes`).
        False keeps every boundary loop open (Neumann conditions), for a shape
        whose small boundary loops are real openings.

    Attributes
    ----------
    V : (n, 3) float64
        The vertices as given (the file's own ids).
    F : (m, 3) int64
        The triangles as given.
    referenced : (n,) bool
        Vertices that take part in the match: used by a kept triangle of
        non-zero area, directly or through a coincident vertex they were
        welded to.  The others get zero eigenvector rows, are mapped to -1 as
        a source and never chosen as a target.
    representative : (n,) int64
        The vertex each vertex is welded to (itself unless it coincides with a
        vertex of lower id); every vertex maps like its representative.
    area : float
        Total area of the kept triangles (the surface the spectrum lives on).

    Notes
    -----
    All spectral quantities refer to the surface scaled to area 1, so that
    time scales agree between shapes of different size.  Defects of scanned
    and exported meshes are handled as follows, each with a
    :class:`ShapeWarning` saying what was changed; ``V`` and ``F`` themselves
    are never modified and vertex ids in and out are always the file's:

    - *unreferenced vertices* and vertices used only by zero-area triangles
      take no part (zero eigenvector rows; mapped to -1);
    - *coincident vertices* (exactly equal positions, used by triangles, as
      exporters write along texture seams) are welded for the computation:
      the Laplacian is built on the welded surface and each copy gets the
      eigenvector row of the lowest-id vertex at that position, so all copies
      map alike and, as a target, the lowest id is chosen;
    - *duplicate faces* (the same three vertices as an earlier face, in any
      order; after welding) are ignored;
    - *small connected components* (below ``min_component_area`` of the
      total area, e.g. floating scan debris) are left out like unreferenced
      vertices; the kept components are matched, heat not crossing them;
    - *inconsistent winding* is made consistent per component (keeping the
      winding of most of its area) for the vertex normals the orientation
      test uses; non-orientable components are reported;
    - *non-manifold* edges and vertices need no change: the cotangent
      Laplacian sums the weights of every incident triangle;
    - *small holes* (boundary loops at most
      :data:`hkmatch.laplacian.HOLE_PERIMETER` sqrt(area) long) are closed for
      the cotangent Laplacian (:attr:`holes`; ``close_holes=False`` keeps them
      open); longer *boundaries* get natural (Neumann) boundary conditions.
    """

    def __init__(
        self,
        V: Any,
        F: Any,
        *,
        name: str | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        label: str | None = None,
        min_component_area: float = 0.01,
        laplacian: str = "cotangent",
        eigensolver: str | None = None,
        close_holes: bool = True,
    ) -> None:
        label = label or name or "shape"
        self._label = label
        self.V, self.F = _check_arrays(V, F, label)
        self.name = name
        self.path: Path | None = None
        self.cache_dir = cache_dir
        self._spectra: dict[tuple[int, str], Spectrum] = {}
        self._derived: dict[str, Any] = {}
        if not (
            isinstance(min_component_area, (int, float, np.floating))
            and 0 <= float(min_component_area) < 1
        ):
            raise InputError(
                f"`min_component_area` must be a fraction in [0, 1), got {min_component_area!r}"
            )
        self.min_component_area = float(min_component_area)
        if laplacian not in _LAPLACIANS:
            raise InputError(
                f"`laplacian` must be one of {', '.join(map(repr, _LAPLACIANS))}, got {laplacian!r}"
            )
        self.laplacian_type = laplacian
        if not isinstance(close_holes, (bool, np.bool_)):
            raise InputError(f"`close_holes` must be True or False, got {close_holes!r}")
        self.close_holes = bool(close_holes)
        if eigensolver is not None and eigensolver not in _SOLVERS:
            raise InputError(
                f"`eigensolver` must be one of {', '.join(map(repr, _SOLVERS))}, "
                f"got {eigensolver!r}"
            )
        self.eigensolver = eigensolver
        areas = face_areas(self.V, self.F)
        if not float(areas.sum()) > 0:
            raise InputError(f"{label}: the mesh has zero total area")
        self._prepare(areas)

    def _prepare(self, areas: np.ndarray) -> None:
        """Weld coincident vertices, drop duplicate faces and small components; warn."""
        n, label = self.n_vertices, self._label
        degenerate = degenerate_faces(self.V, self.F)
        self._n_degenerate = int(np.count_nonzero(degenerate))
        if self._n_degenerate == len(self.F):
            raise InputError(
                f"{label}: every triangle is degenerate (zero area against its edge lengths)"
            )
        # vertices that only zero-area triangles use carry no mass: treat them as unused
        used = np.zeros(n, dtype=bool)
        used[self.F[~degenerate].ravel()] = True
        n_unused = int(n - used.sum())
        # weld vertices at exactly the same position to the lowest id among them
        rep = np.arange(n, dtype=np.int64)
        ids = np.flatnonzero(used)
        _, first, inverse = np.unique(self.V[ids], axis=0, return_index=True, return_inverse=True)
        rep[ids] = ids[first[inverse.reshape(-1)]]
        n_welded = int(np.count_nonzero(rep[ids] != ids))
        faces = rep[self.F[~degenerate]]
        face_area = areas[~degenerate]
        # duplicate faces: the same vertex set as an earlier face
        key = np.sort(faces, axis=1)
        _, keep_first = np.unique(key, axis=0, return_index=True)
        keep_first.sort()
        n_dup_faces = len(faces) - len(keep_first)
        faces, face_area = faces[keep_first], face_area[keep_first]
        # connected components of the welded surface, by area
        m = len(faces)
        rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
        cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
        graph = sp.coo_matrix((np.ones(3 * m, dtype=bool), (rows, cols)), shape=(n, n))
        _, comp = csgraph.connected_components(graph, directed=False)
        face_comp = comp[faces[:, 0]]
        comp_area = np.bincount(face_comp, weights=face_area, minlength=int(comp.max()) + 1)
        total = float(comp_area.sum())
        keep_comp = comp_area >= self.min_component_area * total
        keep_comp[int(np.argmax(comp_area))] = True
        keep_comp &= comp_area > 0
        kept_face = keep_comp[face_comp]
        dropped = np.flatnonzero(~keep_comp & (comp_area > 0))
        self._faces = np.ascontiguousarray(faces[kept_face])
        self._face_comp = face_comp[kept_face]
        self.area = float(face_area[kept_face].sum())
        active = np.zeros(n, dtype=bool)
        active[self._faces.ravel()] = True
        self._active = active
        self.representative = rep
        self.referenced = active[rep]
        self._modified = bool(n_welded or n_dup_faces or len(dropped))
        if n_unused:
            warnings.warn(
                f"{label}: {n_unused} vertices are referenced by no triangle of non-zero area; "
                "they get no "
                "heat-kernel coordinates and are mapped to -1 (source) / never chosen (target)",
                ShapeWarning,
                stacklevel=3,
            )
        if n_welded:
            warnings.warn(
                f"{label}: {n_welded} vertices coincide with a vertex of lower id and were "
                "welded to it for the computation; each maps like the vertex it coincides "
                "with (file ids are kept)",
                ShapeWarning,
                stacklevel=3,
            )
        if n_dup_faces:
            warnings.warn(
                f"{label}: {n_dup_faces} duplicate faces (the same three vertices as another "
                "face) were ignored",
                ShapeWarning,
                stacklevel=3,
            )
        if len(dropped):
            lost = np.isin(comp[rep], dropped) & used
            lost_faces = int(np.count_nonzero(~kept_face))
            share = 100.0 * float(comp_area[dropped].sum()) / total
            warnings.warn(
                f"{label}: {len(dropped)} small connected components ({int(lost.sum())} "
                f"vertices, {lost_faces} faces, {share:.2g} % of the area) were left out, "
                f"being below `min_component_area`={self.min_component_area:g} of the "
                f"area; their vertices are mapped to -1 (source) / never chosen (target)",
                ShapeWarning,
                stacklevel=3,
            )

    # -- construction ---------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike[str], **kwargs: Any) -> Shape:
        """Read a mesh file (OFF, PLY, OBJ, STL) keeping the file's own vertex ids.

        The file is checked before it is parsed: an empty file, a binary file
        named ``.off`` or ``.obj``, counts that the file is too short to hold
        (a truncated file or a corrupt header) and a binary STL of the wrong
        length are refused with an :class:`InputError` naming the file, so
        that absurd declared counts never allocate memory.  Everything else
        the reader (trimesh, ``process=False``) rejects is reported the same
        way.  Keyword arguments go to :class:`Shape`.
        """
        import trimesh

        p = Path(path)
        if not p.exists():
            raise InputError(f"{p}: no such file")
        if p.is_dir():
            raise InputError(f"{p}: is a directory, not a mesh file")
        suffix = p.suffix.lower()
        if suffix not in _SUFFIXES:
            raise InputError(
                f"{p}: unsupported mesh format {p.suffix!r} (use one of "
                f"{', '.join(sorted(_SUFFIXES))})"
            )
        info = _precheck(p)
        log = logging.getLogger("trimesh")
        level = log.level
        log.setLevel(logging.CRITICAL + 1)  # trimesh logs parse failures to stderr
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                if info.text is not None:  # not UTF-8: parse the latin-1 reading
                    mesh = trimesh.load(
                        file_obj=io.BytesIO(info.text.encode()),
                        file_type=suffix[1:],
                        process=False,
                        force="mesh",
                    )
                else:
                    mesh = trimesh.load(str(p), process=False, force="mesh")
        except Exception as exc:  # trimesh raises many kinds of errors on bad files
            what = str(exc) or type(exc).__name__
            if isinstance(exc, (KeyError, IndexError)) or len(what) < 8:
                what = f"{type(exc).__name__}: {what}"
            what = " ".join(what.split())[:200]
            raise InputError(f"{p}: cannot be read as a mesh ({info.kind}: {what})") from None
        finally:
            log.setLevel(level)
        if not isinstance(mesh, trimesh.Trimesh):
            raise InputError(f"{p}: does not contain a triangle mesh")
        V = np.asarray(mesh.vertices)
        F = np.asarray(mesh.faces)
        if F.size == 0:
            n_v = max(len(V), info.vertices or 0)
            if n_v:
                raise InputError(
                    f"{p}: has {n_v} vertices but no faces (a point cloud?); "
                    "a triangle mesh is needed"
                )
            raise InputError(f"{p}: the mesh is empty (no vertices and no faces could be read)")
        declared = info.faces
        if declared is not None and F.ndim == 2 and len(F) != declared:
            if len(F) > declared:
                raise InputError(
                    f"{p}: has non-triangular faces ({declared} faces declared, {len(F)} "
                    "triangles after splitting); triangulate the mesh first"
                )
            raise InputError(
                f"{p}: declares {declared} faces but only {len(F)} triangles could be read "
                "(a truncated file, or faces with fewer than 3 vertices)"
            )
        if suffix == ".stl" and len(V):
            # STL stores a triangle soup: share coincident corners, in order of appearance
            _, first, inverse = np.unique(V, axis=0, return_index=True, return_inverse=True)
            order = np.argsort(first, kind="stable")
            rank = np.empty_like(order)
            rank[order] = np.arange(len(order))
            V = V[first[order]]
            F = rank[inverse.reshape(-1)][F]
        kwargs.setdefault("name", p.stem)
        kwargs.setdefault("label", str(p))
        shape = cls(V, F, **kwargs)
        shape.path = p
        return shape

    @classmethod
    def from_trimesh(cls, mesh: Any, **kwargs: Any) -> Shape:
        """Wrap a :class:`trimesh.Trimesh` (its vertices and faces are copied)."""
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), **kwargs)

    # -- basic properties -----------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        """Number of vertices ``n``."""
        return int(self.V.shape[0])

    @property
    def n_faces(self) -> int:
        """Number of triangles ``m``."""
        return int(self.F.shape[0])

    def __repr__(self) -> str:
        label = f"{self.name!r}, " if self.name else ""
        return f"Shape({label}n_vertices={self.n_vertices}, n_faces={self.n_faces})"

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the derived objects of the Rust core (rebuilt when asked for)."""
        state = self.__dict__.copy()
        state["_derived"] = {k: v for k, v in self._derived.items() if k not in _UNPICKLED}
        return state

    @property
    def V_normalized(self) -> np.ndarray:
        """Vertex positions scaled to total area 1, (n, 3) float64."""
        return self.V / np.sqrt(self.area)

    @property
    def edges(self) -> np.ndarray:
        """Unique undirected edges of :meth:`adjacency`, (e, 2) int64, ``e[:, 0] < e[:, 1]``."""
        if "edges" not in self._derived:
            a = sp.triu(self.adjacency(), k=1).tocoo()
            e = np.c_[a.row, a.col].astype(np.int64)
            self._derived["edges"] = e[np.lexsort((e[:, 1], e[:, 0]))]
        return self._derived["edges"]

    def adjacency(self) -> sp.csr_matrix:
        """Vertex adjacency (edge graph) of the surface the spectrum lives on, (n, n) bool CSR.

        Vertices ``i`` and ``j`` are adjacent when their representatives share an
        edge of a kept triangle, so welded copies have the neighbours of the
        vertex they coincide with (and are not adjacent to it); vertices that take
        no part (unreferenced, left-out components) have no neighbours.  On a
        clean mesh this is the edge graph of ``F``.
        """
        if "adj" not in self._derived:
            n = self.n_vertices
            Fw = self._faces
            rows = np.concatenate([Fw[:, 0], Fw[:, 1], Fw[:, 2]])
            cols = np.concatenate([Fw[:, 1], Fw[:, 2], Fw[:, 0]])
            a = sp.coo_matrix((np.ones(len(rows), dtype=bool), (rows, cols)), shape=(n, n))
            a = (a + a.T).tocsr()
            if self._modified:
                ref = np.flatnonzero(self.referenced)
                P = sp.csr_matrix(
                    (np.ones(len(ref), dtype=np.int32), (ref, self.representative[ref])),
                    shape=(n, n),
                )
                a = (P @ a.astype(np.int32) @ P.T).astype(bool).tocsr()
                a.setdiag(False)
                a.eliminate_zeros()
            a.sort_indices()
            self._derived["adj"] = a
        return self._derived["adj"]

    def components(self) -> np.ndarray:
        """Connected-component label of every vertex (of :meth:`adjacency`), (n,) int64."""
        if "comp" not in self._derived:
            _, labels = csgraph.connected_components(self.adjacency(), directed=False)
            self._derived["comp"] = labels.astype(np.int64)
        return self._derived["comp"]

    def oriented_faces(self) -> np.ndarray:
        """The kept (welded) triangles with their winding made consistent per component.

        Faces sharing a manifold edge (exactly two triangles on it) must traverse
        it in opposite directions; within each connected set of such faces, the
        faces that disagree with most of the area are reversed.  Warns with
        :class:`ShapeWarning` when some were, and when a component is not
        orientable (a Möbius strip: no consistent winding exists).

        Returns
        -------
        (m', 3) int64
            Triangles in representative vertex ids (``m'`` ≤ ``m``: zero-area,
            duplicate and left-out faces removed).
        """
        if "oriented" not in self._derived:
            F, n_flip, n_bad = _orient(self._faces, face_areas(self.V, self._faces))
            if n_flip:
                warnings.warn(
                    f"{self._label}: {n_flip} of {len(F)} faces were wound against their "
                    "neighbours; the winding was made consistent per component for the "
                    "vertex normals of the orientation test (F is unchanged)",
                    ShapeWarning,
                    stacklevel=3,
                )
            if n_bad:
                warnings.warn(
                    f"{self._label}: {n_bad} faces lie on non-orientable components; their "
                    "normals, and so the orientation (flip) test there, are unreliable",
                    ShapeWarning,
                    stacklevel=3,
                )
            self._derived["oriented"] = F
        return self._derived["oriented"]

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals, (n, 3) float64, of :meth:`oriented_faces`.

        Welded copies get the normal of their representative; vertices that take no
        part get zero.
        """
        if "normals" not in self._derived:
            V, F = self.V, self.oriented_faces()
            fn = face_normals(V, F)
            # every face's normal added at its corners, corner 0 of every face first:
            # bincount adds in its input's order, the sums of np.add.at per corner
            # (bit for bit), 10x faster on a million faces
            at = F.T.reshape(-1)
            vn = np.stack(
                [np.bincount(at, weights=np.tile(fn[:, d], 3), minlength=len(V)) for d in range(3)],
                axis=1,
            )
            vn = vn[self.representative]
            norm = np.linalg.norm(vn, axis=1, keepdims=True)
            self._derived["normals"] = vn / np.where(norm > 0, norm, 1.0)
        return self._derived["normals"]

    def laplacian(self) -> tuple[sp.csr_matrix, sp.dia_matrix]:
        """Cotangent stiffness ``L`` and lumped mass ``M`` of the area-normalised shape.

        Built on the kept, welded triangles: the rows and columns of vertices that
        take no part, and of welded copies, are zero (their mass too).
        """
        if "lap" not in self._derived:
            Vn = self.V_normalized
            if self._n_degenerate:
                warnings.warn(
                    f"{self._label}: {self._n_degenerate} zero-area triangles were skipped "
                    "in the Laplacian",
                    ShapeWarning,
                    stacklevel=2,
                )
            if self.laplacian_type == "robust":
                self._derived["lap"] = _robust_laplacian(Vn, self._faces, self._active, self._label)
            else:  # the plain cotangent Laplacian when there are no holes
                self._derived["lap"] = filled_laplacian(Vn, self._faces, self.holes)
        return self._derived["lap"]

    @property
    def holes(self) -> list[np.ndarray]:
        """The boundary loops that the cotangent Laplacian closes (vertex ids, in order).

        Loops at most :data:`hkmatch.laplacian.HOLE_PERIMETER` sqrt(area) long are
        holes: :meth:`laplacian` closes each with a fan to a virtual centroid vertex,
        eliminated again (:func:`hkmatch.laplacian.filled_laplacian`), so the spectrum
        sees the surface across the hole.  Longer loops are the shape's own boundary
        and stay open.  ``laplacian="robust"`` closes nothing, and ``close_holes=False``
        keeps every loop open (an empty list: the plain cotangent Laplacian).
        """
        if "holes" not in self._derived:
            loops = hole_loops(self.V_normalized, self._faces) if self.close_holes else []
            self._derived["holes"] = loops
        return self._derived["holes"]  # type: ignore[no-any-return]

    # -- spectrum -------------------------------------------------------------------
    def _cache_key(self, k: int, solver: str = "exact") -> str:
        h = hashlib.sha256()
        h.update(f"hkmatch-spectrum-v{_CACHE_VERSION};k={k};".encode())
        if solver != "exact":  # exact spectra keep their old keys
            h.update(f"solver={solver};".encode())
        h.update(self.V.tobytes())
        h.update(b";F;")
        h.update(self.F.tobytes())
        if self.laplacian_type != "cotangent":
            h.update(f";laplacian={self.laplacian_type};".encode())
        if self.laplacian_type == "cotangent" and self.holes:  # closed for the Laplacian
            h.update(b";holes-filled;")
        if self._modified:  # welded, deduplicated or left-out parts: another computation
            h.update(b";welded;")
            h.update(self._faces.tobytes())
        return h.hexdigest()[:32]

    def spectrum(
        self,
        k: int = 100,
        *,
        cache_dir: str | os.PathLike[str] | None = None,
        solver: str | None = None,
        threads: int | None = None,
    ) -> Spectrum:
        """The ``k`` smallest eigenpairs of the cotangent Laplacian, cached.

        Parameters
        ----------
        k : int
            Number of eigenpairs; must be smaller than the number of referenced vertices.
        cache_dir : str or Path, optional
            Directory of the disk cache; defaults to the shape's ``cache_dir``, then to
            the ``HKMATCH_CACHE`` environment variable.  Files are keyed by a hash of
            ``V``, ``F``, ``k`` and the solver, written atomically and ignored (with a
            warning) when unreadable.
        solver : {"auto", "fast", "exact"}, optional
            ``"fast"``: the multilevel subspace iteration of ``hkmatch._eigen``
            (eigenvalues within 1e-3 relative, checked by a residual test on every
            pair; when the test fails it falls back to the exact solve with a
            :class:`ShapeWarning`).  ``"exact"``: shift-invert Lanczos (scipy
            ``eigsh``).  ``"auto"`` (default): fast from 8000 referenced vertices
            on, exact below.  Default: the shape's ``eigensolver``, then the
            ``HKMATCH_EIGENSOLVER`` environment variable, then ``"auto"``.
            Spectra of different solvers are cached apart and never mixed.
        threads : int, optional
            Thread budget (validated; the eigensolve runs its BLAS/LAPACK calls on
            one thread whatever the budget, so that it neither oversubscribes a
            loaded machine nor depends on the thread count).

        Returns
        -------
        Spectrum
        """
        k = _check_k(k, self)
        solver = self._resolve_solver(solver)
        key = (k, solver)
        if key in self._spectra:
            return self._spectra[key]
        for (kk, sv), s in self._spectra.items():  # a larger cached spectrum serves a smaller k
            if kk > k and sv == solver:
                spec = Spectrum(
                    s.evals[:k].copy(), np.ascontiguousarray(s.evecs[:, :k]), min(s.n_zero, k)
                )
                self._spectra[key] = spec
                return spec
        directory = cache_dir or self.cache_dir or os.environ.get("HKMATCH_CACHE") or None
        name = f"spectrum-{self._cache_key(k, solver)}.npz"
        path = Path(directory) / name if directory else None
        cached = _read_cache(path, self) if path is not None else None
        if cached is None:
            from . import _threads

            # one BLAS thread whatever the budget: the eigensolves are dominated by
            # sparse solves, multithreaded BLAS spins against other processes (5x
            # slower with a second busy process on 2 cores) and its reductions would
            # make the spectrum depend on the thread count
            budget = _threads.check(threads) or _threads.current()
            with _threads.serial_blas():
                spec = self._compute_spectrum(k, solver, threads=budget)
            if path is not None:
                _write_cache(path, spec)
        else:
            spec = cached
        self._spectra[key] = spec
        return spec

    def _resolve_solver(self, solver: str | None) -> str:
        """The solver actually used: "fast" or "exact" (see :meth:`spectrum`)."""
        choice = solver or self.eigensolver or os.environ.get("HKMATCH_EIGENSOLVER") or "auto"
        if choice not in _SOLVERS:
            raise InputError(
                f"`solver` must be one of {', '.join(map(repr, _SOLVERS))}, got {choice!r}"
            )
        if choice == "auto":
            return "fast" if int(self._active.sum()) >= _FAST_MIN else "exact"
        return choice

    def _compute_spectrum(
        self, k: int, solver: str = "exact", *, threads: int | None = None
    ) -> Spectrum:
        L, M = self.laplacian()
        act = np.flatnonzero(self._active)
        if len(act) < self.n_vertices:
            L = L[act][:, act]
            M = sp.diags(M.diagonal()[act])
        evals, evecs = _eigensolve(L, M, k, self._label, fast=solver == "fast", threads=threads)
        order = np.argsort(evals)
        evals = np.clip(evals[order], 0.0, None)
        evecs = evecs[:, order]
        if len(act) < self.n_vertices:
            full = np.zeros((self.n_vertices, k))
            full[act] = evecs
            # welded copies take the row of their representative
            copies = np.flatnonzero(self.referenced & ~self._active)
            full[copies] = full[self.representative[copies]]
            evecs = full
        n_comp = int(np.unique(self._face_comp).size)
        if n_comp > 1:
            warnings.warn(
                f"{self._label}: the mesh has {n_comp} connected components; heat "
                "does not cross components, so a component without a landmark is matched "
                "by its heat kernel signature alone",
                ShapeWarning,
                stacklevel=3,
            )
        # eigenvalues that are zero up to solver noise: one per component
        tol = 1e-8 * max(float(evals[-1]), 1.0)
        n_zero = max(int(np.count_nonzero(evals <= tol)), min(n_comp, k))
        return Spectrum(evals, np.ascontiguousarray(evecs), n_zero)


#: shift of the shift-invert eigensolve, and the safer one of its retry (area-1 shape,
#: where λ_1 is O(10)); a larger |σ| keeps ``L - σM`` further from singular
_SIGMA = -1e-5
_SIGMA_RETRY = -1e-2


def eigensolve_bytes(n: int, k: int) -> int:
    """Estimated peak memory (bytes) of the sparse eigensolve of ``n`` vertices, ``k`` pairs.

    Fitted on this project's machine (scipy ``eigsh`` shift-invert, SuperLU):
    the factor of ``L - σM`` grows a little faster than ``n`` (about
    ``1000 + 250 log2(n / 1000)`` bytes per vertex), the Lanczos basis and the
    eigenvectors take about ``32 k`` bytes per vertex.  Measured peaks above the
    Laplacian: 47, 200 and 940 MiB at 10k, 41k and 164k vertices (k = 100; 112
    MiB at 41k, k = 30); the estimate gives 49, 216, 944 and 129 MiB.
    """
    per_vertex = 1000.0 + 250.0 * max(float(np.log2(max(n, 1) / 1000.0)), 0.0) + 32.0 * k
    return int(n * per_vertex)


def available_memory() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes (None where it cannot be read)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _check_memory(n: int, k: int, label: str) -> None:
    """Refuse an eigensolve that would not fit in the available memory (before it starts)."""
    need = eigensolve_bytes(n, k)
    have = available_memory()
    if have is None or need <= have:
        return
    fits = next((kk for kk in range(k - 1, 1, -1) if eigensolve_bytes(n, kk) <= have), None)
    hint = (
        f"use a smaller `k` (k={fits} would need {_size(eigensolve_bytes(n, fits))})"
        if fits is not None
        else "even k=2 does not fit: use a coarser mesh (decimate it) or more memory"
    )
    raise InputError(
        f"{label}: the eigensolve of {n} vertices with k={k} needs about "
        f"{_size(need)} but only {_size(have)} of memory are available; {hint}"
    )


def _size(n_bytes: float) -> str:
    """A byte count for messages: ``'3.2 GiB'``, ``'740 MiB'``."""
    if n_bytes >= 2.0**30:
        return f"{n_bytes / 2.0**30:.1f} GiB"
    return f"{n_bytes / 2.0**20:.0f} MiB" if n_bytes >= 2.0**20 else f"{n_bytes / 1024:.0f} KiB"


def _eigensolve(
    L: sp.spmatrix,
    M: sp.spmatrix,
    k: int,
    label: str,
    *,
    fast: bool = False,
    threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest pairs of ``L φ = λ M φ`` (dense below ``_DENSE_LIMIT``).

    With ``fast``, the multilevel subspace iteration of :mod:`hkmatch._eigen` is
    tried first; when its residual test fails the exact solve follows, with a
    :class:`ShapeWarning`.

    A failure (no convergence, a singular factorisation) is retried once with a
    safer setting (a larger shift and more Lanczos vectors and iterations; for
    the dense solver the symmetrically scaled standard problem), then reported
    as an :class:`InputError` naming the shape.
    """
    n = L.shape[0]
    errors: list[str] = []
    if n <= _DENSE_LIMIT:
        try:
            return scipy.linalg.eigh(L.toarray(), M.toarray(), subset_by_index=(0, k - 1))
        except (np.linalg.LinAlgError, ValueError) as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
        try:
            d = 1.0 / np.sqrt(M.diagonal())
            A = d[:, None] * L.toarray() * d[None, :]
            w, psi = scipy.linalg.eigh((A + A.T) / 2, subset_by_index=(0, k - 1))
            if np.all(np.isfinite(w)) and np.all(np.isfinite(psi)):
                return w, d[:, None] * psi
            errors.append("non-finite eigenpairs")
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
        raise InputError(
            f"{label}: the eigensolver failed for k={k} ({'; then '.join(errors)}); check the "
            "mesh for tiny components or degenerate triangles"
        )
    if fast:
        from ._eigen import NotConverged, fast_eigensolve

        try:
            res = fast_eigensolve(L, M.diagonal(), k, threads=threads)
            return res.evals, res.evecs
        except (NotConverged, ImportError) as exc:
            why = "did not reach its tolerance" if isinstance(exc, NotConverged) else "is missing"
            warnings.warn(
                f"{label}: the fast eigensolver {why} ({exc}); "
                "falling back to the exact shift-invert solve",
                ShapeWarning,
                stacklevel=4,
            )
    _check_memory(n, k, label)
    rng = np.random.default_rng(0)
    v0 = rng.standard_normal(n)
    Lc, Mc = L.tocsc(), M.tocsc()
    attempts = [
        {"sigma": _SIGMA},
        {"sigma": _SIGMA_RETRY, "ncv": min(n - 1, max(4 * k + 1, 40)), "maxiter": 100 * n},
    ]
    for opts in attempts:
        # shift-invert Lanczos around a small negative shift, so L - σM is positive
        # definite; the shape has area 1, so σ is scale-free (λ_1 is O(10) there)
        try:
            evals, evecs = spla.eigsh(Lc, k=k, M=Mc, which="LM", v0=v0, **opts)
        except (spla.ArpackNoConvergence, spla.ArpackError, RuntimeError, ValueError) as exc:
            errors.append(
                f"σ={opts['sigma']:g}: {type(exc).__name__}: {' '.join(str(exc).split())}"
            )
            continue
        if np.all(np.isfinite(evals)) and np.all(np.isfinite(evecs)):
            return evals, evecs
        errors.append(f"σ={opts['sigma']:g}: non-finite eigenpairs")
    raise InputError(
        f"{label}: the eigensolver failed for k={k} ({'; then '.join(errors)}); try a smaller "
        "`k`, or check the mesh for tiny components or degenerate triangles"
    )


def _robust_laplacian(
    V: np.ndarray, faces: np.ndarray, active: np.ndarray, label: str
) -> tuple[sp.csr_matrix, sp.dia_matrix]:
    """Intrinsic Delaunay (tufted) Laplacian and mass on the active vertices, embedded in n × n."""
    try:
        import robust_laplacian  # type: ignore[import-untyped,import-not-found,unused-ignore]
    except ImportError:
        raise InputError(
            f"{label}: laplacian='robust' needs the optional robust-laplacian package "
            "(pip install robust-laplacian)"
        ) from None
    n = len(V)
    act = np.flatnonzero(active)
    pos = np.full(n, -1, dtype=np.int64)
    pos[act] = np.arange(len(act))
    Lc, Mc = robust_laplacian.mesh_laplacian(
        np.ascontiguousarray(V[act]), np.ascontiguousarray(pos[faces])
    )
    P = sp.csr_matrix((np.ones(len(act)), (act, np.arange(len(act)))), shape=(n, len(act)))
    L = (P @ sp.csr_matrix(Lc) @ P.T).tocsr()
    L.sum_duplicates()
    return L, sp.diags(P @ np.asarray(Mc.diagonal(), dtype=np.float64))


def _orient(F: np.ndarray, areas: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Consistent winding per edge-connected set of faces; see :meth:`Shape.oriented_faces`.

    Returns the re-wound faces, how many were reversed and how many lie on
    non-orientable parts (left as they were).
    """
    m = len(F)
    if m == 0:
        return F, 0, 0
    # half-edges a -> b of every face (half-edge h belongs to face h // 3), keyed by the
    # undirected edge lo * n + hi: one stable sort of one key (the order of a lexsort on
    # (lo, hi), 2.6x faster on a 500k-vertex mesh stored out of order)
    a = F.reshape(-1)
    b = F[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)
    key = lo * (int(hi.max()) + 1) + hi  # below 2⁶² for any 2³¹ vertex ids
    order = np.argsort(key, kind="stable")
    key, face, forward = key[order], order // 3, (a < b)[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    size = np.diff(np.r_[first, len(key)])
    pair = first[size == 2]  # manifold edges: exactly two faces
    f, g = face[pair], face[pair + 1]
    same = forward[pair] == forward[pair + 1]  # traversed the same way: inconsistent
    # signed graph on 2m nodes (face, face reversed): consistent neighbours join
    # f~g and f'~g', inconsistent ones f~g' and f'~g
    u = np.concatenate([f, f + m])
    v = np.concatenate([np.where(same, g + m, g), np.where(same, g, g + m)])
    G = sp.csr_matrix((np.ones(len(u), dtype=bool), (u, v)), shape=(2 * m, 2 * m))
    _, lab = csgraph.connected_components(G, directed=True, connection="weak")
    # edge-connected face sets (ignoring winding): a face and its reversal are in one
    # component of the signed graph or in a component and its mirror, so the smaller
    # of their two labels names the set
    comp = np.unique(np.minimum(lab[:m], lab[m:]), return_inverse=True)[1].reshape(-1)
    return _wind(F, areas, lab, comp)


def _wind(
    F: np.ndarray, areas: np.ndarray, lab: np.ndarray, comp: np.ndarray
) -> tuple[np.ndarray, int, int]:
    """The area vote of :func:`_orient`: each edge-connected set keeps its major winding.

    ``lab`` labels the components of the signed face graph (face ``f`` is node ``f``, its
    reversal node ``f + m``), ``comp`` the edge-connected sets numbered from 0; the result
    does not depend on how either is numbered.
    """
    m = len(F)
    bad_comp = np.zeros(int(comp.max()) + 1, dtype=bool)
    bad_comp[comp[lab[:m] == lab[m:]]] = True
    root = np.zeros(len(bad_comp), dtype=np.int64)
    root[comp[::-1]] = np.arange(m)[::-1]  # the first face of every set
    rel = lab[:m] != lab[root[comp]]  # wound against the set's first face
    flipped_area = np.bincount(comp, weights=np.where(rel, areas, 0.0), minlength=len(root))
    kept_area = np.bincount(comp, weights=np.where(rel, 0.0, areas), minlength=len(root))
    flip = rel ^ (flipped_area > kept_area)[comp]
    flip &= ~bad_comp[comp]
    out = F.copy()
    out[flip] = out[flip][:, ::-1]
    return out, int(np.count_nonzero(flip)), int(np.count_nonzero(bad_comp[comp]))


#: bytes read from the start of a file to check its header
_HEAD_BYTES = 1 << 16
_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip


@dataclass
class _FileInfo:
    """What the header check learnt about a mesh file."""

    kind: str  # "OFF", "binary PLY", ... for messages
    vertices: int | None = None  # declared vertex count
    faces: int | None = None  # declared face count
    text: str | None = None  # the file decoded as latin-1 when it is not UTF-8


def _too_short(p: Path, what: str, need: int, size: int) -> InputError:
    return InputError(
        f"{p}: declares {what}, which needs at least {need} bytes, but the file has "
        f"{size} bytes (truncated, or a corrupt header)"
    )


def _precheck(p: Path) -> _FileInfo:
    """Check a mesh file's header against its size before any parser allocates memory.

    Declared counts are bounded by the smallest number of bytes each vertex or
    face needs in that format, so a corrupt count (``2**31`` vertices in a
    300-byte file) is refused here.  Raises :class:`InputError` naming the file.
    """
    suffix = p.suffix.lower()
    try:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            head = fh.read(_HEAD_BYTES)
    except OSError as exc:
        raise InputError(f"{p}: cannot be read ({exc.strerror or exc})") from None
    if not head.strip():
        raise InputError(f"{p}: the file is empty ({size} bytes)")
    if suffix in (".off", ".obj"):
        fmt = suffix[1:].upper()
        info = _FileInfo(fmt)
        if b"\0" in head:
            raise InputError(
                f"{p}: is a binary file, not a text {fmt} file (NUL byte at offset "
                f"{head.index(bytes(1))})"
            )
        try:
            head.decode("utf-8")
            data = None
        except UnicodeDecodeError as exc:
            if exc.start < len(head) - 4:  # not only a character cut at the 64k boundary
                data = p.read_bytes()
            else:
                data = None
        if data is not None:
            try:
                data.decode("utf-8")
            except UnicodeDecodeError:
                info.text = data.decode("latin-1")
        if suffix == ".obj":
            whole = data if data is not None else p.read_bytes()
            info.faces = len(re.findall(rb"(?m)^[ \t]*f[ \t]", whole))
            return info
        text = head.decode("latin-1")
        tokens = [t for line in text.splitlines() for t in line.split("#", 1)[0].split()]
        if tokens and tokens[0].upper().endswith("OFF"):
            tokens = tokens[1:]
        counts: list[int] = []
        for t in tokens[:2]:
            try:
                counts.append(int(t))
            except ValueError:
                break
        if len(counts) == 2:
            nv, nf = counts
            if nv < 0 or nf < 0:
                raise InputError(f"{p}: negative vertex or face count ({nv} vertices, {nf} faces)")
            # a vertex is at least "0 0 0\n" (6 bytes), a face "3 0 0 0\n" (8 bytes)
            need = 6 * nv + 8 * nf
            if need > size:
                raise _too_short(p, f"{nv} vertices and {nf} faces", need, size)
            info.vertices, info.faces = nv, nf
        return info
    if suffix == ".ply":
        return _precheck_ply(p, head, size)
    return _precheck_stl(p, head, size)


def _precheck_ply(p: Path, head: bytes, size: int) -> _FileInfo:
    info = _FileInfo("PLY")
    end = re.search(rb"end_header[ \t]*\r?\n", head)
    if not head.startswith(b"ply") or end is None:
        raise InputError(
            f"{p}: is not a PLY file (it must start with 'ply' and have an 'end_header' line "
            f"in its first {_HEAD_BYTES} bytes)"
        )
    lines = head[: end.start()].decode("latin-1").splitlines()
    fmt = next((ln.split()[1] for ln in lines if ln.startswith("format ") and ln.split()[1:]), "")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{p}: unknown PLY format {fmt!r} (ascii or binary_*_endian)")
    binary = fmt != "ascii"
    info.kind = f"{'binary' if binary else 'ascii'} PLY"
    elements: list[list[Any]] = []  # [name, count, min bytes per row]
    for ln in lines[1:]:
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "element":
            try:
                count = int(parts[2])
            except (IndexError, ValueError):
                raise InputError(f"{p}: malformed PLY header line {ln.strip()!r}") from None
            if count < 0:
                raise InputError(f"{p}: negative element count in PLY header ({ln.strip()!r})")
            elements.append([parts[1], count, 0])
        elif parts[0] == "property" and elements:
            if len(parts) < 3 or (parts[1] == "list" and len(parts) < 5):
                raise InputError(f"{p}: malformed PLY header line {ln.strip()!r}")
            if parts[1] == "list":
                # the length field plus (at least) three entries for a face
                n = 3 if elements[-1][0] == "face" else 0
                row = _PLY_SIZES.get(parts[2], 1) + n * _PLY_SIZES.get(parts[3], 1)
                elements[-1][2] += row if binary else 2 * (1 + n)
            else:
                elements[-1][2] += _PLY_SIZES.get(parts[-2], 1) if binary else 2
    body = size - end.end()
    need = sum(count * row for _, count, row in elements)
    if need > body:
        what = ", ".join(f"{count} {name!r} elements" for name, count, _ in elements)
        raise _too_short(p, what, need + end.end(), size)
    counts = {name: count for name, count, _ in elements}
    info.vertices = counts.get("vertex")
    info.faces = counts.get("face", 0)
    return info


def _precheck_stl(p: Path, head: bytes, size: int) -> _FileInfo:
    if size >= 84:
        (count,) = struct.unpack("<I", head[80:84])
        if 84 + 50 * count == size:
            return _FileInfo("binary STL", faces=None)
    if head.lstrip().lower().startswith(b"solid"):
        if b"\0" in head:
            raise InputError(
                f"{p}: starts like an ASCII STL ('solid') but holds binary data, and is not "
                "a binary STL of the right length either"
            )
        return _FileInfo("ASCII STL")
    if size < 84:
        raise InputError(
            f"{p}: is neither an ASCII STL (starting with 'solid') nor a binary STL "
            f"(at least 84 bytes; the file has {size})"
        )
    (count,) = struct.unpack("<I", head[80:84])
    raise InputError(
        f"{p}: is not a valid binary STL: its header declares {count} triangles "
        f"({84 + 50 * count} bytes) but the file has {size} bytes (truncated or corrupt)"
    )


def _check_k(k: Any, shape: Shape) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise InputError(f"`k` must be an integer, got {k!r}")
    k = int(k)
    n_ref = int(shape._active.sum())
    if k < 2:
        raise InputError(f"`k` must be at least 2, got {k}")
    if k >= n_ref:
        raise InputError(
            f"`k`={k} is too large for {shape._label}: it must be smaller than "
            f"the number of (referenced) vertices, {n_ref}"
        )
    return k


def _read_cache(path: Path, shape: Shape) -> Spectrum | None:
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            evals = np.array(z["evals"], dtype=np.float64)
            evecs = np.ascontiguousarray(z["evecs"], dtype=np.float64)
            n_zero = int(z["n_zero"])
        if evecs.shape != (shape.n_vertices, evals.shape[0]) or not np.all(np.isfinite(evecs)):
            raise ValueError("wrong shape or non-finite values")
        return Spectrum(evals, evecs, n_zero)
    except Exception as exc:
        warnings.warn(
            f"ignoring unreadable spectrum cache file {path} ({exc}); recomputing",
            ShapeWarning,
            stacklevel=3,
        )
        return None


def _write_cache(path: Path, spec: Spectrum) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".spectrum-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, evals=spec.evals, evecs=spec.evecs, n_zero=np.int64(spec.n_zero))
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a shared cache must be readable
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


ShapeLike = Union[Shape, str, "os.PathLike[str]", tuple, Any]


def as_shape(obj: Any, name: str = "shape", **kwargs: Any) -> Shape:
    """Turn a path, a :class:`trimesh.Trimesh`, a ``(V, F)`` pair or a Shape into a Shape.

    Parameters
    ----------
    obj : Shape, str, Path, trimesh.Trimesh or (V, F)
        The mesh.
    name : str
        The argument's name, used in error messages.
    """
    if isinstance(obj, Shape):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        return Shape.load(obj, **kwargs)
    if isinstance(obj, (tuple, list)) and len(obj) == 2:
        kwargs.setdefault("name", name)
        return Shape(obj[0], obj[1], **kwargs)
    if hasattr(obj, "vertices") and hasattr(obj, "faces"):
        kwargs.setdefault("name", name)
        return Shape.from_trimesh(obj, **kwargs)
    raise InputError(
        f"`{name}` must be a path, a trimesh.Trimesh, a (V, F) pair or an hkmatch.Shape, "
        f"got {type(obj).__name__}"
    )


def _per_spectrum(shape: Shape, spectrum: Spectrum, key: str, build: Any) -> Any:
    """``build()``, once per shape, ``key`` and spectrum (shape-only).

    Built again when the shape's spectrum is another object than the one it was built on.
    """
    got = shape._derived.get(key)
    if got is None or got[0] is not spectrum:
        got = shape._derived[key] = (spectrum, build())
    return got[1]


def outward_normals(shape: Shape) -> np.ndarray:
    """Vertex normals oriented so that every component encloses a positive volume.

    The winding is first made consistent per component (:meth:`Shape.oriented_faces`);
    a component wound inwards would otherwise report mirrored orientations.  For
    open components the signed volume about the component's centroid still tells
    the dominant winding.
    """
    if "outward" not in shape._derived:
        F = shape.oriented_faces()
        n = shape.vertex_normals()
        comp = shape._face_comp
        n_comp = int(comp.max()) + 1 if len(comp) else 0
        # centroid of each component's vertices, then its signed volume about it
        vcomp = np.full(shape.n_vertices, -1, dtype=np.int64)
        vcomp[F.ravel()] = np.repeat(comp, 3)
        act = np.flatnonzero(vcomp >= 0)
        cnt = np.bincount(vcomp[act], minlength=n_comp).astype(np.float64)
        cen = (
            np.stack(
                [
                    np.bincount(vcomp[act], weights=shape.V[act, c], minlength=n_comp)
                    for c in range(3)
                ],
                axis=1,
            )
            / np.maximum(cnt, 1.0)[:, None]
        )
        P = shape.V[F] - cen[comp][:, None, :]
        vol = np.einsum("ij,ij->i", P[:, 0], np.cross(P[:, 1], P[:, 2]))
        sign = np.where(np.bincount(comp, weights=vol, minlength=n_comp) < 0, -1.0, 1.0)
        vsign = np.ones(shape.n_vertices)
        rc = vcomp[shape.representative]
        vsign[rc >= 0] = sign[rc[rc >= 0]]
        shape._derived["outward"] = n * vsign[:, None]
    return shape._derived["outward"]
