"""Pictures of correspondences and errors, drawn headless.

Everything here uses matplotlib's object API (``matplotlib.figure.Figure`` with the
Agg canvas): no pyplot, no GUI backend, no global state, so it is safe in threads,
servers and on machines without a display.  matplotlib is imported only when a
picture is drawn.

The meshes are rasterised by a small vectorised z-buffer (numpy; no Python loop over
faces), so the cost grows with the number of faces and of covered pixels, not with a
per-polygon drawing call: a 500k-vertex mesh renders in a few seconds.  Each shape is
scaled to area 1 and drawn in the camera frame of the *source* (its principal axes,
snapped to the coordinate axes when they nearly agree): meshes that share a
coordinate frame, as the poses of a benchmark set do, are seen from the same side.
The frame is a proper rotation, so a picture is never mirrored.

``views`` name the side the shape is seen from: ``"front"``, ``"back"``, ``"left"``,
``"right"``, ``"top"``, ``"bottom"``, or ``(azimuth, elevation)`` in degrees.  They are
relative to that frame, not to the anatomy: ``"front"`` looks along the source's
thinnest principal direction with its longest one upright, which may show a person's
back; the default draws both sides.
"""

from __future__ import annotations

import os
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np

from ._atomic import write_atomic
from .laplacian import face_normals, mass_matrix
from .shape import InputError, Shape, as_shape

__all__ = [
    "VIEWS",
    "camera_frame",
    "check_picture",
    "correspondence",
    "error",
    "position_colors",
]

#: named views as (azimuth, elevation) in degrees about the source's camera frame
VIEWS: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "back": (180.0, 0.0),
    "left": (90.0, 0.0),
    "right": (-90.0, 0.0),
    "top": (0.0, 90.0),
    "bottom": (0.0, -90.0),
}
#: colour of vertices that take no part in the map
UNMATCHED = np.array([0.6, 0.6, 0.6])
#: samples per pixel along each axis (anti-aliasing)
SUPERSAMPLE = 2
#: pixel samples processed at once by the rasteriser (bounds its memory)
_CHUNK = 1 << 21
_TITLE_PX = 26
_LIGHT = np.array([-0.35, 0.45, 1.0]) / np.linalg.norm([-0.35, 0.45, 1.0])

View = Union[str, Sequence[float]]


# -- inputs ---------------------------------------------------------------------------
def _matplotlib() -> tuple[Any, Any]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - matplotlib is a dependency
        raise ImportError(
            "drawing pictures needs matplotlib, which is not installed (pip install matplotlib)"
        ) from exc
    return Figure, FigureCanvasAgg


def _views(views: Any) -> list[tuple[str, tuple[float, float]]]:
    if isinstance(views, str) or (
        isinstance(views, (tuple, list))
        and len(views) == 2
        and all(isinstance(v, (int, float, np.number)) for v in views)
    ):
        views = [views]
    out = []
    try:
        items = list(views)
    except TypeError:
        raise InputError(f"`views` must be a list of view names or angles, got {views!r}") from None
    if not items:
        raise InputError("`views` must name at least one view")
    for v in items:
        if isinstance(v, str):
            if v not in VIEWS:
                raise InputError(
                    f"`views`: unknown view {v!r} (use one of {', '.join(VIEWS)} or "
                    "(azimuth, elevation) in degrees)"
                )
            out.append((v, VIEWS[v]))
        else:
            try:
                az, el = (float(x) for x in v)
            except (TypeError, ValueError):
                raise InputError(
                    f"`views`: each view is a name or (azimuth, elevation) in degrees, got {v!r}"
                ) from None
            if not (np.isfinite(az) and np.isfinite(el)):
                raise InputError(f"`views`: angles must be finite, got {v!r}")
            out.append((f"az {az:g}, el {el:g}", (az, el)))
    return out


def _size(size: Any, default: tuple[int, int]) -> tuple[int, int]:
    if size is None:
        return default
    try:
        w, h = size
    except (TypeError, ValueError):
        raise InputError(f"`size` must be (width, height) in pixels, got {size!r}") from None
    ok = all(
        isinstance(x, (int, np.integer)) and not isinstance(x, bool) and 64 <= x <= 8000
        for x in (w, h)
    )
    if not ok:
        raise InputError(f"`size` must be two integers in 64..8000 (pixels), got {size!r}")
    return int(w), int(h)


def _out_path(path: Any) -> Path:
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise InputError(f"{p}: pictures are written as PNG; the file name must end in .png")
    directory = p.parent if str(p.parent) else Path(".")
    if not directory.is_dir():
        raise InputError(f"{p}: the folder {directory} does not exist")
    return p


def _map(mapping: Any, n_source: int, n_target: int) -> np.ndarray:
    from .evaluate import _ids

    m = _ids(mapping, "map", n_target, allow_unmatched=True)
    if m.shape[0] != n_source:
        raise InputError(
            f"`map` must have one entry per source vertex ({n_source}), got {m.shape[0]}"
        )
    return m


def _rotation(R: Any) -> np.ndarray:
    a = np.asarray(R, dtype=np.float64)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise InputError(f"`target_rotation` must be a finite (3, 3) array, got shape {a.shape}")
    if not np.allclose(a @ a.T, np.eye(3), atol=1e-6) or np.linalg.det(a) < 0:
        raise InputError(
            "`target_rotation` must be a proper rotation (orthonormal, determinant +1); "
            "a reflection would hide a flipped map"
        )
    return a


# -- geometry -------------------------------------------------------------------------
#: per Shape: (V, F) it was computed from, vertex areas, used-vertex ids, centre
_GEOMETRY: weakref.WeakKeyDictionary[Shape, tuple[Any, ...]] = weakref.WeakKeyDictionary()


def _geometry(shape: Shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex areas, ids of the vertices some triangle uses, area-weighted centre."""
    hit = _GEOMETRY.get(shape)
    if hit is not None and hit[0] is shape.V and hit[1] is shape.F:
        return hit[2], hit[3], hit[4]
    V, F = shape.V, shape.F
    w = mass_matrix(V, F).diagonal()  # the lumped vertex areas
    mask = np.zeros(shape.n_vertices, dtype=bool)
    mask[F.ravel()] = True
    used = np.flatnonzero(mask)
    centre = np.asarray((V * w[:, None]).sum(axis=0) / w.sum())
    _GEOMETRY[shape] = (V, F, w, used, centre)
    return w, used, centre


def _vertex_areas(shape: Shape) -> np.ndarray:
    return _geometry(shape)[0]


def _centre(shape: Shape) -> np.ndarray:
    return _geometry(shape)[2]


def _used(shape: Shape) -> np.ndarray:
    return _geometry(shape)[1]


_AXES = {
    f"{sign}{ax}": (j, 1.0 if sign == "" else -1.0)
    for j, ax in enumerate("xyz")
    for sign in ("", "-", "+")
}


def _up(up: Any) -> np.ndarray | None:
    if up is None:
        return None
    if not isinstance(up, str) or up.lower() not in _AXES:
        raise InputError(
            f"`up` must be one of x, y, z, -x, -y, -z (or None: automatic), got {up!r}"
        )
    j, sign = _AXES[up.lower()]
    e = np.zeros(3)
    e[j] = sign
    return e


def camera_frame(shape: Shape, up: str | None = None) -> np.ndarray:
    """Rows: screen right, screen up, towards the viewer; a proper rotation.

    Up is ``up`` (a coordinate axis, e.g. ``"z"``) or else the longest principal axis;
    right is the longest principal direction across it.  Each is snapped to a
    coordinate axis (positive direction) when within about 25 degrees of it.
    """
    w = _vertex_areas(shape)
    X = shape.V - _centre(shape)
    C = (X * w[:, None]).T @ X

    def snap(a: np.ndarray) -> np.ndarray:
        j = int(np.argmax(np.abs(a)))
        if abs(a[j]) > 0.9:
            e = np.zeros(3)
            e[j] = 1.0
            return e
        s = np.sum(w * (X @ a) ** 3)  # skewness decides the sign otherwise
        return a if s >= 0 else -a

    given = _up(up)
    if given is None:
        up_v = snap(np.linalg.eigh(C)[1][:, 2])
    else:
        up_v = given
    P = np.eye(3) - np.outer(up_v, up_v)
    right = np.linalg.eigh(P @ C @ P)[1][:, 2]
    right = snap(right - (right @ up_v) * up_v)
    right = right - (right @ up_v) * up_v
    right /= np.linalg.norm(right)
    toward = np.cross(right, up_v)
    return np.stack([right, up_v, toward])


def _fit_rotation(moving: Any, fixed: Any) -> np.ndarray:
    """Proper rotation ``R`` with ``R @ (moving_i - mean) ≈ c (fixed_i - mean)`` (Kabsch).

    For drawing a target stored in another frame, from a correspondence known to be
    right (a ground truth), never from the map being judged.
    """
    a = np.asarray(moving, dtype=np.float64)
    b = np.asarray(fixed, dtype=np.float64)
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
    return np.asarray(Vt.T @ np.diag([1.0, 1.0, d]) @ U.T)


def _view_rotation(az: float, el: float) -> np.ndarray:
    a, e = np.radians(az), np.radians(el)
    ry = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return np.asarray(rx @ ry)


def _shade(P: np.ndarray, F: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Two-sided Lambert shading with smooth vertex normals, face normals turned to the eye."""
    fn = face_normals(P, F)
    fn *= np.where(fn[:, 2] < 0, -1.0, 1.0)[:, None]
    n = P.shape[0]
    acc = [np.bincount(F.ravel(), weights=np.repeat(fn[:, c], 3), minlength=n) for c in range(3)]
    vn = np.stack(acc, axis=1).astype(np.float64)
    norm = np.linalg.norm(vn, axis=1)
    vn = vn / np.where(norm > 0, norm, 1.0)[:, None]
    lam = np.clip(vn @ _LIGHT, 0.0, 1.0)
    spec = np.clip(vn @ (_LIGHT + [0, 0, 1]) / np.linalg.norm(_LIGHT + [0, 0, 1]), 0, 1) ** 24
    shade = 0.4 + 0.6 * lam
    return np.clip(colors * shade[:, None] + 0.12 * spec[:, None], 0.0, 1.0)


def _rasterise(P: np.ndarray, F: np.ndarray, colors: np.ndarray, width: int, height: int):
    """Z-buffer ``F`` at ``P`` (pixels: x right, y down; z towards the viewer).

    Returns an ``(height, width, 3)`` float image on a white background, anti-aliased by
    ``SUPERSAMPLE``² samples per pixel.  Vectorised over faces and pixel samples.
    """
    ss = SUPERSAMPLE
    W, H = width * ss, height * ss
    x, y, z = P[:, 0] * ss, P[:, 1] * ss, P[:, 2]
    fx, fy = x[F], y[F]
    x0, x1, x2 = fx.T
    y0, y1, y2 = fy.T
    area2 = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ix0 = np.maximum(np.ceil(fx.min(axis=1) - 0.5), 0).astype(np.int64)
    ix1 = np.minimum(np.floor(fx.max(axis=1) - 0.5), W - 1).astype(np.int64)
    iy0 = np.maximum(np.ceil(fy.min(axis=1) - 0.5), 0).astype(np.int64)
    iy1 = np.minimum(np.floor(fy.max(axis=1) - 0.5), H - 1).astype(np.int64)
    bw, bh = ix1 - ix0 + 1, iy1 - iy0 + 1
    keep = np.flatnonzero((bw > 0) & (bh > 0) & (np.abs(area2) > 1e-12))
    img = np.ones((H * W, 3))
    zbuf = np.full(H * W, -np.inf)
    if keep.size == 0:
        return img.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    inv = 1.0 / area2[keep]
    # barycentric coordinates as affine functions of the pixel centre
    a0 = (x1 * y2 - x2 * y1)[keep] * inv
    b0 = (y1 - y2)[keep] * inv
    c0 = (x2 - x1)[keep] * inv
    a1 = (x2 * y0 - x0 * y2)[keep] * inv
    b1 = (y2 - y0)[keep] * inv
    c1 = (x0 - x2)[keep] * inv
    fz = z[F[keep]]
    fc = colors[F[keep]]  # (k, 3 corners, 3 channels)
    bwk, ix0k, iy0k = bw[keep], ix0[keep], iy0[keep]
    counts = bwk * bh[keep]
    ends = np.cumsum(counts)
    # chunks of whole faces holding about _CHUNK samples each
    cuts = np.searchsorted(ends, np.arange(_CHUNK, ends[-1], _CHUNK), side="left")
    bounds = np.unique(np.concatenate([[0], cuts + 1, [keep.size]]))
    bounds = bounds[bounds <= keep.size]
    eps = 1e-9
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        c = counts[lo:hi]
        total = int(c.sum())
        if total == 0:
            continue
        rep = np.repeat(np.arange(lo, hi), c)
        start = np.repeat(ends[lo:hi] - c, c)
        off = np.arange(ends[lo] - c[0], ends[lo] - c[0] + total) - start
        px = ix0k[rep] + off % bwk[rep]
        py = iy0k[rep] + off // bwk[rep]
        cx, cy = px + 0.5, py + 0.5
        w0 = a0[rep] + b0[rep] * cx + c0[rep] * cy
        w1 = a1[rep] + b1[rep] * cx + c1[rep] * cy
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -eps) & (w1 >= -eps) & (w2 >= -eps)
        if not inside.any():
            continue
        rep, w0, w1, w2 = rep[inside], w0[inside], w1[inside], w2[inside]
        pix = py[inside] * W + px[inside]
        depth = w0 * fz[rep, 0] + w1 * fz[rep, 1] + w2 * fz[rep, 2]
        order = np.lexsort((-depth, pix))  # per pixel, nearest first (ties: face order)
        ps = pix[order]
        first = order[np.concatenate([[True], ps[1:] != ps[:-1]])]
        p, d = pix[first], depth[first]
        better = d > zbuf[p]
        first, p = first[better], p[better]
        zbuf[p] = d[better]
        r = rep[first]
        img[p] = (
            w0[first, None] * fc[r, 0] + w1[first, None] * fc[r, 1] + w2[first, None] * fc[r, 2]
        )
    return img.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))


class _Scene:
    """One shape, its vertex colours and its rotation into the camera frame."""

    def __init__(self, shape: Shape, colors: np.ndarray, frame: np.ndarray) -> None:
        self.shape = shape
        self.colors = colors
        self.X = (shape.V - _centre(shape)) / np.sqrt(shape.area) @ frame.T

    def project(self, az: float, el: float) -> np.ndarray:
        return np.asarray(self.X @ _view_rotation(az, el).T)

    def extent(self, az: float, el: float) -> tuple[float, float]:
        P = self.project(az, el)[_used(self.shape)]
        ext = P.max(axis=0) - P.min(axis=0)
        return float(max(ext[0], 1e-12)), float(max(ext[1], 1e-12))

    def image(self, az: float, el: float, scale: float, width: int, height: int) -> np.ndarray:
        P = self.project(az, el)
        used = P[_used(self.shape)]
        mid = 0.5 * (used.max(axis=0) + used.min(axis=0))
        S = np.empty_like(P)
        S[:, 0] = (P[:, 0] - mid[0]) * scale + width / 2.0
        S[:, 1] = (mid[1] - P[:, 1]) * scale + height / 2.0
        S[:, 2] = P[:, 2]
        lit = _shade(P, self.shape.F, self.colors)
        return _rasterise(S, self.shape.F, lit, width, height)


# -- colours --------------------------------------------------------------------------
def position_colors(shape: Any, frame: Any = None) -> np.ndarray:
    """Smooth colours from position: rank-normalised camera-frame coordinates as RGB.

    Red grows to the right, green upwards, blue towards the viewer of the front view,
    so a left-right flip swaps red, an up-down or front-back confusion green or blue.

    Parameters
    ----------
    shape : Shape, path, trimesh.Trimesh or (V, F)
        The mesh.
    frame : (3, 3) float64, optional
        Rows right, up, towards the viewer (default: the shape's own camera frame).

    Returns
    -------
    (n, 3) float64
        RGB in [0, 1] per vertex.
    """
    sh = as_shape(shape, "shape")
    R = camera_frame(sh) if frame is None else np.asarray(frame, dtype=np.float64)
    X = (sh.V - _centre(sh)) @ R.T
    used = np.zeros(sh.n_vertices, dtype=bool)
    used[sh.F.ravel()] = True
    out = np.full((sh.n_vertices, 3), 0.5)
    idx = np.flatnonzero(used)
    for c in range(3):
        v = X[idx, c]
        order = np.argsort(v, kind="stable")
        rank = np.empty(idx.size)
        rank[order] = np.arange(idx.size) / max(idx.size - 1, 1)
        out[idx, c] = rank
    return 0.1 + 0.82 * out


def _transfer(
    target: Shape, mapping: np.ndarray, src_colors: np.ndarray, n_source_used: int
) -> tuple[np.ndarray, float]:
    """Target colours through the map; returns (colours, fraction of target vertices hit)."""
    from scipy.spatial import cKDTree

    nt = target.n_vertices
    ok = mapping >= 0
    cnt = np.bincount(mapping[ok], minlength=nt)
    col = np.tile(UNMATCHED, (nt, 1))
    hit = cnt > 0
    if hit.any():
        for c in range(3):
            s = np.bincount(mapping[ok], weights=src_colors[ok, c], minlength=nt)
            col[hit, c] = s[hit] / cnt[hit]
        used = np.zeros(nt, dtype=bool)
        used[target.F.ravel()] = True
        gap = np.flatnonzero(used & ~hit)
        if gap.size:
            hit_ids = np.flatnonzero(hit)
            d, j = cKDTree(target.V[hit_ids]).query(target.V[gap])
            # grey only where the map leaves a large hole: farther than 0.1 sqrt(area)
            # (the benchmark's error scale) and than ~3 source vertex spacings
            radius = max(
                3.0 * np.sqrt(target.area / max(n_source_used, 1)), 0.1 * np.sqrt(target.area)
            )
            near = d <= radius
            col[gap[near]] = col[hit_ids[j[near]]]
    used_t = np.zeros(nt, dtype=bool)
    used_t[target.F.ravel()] = True
    n_used = int(np.count_nonzero(used_t))
    frac = int(np.count_nonzero(hit & used_t)) / max(n_used, 1)
    return col, frac


def _error_values(target: Shape, errors: Any) -> np.ndarray:
    """Per-vertex errors of the target: known values kept, the rest interpolated."""
    from scipy.spatial import cKDTree

    nt = target.n_vertices
    if hasattr(errors, "truth") and hasattr(errors, "errors"):  # an evaluate.Score
        errors = (errors.truth, errors.errors)
    if isinstance(errors, tuple) and len(errors) == 2:
        from .evaluate import _ids

        ids = _ids(errors[0], "errors ids", nt)
        vals = np.asarray(errors[1], dtype=np.float64)
        if vals.shape != ids.shape:
            raise InputError(f"`errors`: {ids.shape[0]} ids but {vals.reshape(-1).shape[0]} values")
        if np.any(np.isnan(vals)) or np.any(vals < 0):
            raise InputError("`errors` values must be non-negative (inf = unmatched), not NaN")
        cnt = np.bincount(ids, minlength=nt)
        s = np.bincount(ids, weights=np.where(np.isinf(vals), 0.0, vals), minlength=nt)
        n_inf = np.bincount(ids, weights=np.isinf(vals).astype(float), minlength=nt)
        full = np.full(nt, np.nan)
        k = cnt > 0
        full[k] = np.where(n_inf[k] > 0, np.inf, s[k] / np.maximum(cnt[k] - n_inf[k], 1))
    else:
        full = np.asarray(errors, dtype=np.float64)
        if full.shape != (nt,):
            raise InputError(
                f"`errors` must be (n_target,) = ({nt},) per-vertex values, (ids, values) or "
                f"a Score, got shape {full.shape}"
            )
        if np.any(full < 0):
            raise InputError(
                "`errors` values must be non-negative (NaN = unknown, inf = unmatched)"
            )
        full = full.copy()
    known = ~np.isnan(full)
    used = np.zeros(nt, dtype=bool)
    used[target.F.ravel()] = True
    if not (known & used).any():
        raise InputError("`errors` has no known value on a vertex of the target's triangles")
    todo = np.flatnonzero(used & ~known)
    if todo.size:
        kid = np.flatnonzero(known & used)
        kk = min(4, kid.size)
        d, j = cKDTree(target.V[kid]).query(target.V[todo], k=kk)
        d, j = d.reshape(todo.size, kk), j.reshape(todo.size, kk)
        v = full[kid][j]
        w = 1.0 / (d + 1e-12 * np.sqrt(target.area)) ** 2
        fin = np.isfinite(v)
        num = np.where(fin, v * w, 0.0).sum(axis=1)
        den = np.where(fin, w, 0.0).sum(axis=1)
        out = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.inf)
        # a vertex whose nearest known value is "unmatched" shows as unmatched
        out = np.where(np.isinf(v[:, 0]), np.inf, out)
        full[todo] = out
    full[~used] = 0.0
    return full


# -- figure ---------------------------------------------------------------------------
def _label(role: str, name: str | None) -> str:
    return role if not name or name == role else f"{role}: {name}"


def _save(fig: Any, canvas_cls: Any, path: Path) -> None:
    canvas_cls(fig)
    write_atomic(path, lambda fh: fig.savefig(fh, format="png", dpi=100))


def _panel(fig: Any, img: np.ndarray, x: int, y: int, title: str) -> None:
    """Place ``img`` with its top-left corner at pixel (x, y) of the figure, title above."""
    W, H = fig.bbox.width, fig.bbox.height
    h, w = img.shape[:2]
    ax = fig.add_axes((x / W, 1 - (y + h) / H, w / W, h / H))
    ax.imshow(np.clip(img, 0, 1), interpolation="nearest", extent=(0, w, h, 0), aspect="auto")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_axis_off()
    fig.text(
        (x + w / 2) / W, 1 - (y - _TITLE_PX + 6) / H, title, ha="center", va="top", fontsize=10
    )


def _grid(
    scenes: list[_Scene], views: list[tuple[str, tuple[float, float]]], cell_w: int, cell_h: int
) -> tuple[float, list[list[np.ndarray]]]:
    """Images of every scene (columns) from every view (rows) at one common scale."""
    img_h = cell_h - _TITLE_PX
    margin = 0.92
    scale = min(
        min((cell_w * margin) / ex, (img_h * margin) / ey)
        for sc in scenes
        for _, (az, el) in views
        for ex, ey in [sc.extent(az, el)]
    )
    rows = [[sc.image(az, el, scale, cell_w, img_h) for sc in scenes] for _, (az, el) in views]
    return scale, rows


def _layout(
    size: Any, n_views: int, with_errors: bool, with_title: bool
) -> tuple[int, int, int, int, int]:
    """Image size, cell size and title band of a correspondence picture (checked)."""
    ncol = 3 if with_errors else 2
    bar_w = 110 if with_errors else 0
    top = _TITLE_PX if with_title else 0
    W, H = _size(size, (480 * ncol + bar_w, 500 * n_views + top))
    cell_w = (W - bar_w) // ncol
    cell_h = (H - top) // n_views
    if cell_w < 32 or cell_h < _TITLE_PX + 32:
        raise InputError(f"`size` {W}x{H} is too small for {ncol} x {n_views} pictures")
    return W, H, cell_w, cell_h, top


def check_picture(
    path: Any,
    *,
    views: Any = ("front", "back"),
    size: Any = None,
    errors: bool = False,
    up: str | None = None,
) -> None:
    """Check the arguments of :func:`correspondence` before any expensive work.

    Raises
    ------
    InputError
        The path, views or size would be refused by :func:`correspondence`.
    """
    _out_path(path)
    _layout(size, len(_views(views)), errors, False)
    _up(up)


def correspondence(
    source: Any,
    target: Any,
    map: Any,
    path: str | os.PathLike[str],
    *,
    views: Any = ("front", "back"),
    size: tuple[int, int] | None = None,
    errors: Any = None,
    target_rotation: Any = None,
    up: str | None = None,
    title: str | None = None,
) -> Path:
    """Draw a correspondence: the source coloured by position, the target through the map.

    Every target vertex takes the mean colour of the source vertices mapped to it; a
    vertex no source vertex maps to takes the colour of the nearest one that is hit,
    unless that is farther than ``0.1 sqrt(area)`` (and three source vertex spacings):
    such vertices, and source vertices mapped to -1, are grey.  The target's title says
    which fraction of its vertices the map hits.  A correct map gives the target the same
    colour pattern as the source; a left-right flip swaps the reds.

    Parameters
    ----------
    source, target : Shape, path, trimesh.Trimesh or (V, F)
        The matched meshes.
    map : (n_source,) int64
        Target vertex id of every source vertex (-1 = unmatched), as ``Match.map``.
    path : str or Path
        The PNG to write (atomically; the folder must exist).
    views : sequence of str or (azimuth, elevation)
        One row of pictures per view (see :data:`VIEWS`); default front and back.
    size : (width, height), optional
        Image size in pixels (default 960 x 500 per view, 1440 wide with ``errors``).
    errors : optional
        Also draw the error on the target in a third column, as :func:`error` takes it.
    target_rotation : (3, 3) float64, optional
        A proper rotation applied to the target before drawing, for a target stored in
        another frame than the source (e.g. fitted to a known ground truth).  Not fitted
        to ``map``: a rotation fitted to a mirrored map can make it look right.
    up : {"x", "y", "z", "-x", "-y", "-z"}, optional
        The source's coordinate axis drawn upright (default: its longest principal
        axis), e.g. ``"z"`` for the TOSCA animals.
    title : str, optional
        A line of text at the top.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        Bad mesh, map, views, size or output path (naming it).
    """
    out = _out_path(path)
    src = as_shape(source, "source")
    tgt = as_shape(target, "target")
    mp = _map(map, src.n_vertices, tgt.n_vertices)
    vw = _views(views)
    ncol = 2 if errors is None else 3
    W, H, cell_w, cell_h, top = _layout(size, len(vw), errors is not None, bool(title))
    err = None if errors is None else _error_values(tgt, errors)
    R = None if target_rotation is None else _rotation(target_rotation)
    _up(up)
    Figure, Canvas = _matplotlib()

    frame = camera_frame(src, up)
    scol = position_colors(src, frame)
    used_s = np.zeros(src.n_vertices, dtype=bool)
    used_s[src.F.ravel()] = True
    scol[mp < 0] = UNMATCHED
    tcol, frac = _transfer(tgt, mp, scol, int(np.count_nonzero((mp >= 0) & used_s)))
    tframe = frame if R is None else frame @ R
    scenes = [_Scene(src, scol, frame), _Scene(tgt, tcol, tframe)]
    vmax = 0.0
    if err is not None:
        vmax = _vmax(err, None)
        scenes.append(_Scene(tgt, _error_colors(err, vmax), tframe))
    _, rows = _grid(scenes, vw, cell_w, cell_h)

    fig = Figure(figsize=(W / 100, H / 100), dpi=100, facecolor="white")
    if title:
        fig.text(0.5, 1 - 5 / H, title, ha="center", va="top", fontsize=11)
    names = [
        _label("source", src.name),
        f"{_label('target', tgt.name)} ({frac:.0%} of vertices hit)",
        "error on the target",
    ]
    for r, (vname, _) in enumerate(vw):
        for c, img in enumerate(rows[r]):
            _panel(fig, img, c * cell_w, top + r * cell_h + _TITLE_PX, f"{names[c]} · {vname}")
    if err is not None:
        _colorbar(
            fig, err, vmax, (ncol * cell_w + 20, top + _TITLE_PX + 10, 22, H - top - _TITLE_PX - 40)
        )
    _save(fig, Canvas, out)
    return out


def _vmax(err: np.ndarray, vmax: Any) -> float:
    if vmax is not None:
        v = float(vmax)
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"`vmax` must be a positive number, got {vmax!r}")
        return v
    fin = err[np.isfinite(err)]
    v = float(fin.max()) if fin.size else 0.0
    return v if v > 0 else 1.0


def _error_colors(err: np.ndarray, vmax: float) -> np.ndarray:
    from matplotlib import colormaps

    x = np.clip(np.where(np.isfinite(err), err, vmax) / vmax, 0.0, 1.0)
    return np.asarray(colormaps["viridis"](x)[:, :3], dtype=np.float64)


def _colorbar(fig: Any, err: np.ndarray, vmax: float, rect: tuple[int, int, int, int]) -> None:
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    W, H = fig.bbox.width, fig.bbox.height
    x, y, w, h = rect
    cax = fig.add_axes((x / W, 1 - (y + h) / H, w / W, h / H))
    over = bool(np.any(err > vmax))
    sm = ScalarMappable(norm=Normalize(0.0, vmax), cmap=colormaps["viridis"])
    cb = fig.colorbar(sm, cax=cax, extend="max" if over else "neither")
    cb.set_label("geodesic error / sqrt(target area)", fontsize=9)
    cb.ax.tick_params(labelsize=8)


def error(
    target: Any,
    errors: Any,
    path: str | os.PathLike[str],
    *,
    views: Any = ("front", "back"),
    size: tuple[int, int] | None = None,
    vmax: float | None = None,
    up: str | None = None,
    title: str | None = None,
) -> Path:
    """Draw per-vertex errors on the target as a colour map with a colour bar.

    Parameters
    ----------
    target : Shape, path, trimesh.Trimesh or (V, F)
        The target mesh.
    errors : (n_target,) float64, (ids, values) or evaluate.Score
        Per-vertex values (NaN = unknown), or values at some target vertices (e.g. the
        true images of the evaluated points: ``(score.truth, score.errors)``, or the
        Score itself).  Vertices without a value are interpolated from the four
        nearest that have one (inverse squared Euclidean distance).  ``inf``
        (unmatched) shows in the colour of ``vmax``.
    path : str or Path
        The PNG to write (atomically).
    views : sequence of str or (azimuth, elevation)
        One picture per view, side by side (default front and back).
    size : (width, height), optional
        Image size in pixels (default 480 per view + 110 for the colour bar, x 500).
    vmax : float, optional
        Top of the colour scale (default: the largest finite error).
    up : {"x", "y", "z", "-x", "-y", "-z"}, optional
        The coordinate axis drawn upright (default: the longest principal axis).
    title : str, optional
        A line of text at the top.

    Returns
    -------
    Path
        ``path``.
    """
    out = _out_path(path)
    tgt = as_shape(target, "target")
    vw = _views(views)
    top = _TITLE_PX if title else 0
    W, H = _size(size, (480 * len(vw) + 110, 500 + top))
    err = _error_values(tgt, errors)
    vm = _vmax(err, vmax)
    _up(up)
    Figure, Canvas = _matplotlib()
    cell_w = (W - 110) // len(vw)
    cell_h = H - top
    if cell_w < 32 or cell_h < _TITLE_PX + 32:
        raise InputError(f"`size` {W}x{H} is too small for {len(vw)} pictures and a colour bar")
    scene = _Scene(tgt, _error_colors(err, vm), camera_frame(tgt, up))
    scale = min(
        min(cell_w * 0.92 / ex, (cell_h - _TITLE_PX) * 0.92 / ey)
        for _, (az, el) in vw
        for ex, ey in [scene.extent(az, el)]
    )
    fig = Figure(figsize=(W / 100, H / 100), dpi=100, facecolor="white")
    if title:
        fig.text(0.5, 1 - 5 / H, title, ha="center", va="top", fontsize=11)
    for i, (vname, (az, el)) in enumerate(vw):
        img = scene.image(az, el, scale, cell_w, cell_h - _TITLE_PX)
        _panel(fig, img, i * cell_w, top + _TITLE_PX, f"{_label('error', tgt.name)} · {vname}")
    _colorbar(
        fig, err, vm, (len(vw) * cell_w + 20, top + _TITLE_PX + 10, 22, H - top - _TITLE_PX - 40)
    )
    _save(fig, Canvas, out)
    return out
