"""Generated near-isometric shape pairs with exact ground truth (no downloaded data).

The package ships no meshes: the demo and the tests match shapes built here.
:func:`articulated_figure` builds one closed, genus-0, outward-oriented triangle
mesh of an articulated "creature" in a chosen pose; :func:`articulated_pair`
returns two poses of the same figure with the exact vertex correspondence.

Construction
------------
The figure is a closed tube around a centreline of length 1, parametrised by
the arc length ``s ∈ [0, 1]`` and the angle ``θ`` around it.  Its radius
``r(s, θ)`` describes four body segments of different sizes (head, torso,
middle, tail) joined by three long thin "necks", closed at both ends by
elliptic caps with a pole vertex each, and carries several asymmetric bumps of
different sizes at different ``(s, θ)``, so the figure has no intrinsic or
extrinsic self-symmetry (no mirror plane, no rotation about its axis).

A pose bends the centreline at the three joints (the necks): the centreline is
integrated from a curvature vector ``κ(s)`` expressed in a rotation-minimising
(Bishop) frame, which moves the cross-sections rigidly with it.  The centreline
keeps its length and the only change of the surface metric is the stretch
factor ``1 - r κ cos φ`` along the axis, non-zero only in the necks, where the
radius is small; so the poses are near-isometric (median relative edge-length
change 0, the largest a few percent).

The triangulation depends only on ``(s, θ)`` - never on the pose - so every
pose of a figure shares one vertex numbering.  Rings are spaced uniformly in
meridian arc length and each ring gets a number of points proportional to its
perimeter (spaced uniformly in arc length around it), so the triangles are
close to equilateral everywhere, poles included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import PchipInterpolator

__all__ = ["ShapePair", "articulated_figure", "articulated_pair"]

#: the accepted range of ``n_vertices``
_N_MIN, _N_MAX = 200, 2_000_000
#: uniform scale applied to the target of :func:`articulated_pair`
_TARGET_SCALE = 1.7
#: steps of the centreline / frame integration (fixed, so the geometry does not
#: depend on the resolution)
_N_STEPS = 4000
#: samples per ring when measuring ring perimeters and placing points
_N_THETA = 512

# -- the base layout (seeds jitter it) ----------------------------------------------
#: radius profile control points (s, r) between the caps
_PROFILE = np.array(
    [
        (0.000, 0.066),
        (0.060, 0.068),
        (0.130, 0.060),
        (0.175, 0.016),
        (0.190, 0.014),
        (0.310, 0.014),
        (0.330, 0.020),
        (0.375, 0.075),
        (0.440, 0.080),
        (0.510, 0.072),
        (0.555, 0.016),
        (0.570, 0.013),
        (0.690, 0.013),
        (0.705, 0.018),
        (0.740, 0.056),
        (0.790, 0.052),
        (0.815, 0.016),
        (0.830, 0.012),
        (0.930, 0.012),
        (0.945, 0.016),
        (0.970, 0.036),
        (1.000, 0.034),
    ]
)
#: semi-axes (along s) of the elliptic caps at s = 0 and s = 1
_CAPS = (0.085, 0.045)
#: joints: (start, end) of the neck where the centreline may bend
_JOINTS = np.array([(0.195, 0.305), (0.575, 0.685), (0.835, 0.925)])
#: bumps: (s, θ, relative height, σ_s, σ_θ)
_BUMPS = np.array(
    [
        (0.045, 0.40, 0.45, 0.030, 0.55),  # snout
        (0.100, 2.30, 0.30, 0.018, 0.35),  # eye
        (0.395, -1.10, 0.55, 0.035, 0.55),  # limb stub
        (0.470, 1.90, 0.38, 0.028, 0.42),
        (0.430, 3.00, 0.22, 0.022, 0.30),
        (0.765, 0.80, 0.50, 0.024, 0.60),
        (0.975, -2.20, 0.35, 0.012, 0.60),
    ]
)
#: bend angle (radians) of every joint in the rest pose (0) and the range of
#: the other integer poses, around a per-joint preferred bending direction
_REST_BEND = 0.15
#: relative ellipticity of the cross-sections
_ELLIPTICITY = 0.12
_POSE_BEND = (0.40, 0.60)
_POSE_SPREAD = 0.35


@dataclass(frozen=True)
class ShapePair:
    """Two meshes of one figure in different poses, with the exact correspondence.

    Attributes
    ----------
    source_V : (n, 3) float64
        Source vertex positions.
    source_F : (m, 3) int64
        Source triangles (0-based vertex ids, outward oriented).
    target_V : (n', 3) float64
        Target vertex positions.
    target_F : (m', 3) int64
        Target triangles.
    truth : (n,) int64
        ``truth[i]`` is the target vertex corresponding to source vertex ``i``.
    name : str
        A label, e.g. ``"articulated-3000-seed0"``.
    """

    source_V: np.ndarray
    source_F: np.ndarray
    target_V: np.ndarray
    target_F: np.ndarray
    truth: np.ndarray
    name: str

    @property
    def source(self) -> tuple[np.ndarray, np.ndarray]:
        """The source mesh as a ``(V, F)`` tuple."""
        return self.source_V, self.source_F

    @property
    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """The target mesh as a ``(V, F)`` tuple."""
        return self.target_V, self.target_F


# -- argument checks ---------------------------------------------------------------
def _check_int(value: Any, name: str, lo: int, hi: int | None = None) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"`{name}` must be an integer, got {value!r}")
    value = int(value)
    if value < lo or (hi is not None and value > hi):
        rng = f"[{lo}, {hi:_}]" if hi is not None else f">= {lo}"
        raise ValueError(f"`{name}` must be in {rng}, got {value}")
    return value


def _check_pose(pose: Any) -> float:
    numbers = (int, float, np.integer, np.floating)
    if isinstance(pose, (bool, np.bool_)) or not isinstance(pose, numbers):
        raise ValueError(f"`pose` must be a non-negative number, got {pose!r}")
    p = float(pose)
    if not math.isfinite(p) or p < 0:
        raise ValueError(f"`pose` must be a finite non-negative number, got {pose!r}")
    return p


# -- the figure's design -------------------------------------------------------------
@dataclass(frozen=True)
class _Design:
    profile: PchipInterpolator
    caps: tuple[float, float]
    joints: np.ndarray  # (J, 2) start, end
    bumps: np.ndarray  # (B, 5)
    directions: np.ndarray  # (J,) preferred bending direction per joint
    twist: tuple[float, float]  # major axis angle of the cross-section: a + b s
    seed: int


def _design(seed: int) -> _Design:
    rng = np.random.default_rng([seed, 0x686B6D])
    prof = _PROFILE.copy()
    prof[:, 1] *= 1.0 + rng.uniform(-0.06, 0.06, len(prof))
    bumps = _BUMPS.copy()
    b = len(bumps)
    bumps[:, 0] += rng.uniform(-0.006, 0.006, b)
    bumps[:, 1] += rng.uniform(-0.25, 0.25, b)
    bumps[:, 2] *= 1.0 + rng.uniform(-0.15, 0.15, b)
    bumps[:, 3] *= 1.0 + rng.uniform(-0.10, 0.10, b)
    bumps[:, 4] *= 1.0 + rng.uniform(-0.10, 0.10, b)
    directions = rng.uniform(0.0, 2.0 * np.pi, len(_JOINTS))
    twist = (float(rng.uniform(0.0, np.pi)), float(rng.uniform(1.2, 1.8)))
    return _Design(
        PchipInterpolator(prof[:, 0], prof[:, 1]),
        _CAPS,
        _JOINTS.copy(),
        bumps,
        directions,
        twist,
        seed,
    )


def _radius(d: _Design, s: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Radius ``r(s, θ)``, broadcasting ``s`` against ``theta``."""
    s = np.asarray(s, dtype=np.float64)
    base = d.profile(np.clip(s, 0.0, 1.0))
    a0, a1 = d.caps
    env = np.ones_like(s)
    lo = s < a0
    env[lo] = np.sqrt(np.clip(1.0 - ((a0 - s[lo]) / a0) ** 2, 0.0, None))
    hi = s > 1.0 - a1
    env[hi] = np.sqrt(np.clip(1.0 - ((s[hi] - (1.0 - a1)) / a1) ** 2, 0.0, None))
    # elliptic cross-sections whose axes turn along the figure: splits the pairs of
    # circumferential modes that a round tube would have
    rel = 1.0 + _ELLIPTICITY * np.cos(2.0 * (theta - d.twist[0] - d.twist[1] * s))
    for bs, bt, amp, ss, st in d.bumps:
        dt = np.mod(theta - bt + np.pi, 2.0 * np.pi) - np.pi
        rel = rel + amp * np.exp(-(((s - bs) / ss) ** 2) - (dt / st) ** 2)
    return base * env * rel


def _pose_bends(d: _Design, pose: float) -> np.ndarray:
    """Bend vectors (J, 2): angle times the unit bending direction in the (N, B) plane."""

    def integer_pose(k: int) -> np.ndarray:
        if k == 0:
            ang = np.full(len(d.joints), _REST_BEND)
            phi = d.directions
        else:
            rng = np.random.default_rng([d.seed, 0x706F7365, k])
            ang = rng.uniform(*_POSE_BEND, len(d.joints))
            phi = d.directions + rng.uniform(-_POSE_SPREAD, _POSE_SPREAD, len(d.joints))
        return ang[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)

    k = int(math.floor(pose))
    w = pose - k
    out = integer_pose(k)
    if w > 0:
        out = (1.0 - w) * out + w * integer_pose(k + 1)
    return out


def _curvature(d: _Design, bends: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Bishop-frame curvature vector (k1, k2) at ``s``, (len(s), 2)."""
    k = np.zeros((len(s), 2))
    for (a, b), bend in zip(d.joints, bends):
        length = b - a
        ramp = 0.2 * length
        w = np.zeros_like(s)
        inside = (s > a) & (s < b)
        w[inside] = 1.0
        up = inside & (s < a + ramp)
        w[up] = 0.5 - 0.5 * np.cos(np.pi * (s[up] - a) / ramp)
        down = inside & (s > b - ramp)
        w[down] = 0.5 - 0.5 * np.cos(np.pi * (b - s[down]) / ramp)
        # ∫ w ds = length - ramp, so the joint turns by |bend|
        k += (w / (length - ramp))[:, None] * bend[None, :]
    return k


def _rodrigues(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([ω]×) for a batch of vectors (N, 3) -> (N, 3, 3)."""
    angle = np.linalg.norm(omega, axis=1)
    safe = np.where(angle > 0, angle, 1.0)
    ax = omega / safe[:, None]
    K = np.zeros((len(omega), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -ax[:, 2], ax[:, 1]
    K[:, 1, 0], K[:, 1, 2] = ax[:, 2], -ax[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -ax[:, 1], ax[:, 0]
    sa = np.sin(angle)[:, None, None]
    ca = (1.0 - np.cos(angle))[:, None, None]
    return np.eye(3)[None] + sa * K + ca * (K @ K)


def _frames(d: _Design, bends: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centreline points (len(s), 3) and frames (len(s), 3, 3) (columns T, N, B) at ``s``."""
    grid = np.linspace(0.0, 1.0, _N_STEPS + 1)
    h = grid[1] - grid[0]

    def step(start: np.ndarray, length: np.ndarray) -> np.ndarray:
        kk = _curvature(d, bends, start + 0.5 * length)
        omega = np.stack([np.zeros(len(length)), -kk[:, 1], kk[:, 0]], axis=1) * length[:, None]
        return _rodrigues(omega)

    steps = step(grid[:-1], np.full(_N_STEPS, h))
    R = np.empty((_N_STEPS + 1, 3, 3))
    R[0] = np.eye(3)
    cur = np.eye(3)
    moving = np.flatnonzero(np.abs(steps - np.eye(3)).max(axis=(1, 2)) > 0)
    prev = 0
    for i in moving:  # the frame only turns in the joints
        R[prev + 1 : i + 1] = cur
        cur = cur @ steps[i]
        R[i + 1] = cur
        prev = int(i) + 1
    R[prev + 1 :] = cur
    # centreline: midpoint rule with the frame at the middle of each step
    half = R[:-1] @ step(grid[:-1], np.full(_N_STEPS, 0.5 * h))
    c = np.zeros((_N_STEPS + 1, 3))
    c[1:] = np.cumsum(h * half[:, :, 0], axis=0)
    # exact sub-step from the grid point below each query
    idx = np.clip(np.searchsorted(grid, s, side="right") - 1, 0, _N_STEPS - 1)
    rest = s - grid[idx]
    Rs = R[idx] @ step(grid[idx], rest)
    mid = R[idx] @ step(grid[idx], 0.5 * rest)
    cs = c[idx] + rest[:, None] * mid[:, :, 0]
    return cs, Rs


# -- the pose-independent sampling ---------------------------------------------------
@dataclass(frozen=True)
class _Sampling:
    ring_s: np.ndarray  # (R,) s of every ring
    ring_of: np.ndarray  # (n_ring_vertices,) ring index of every ring vertex
    theta: np.ndarray  # (n_ring_vertices,)
    faces: np.ndarray  # (m, 3)


def _meridian(d: _Design) -> tuple[np.ndarray, np.ndarray]:
    """Fine samples of s (clustered at the poles) and the meridian arc length there."""
    t = np.linspace(0.0, 1.0, 20001)
    s = 0.5 - 0.5 * np.cos(np.pi * t)
    th = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    r = _radius(d, s[:, None], th[None, :])  # meridians at 16 angles; take the longest step
    ds = np.diff(s)[:, None]
    dm = np.sqrt(ds**2 + np.diff(r, axis=0) ** 2).max(axis=1)
    return s, np.concatenate([[0.0], np.cumsum(dm)])


def _ring_samples(d: _Design, ring_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (R, K) and cumulative perimeter (R, K+1) of every ring on a fine θ grid."""
    th = np.linspace(0.0, 2.0 * np.pi, _N_THETA + 1)
    r = _radius(d, ring_s[:, None], th[None, :])
    x, y = r * np.cos(th), r * np.sin(th)
    seg = np.hypot(np.diff(x, axis=1), np.diff(y, axis=1))
    return th, np.concatenate([np.zeros((len(ring_s), 1)), np.cumsum(seg, axis=1)], axis=1)


def _counts(ring_s_of_h: Any, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ring_s, th, per = ring_s_of_h(h)
    n_pts = np.maximum(3, np.rint(per[:, -1] / h).astype(np.int64))
    return ring_s, th, per, n_pts


def _sampling(d: _Design, n_vertices: int) -> _Sampling:
    s_fine, m_fine = _meridian(d)
    total_m = m_fine[-1]

    def rings(h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n_rings = max(2, int(round(total_m / (h * math.sqrt(3.0) / 2.0))) - 1)
        m = np.linspace(0.0, total_m, n_rings + 2)[1:-1]
        ring_s = np.interp(m, m_fine, s_fine)
        th, per = _ring_samples(d, ring_s)
        return ring_s, th, per

    # first guess from the area, then a few secant steps on log h
    th0 = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
    r_c = _radius(d, s_fine[::10, None], th0[None, :]).mean(axis=1)
    area = float(np.sum(2.0 * np.pi * 0.5 * (r_c[1:] + r_c[:-1]) * np.diff(m_fine[::10])))
    h = math.sqrt(area / (n_vertices * math.sqrt(3.0) / 2.0))
    best = None
    for _ in range(8):
        ring_s, th, per, n_pts = _counts(rings, h)
        n = int(n_pts.sum()) + 2
        err = abs(n - n_vertices) / n_vertices
        if best is None or err < best[0]:
            best = (err, ring_s, th, per, n_pts)
        if err < 0.01:
            break
        h *= math.sqrt(n / n_vertices)
    assert best is not None
    _, ring_s, th, per, n_pts = best

    # points uniformly spaced in arc length around each ring, alternate rings offset by half
    n_rings = len(ring_s)
    ring_of = np.repeat(np.arange(n_rings), n_pts)
    start = np.concatenate([[0], np.cumsum(n_pts)[:-1]])
    k = np.arange(len(ring_of)) - start[ring_of]
    frac = (k + 0.5 * (ring_of % 2)) / n_pts[ring_of]
    target = frac * per[ring_of, -1]
    # invert the cumulative perimeter per ring (rows are increasing)
    row = per[ring_of]
    j = np.clip((row < target[:, None]).sum(axis=1) - 1, 0, _N_THETA - 1)
    lo, hi = row[np.arange(len(j)), j], row[np.arange(len(j)), j + 1]
    w = np.where(hi > lo, (target - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0)
    theta = th[j] + w * (th[j + 1] - th[j])
    faces = _triangulate(n_pts, theta, ring_of, start)
    return _Sampling(ring_s, ring_of, theta, faces)


def _triangulate(
    n_pts: np.ndarray, theta: np.ndarray, ring_of: np.ndarray, start: np.ndarray
) -> np.ndarray:
    """Faces of the closed tube; vertex 0 is the pole at s=0, the last one the pole at s=1.

    Consecutive rings are zipped by angle; triangles are ordered so that the
    normal ``X_θ × X_s`` points outwards.
    """
    n_rings = len(n_pts)
    n_ring_v = int(n_pts.sum())
    vid = 1 + np.arange(n_ring_v)  # ring vertices come after the first pole
    north = n_ring_v + 1
    key = theta / (2.0 * np.pi)  # increasing within each ring, in [0, 1)
    faces = []
    # south cap: (pole, r[k+1], r[k]); north cap: (r[k], r[k+1], pole)
    k0 = np.arange(n_pts[0])
    a0 = start[0] + k0
    faces.append(np.stack([np.zeros_like(a0), vid[start[0] + (k0 + 1) % n_pts[0]], vid[a0]], 1))
    kl = np.arange(n_pts[-1])
    al = start[-1] + kl
    faces.append(
        np.stack([vid[al], vid[start[-1] + (kl + 1) % n_pts[-1]], np.full_like(al, north)], 1)
    )
    if n_rings > 1:
        # events of the zipper between ring p (A) and ring p+1 (B): each vertex of a
        # ring, except its first, plus the first again at key + 1
        ev_vertex = np.arange(n_ring_v)
        ev_ring = ring_of
        local = ev_vertex - start[ring_of]
        ev_key = np.where(local == 0, key + 1.0, key)
        parts = []
        for side_id, rings_sel in ((0, ev_ring < n_rings - 1), (1, ev_ring > 0)):
            pair_of = ev_ring[rings_sel] - side_id
            parts.append(
                (pair_of, ev_key[rings_sel], np.full(pair_of.shape, side_id), local[rings_sel])
            )
        pair = np.concatenate([p[0] for p in parts])
        kk = np.concatenate([p[1] for p in parts])
        side = np.concatenate([p[2] for p in parts])
        loc = np.concatenate([p[3] for p in parts])
        order = np.lexsort((side, kk, pair))
        pair, side, loc = pair[order], side[order], loc[order]
        # position of each event within its pair, counting A and B events before it
        first = np.concatenate([[True], pair[1:] != pair[:-1]])
        grp_start = np.maximum.accumulate(np.where(first, np.arange(len(pair)), 0))
        isA = (side == 0).astype(np.int64)
        cA = np.cumsum(isA) - isA
        cB = np.cumsum(1 - isA) - (1 - isA)
        i = cA - cA[grp_start]  # A vertices consumed before this event
        j = cB - cB[grp_start]
        nA, nB = n_pts[pair], n_pts[pair + 1]
        sA, sB = start[pair], start[pair + 1]
        ai = vid[sA + i % nA]
        bj = vid[sB + j % nB]
        a_next = vid[sA + (i + 1) % nA]
        b_next = vid[sB + (j + 1) % nB]
        tri_a = np.stack([ai, a_next, bj], 1)
        tri_b = np.stack([ai, b_next, bj], 1)
        faces.append(np.where((side == 0)[:, None], tri_a, tri_b))
    return np.ascontiguousarray(np.concatenate(faces), dtype=np.int64)


def _embed(d: _Design, smp: _Sampling, pose: float) -> np.ndarray:
    bends = _pose_bends(d, pose)
    s_all = np.concatenate([[0.0], smp.ring_s, [1.0]])
    c, R = _frames(d, bends, s_all)
    rr = _radius(d, smp.ring_s[smp.ring_of], smp.theta)
    ring = smp.ring_of + 1
    N, B = R[ring, :, 1], R[ring, :, 2]
    pts = c[ring] + rr[:, None] * (np.cos(smp.theta)[:, None] * N + np.sin(smp.theta)[:, None] * B)
    V = np.concatenate([c[:1], pts, c[-1:]])
    return np.ascontiguousarray(V - V.mean(axis=0))


# -- public API ------------------------------------------------------------------------
def articulated_figure(
    n_vertices: int = 3000, *, pose: int | float = 0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Build an articulated, non-symmetric closed figure in one pose.

    Parameters
    ----------
    n_vertices : int
        Approximate number of vertices (the result is within a few percent),
        in ``[200, 2_000_000]``.
    pose : int or float
        ``0`` is the rest pose (all joints slightly bent); every positive
        integer is another seeded pose (joints bent by 0.4-0.6 rad around a
        per-joint preferred direction); a fractional pose interpolates the
        joint bends of the two integer poses around it.  Must be ``>= 0``.
    seed : int
        Non-negative seed: it jitters the radius profile, the bumps and the
        bending directions and chooses the pose angles.  The same seed always
        gives the same arrays.

    Returns
    -------
    V : (n, 3) float64
        Vertex positions, centred at the vertex mean; the centreline has length 1.
    F : (m, 3) int64
        Triangles, outward oriented; the mesh is closed, manifold and genus 0
        (``m = 2n - 4``).  All poses of one ``(n_vertices, seed)`` share ``F``
        and the vertex numbering.

    Raises
    ------
    ValueError
        If an argument is out of range or of the wrong type.
    """
    n_vertices = _check_int(n_vertices, "n_vertices", _N_MIN, _N_MAX)
    seed = _check_int(seed, "seed", 0)
    p = _check_pose(pose)
    d = _design(seed)
    smp = _sampling(d, n_vertices)
    return _embed(d, smp, p), smp.faces.copy()


def articulated_pair(n_vertices: int = 3000, *, seed: int = 0, permute: bool = True) -> ShapePair:
    """Build two poses of one articulated figure with the exact vertex correspondence.

    The source is :func:`articulated_figure` in pose 0, the target the same
    figure in pose 1, moved by a random rotation and translation and scaled by
    1.7 (the matcher is intrinsic and scale-normalised, so neither matters).

    Parameters
    ----------
    n_vertices : int
        Approximate number of vertices of each shape, in ``[200, 2_000_000]``.
    seed : int
        Non-negative seed for the figure, the poses, the rigid motion and the
        permutation.
    permute : bool
        When true (default), the target's vertices are randomly permuted and
        its faces re-indexed (and shuffled), so ``truth`` is a non-trivial
        permutation; otherwise ``truth`` is the identity.

    Returns
    -------
    ShapePair
        ``truth`` is an ``(n,) int64`` permutation with ``target_V[truth[i]]``
        the image of ``source_V[i]``; ``target_F`` is ``truth[source_F]`` up
        to the order of the faces (orientation preserved).

    Raises
    ------
    ValueError
        If an argument is out of range or of the wrong type.
    """
    n_vertices = _check_int(n_vertices, "n_vertices", _N_MIN, _N_MAX)
    seed = _check_int(seed, "seed", 0)
    if not isinstance(permute, (bool, np.bool_)):
        raise ValueError(f"`permute` must be a bool, got {permute!r}")
    d = _design(seed)
    smp = _sampling(d, n_vertices)
    V0 = _embed(d, smp, 0.0)
    V1 = _embed(d, smp, 1.0)
    F = smp.faces
    n = len(V0)
    rng = np.random.default_rng([seed, 0x70616972])
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    shift = rng.uniform(-1.0, 1.0, 3)
    W = _TARGET_SCALE * V1 @ q.T + shift
    if permute:
        truth = rng.permutation(n).astype(np.int64)
        target_V = np.empty_like(W)
        target_V[truth] = W
        target_F = truth[F][rng.permutation(len(F))]
        roll = rng.integers(0, 3, len(target_F))  # rotate corners, keeping orientation
        cols = (np.arange(3)[None, :] + roll[:, None]) % 3
        target_F = np.take_along_axis(target_F, cols, axis=1)
    else:
        truth = np.arange(n, dtype=np.int64)
        target_V, target_F = W, F.copy()
    return ShapePair(
        source_V=V0,
        source_F=F.copy(),
        target_V=np.ascontiguousarray(target_V),
        target_F=np.ascontiguousarray(target_F, dtype=np.int64),
        truth=truth,
        name=f"articulated-{n_vertices}-seed{seed}",
    )
