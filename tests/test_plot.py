"""hkmatch.plot: headless pictures of correspondences and errors."""

from __future__ import annotations

import os

import hkmatch
import matplotlib.image as mpimg
import numpy as np
import pytest
from conftest import permuted_copy
from hkmatch import plot
from hkmatch.evaluate import score
from scipy.spatial import cKDTree

TITLE = plot._TITLE_PX


def read(path):
    img = mpimg.imread(str(path))
    return np.asarray(img[..., :3], dtype=np.float64)


def panel(img, row, col, cell_w, cell_h, top=0):
    """Pixels of one picture of the grid, without its title band."""
    y0 = top + row * cell_h + TITLE
    return img[y0 : top + (row + 1) * cell_h, col * cell_w : (col + 1) * cell_w]


def coverage(img):
    return float(np.mean(np.any(img < 0.97, axis=-1)))


@pytest.fixture(scope="module")
def figure(figure_pair):
    return hkmatch.Shape(*figure_pair.source, name="fig")


def test_identity_self_map_draws_the_target_like_the_source(figure, tmp_path):
    out = plot.correspondence(figure, figure, np.arange(figure.n_vertices), tmp_path / "id.png")
    img = read(out)
    assert img.shape == (1000, 960, 3)  # default: 960 x 500 per view, two views
    for row in range(2):
        s, t = panel(img, row, 0, 480, 500), panel(img, row, 1, 480, 500)
        assert 0.05 < coverage(s) < 0.9  # non-blank, not filled
        assert len(np.unique(np.round(s.reshape(-1, 3), 1), axis=0)) > 30  # many colours
        assert np.abs(s - t).max() < 1e-6


def test_permuted_copy_with_the_true_map_looks_the_same(figure, tmp_path):
    V2, F2, truth = permuted_copy(figure.V, figure.F, seed=5)
    tgt = hkmatch.Shape(V2, F2, name="perm")
    img = read(plot.correspondence(figure, tgt, truth, tmp_path / "p.png", views="front"))
    s, t = panel(img, 0, 0, 480, 500), panel(img, 0, 1, 480, 500)
    assert np.mean(np.abs(s - t)) < 0.002


def test_mirrored_map_is_visibly_different(mirror_shape, tmp_path):
    V = mirror_shape.V
    _, mirror = cKDTree(V).query(V * [-1.0, 1.0, 1.0])
    assert np.mean(mirror == np.arange(len(V))) < 0.1
    ident = read(
        plot.correspondence(mirror_shape, mirror_shape, np.arange(len(V)), tmp_path / "i.png")
    )
    flip = read(plot.correspondence(mirror_shape, mirror_shape, mirror, tmp_path / "m.png"))
    for row in range(2):
        s = panel(flip, row, 0, 480, 500)
        t = panel(flip, row, 1, 480, 500)
        assert np.abs(panel(ident, row, 1, 480, 500) - s).max() < 1e-6
        assert coverage(t) > 0.05
        assert np.mean(np.abs(s - t)) > 0.02  # the flip shows
        # same silhouette (the shape is symmetric): only the colours moved
        assert abs(coverage(s) - coverage(t)) < 0.01


def test_requested_size_and_views(figure, tmp_path):
    out = plot.correspondence(
        figure,
        figure,
        np.arange(figure.n_vertices),
        tmp_path / "s.png",
        views=["front", (30, 20), "top"],
        size=(640, 900),
        title="hello",
    )
    assert read(out).shape == (900, 640, 3)
    e = plot.error(
        figure,
        np.linspace(0, 0.3, figure.n_vertices),
        tmp_path / "e.png",
        size=(700, 300),
        views="left",
    )
    assert read(e).shape == (300, 700, 3)


def test_unmatched_vertices_are_grey(figure, tmp_path):
    m = np.arange(figure.n_vertices)
    m[figure.V[:, 1] > np.median(figure.V[:, 1])] = -1  # half the source unmatched
    cols = plot.position_colors(figure)
    tcol, frac = plot._transfer(figure, m, cols, int(np.count_nonzero(m >= 0)))
    assert 0.4 < frac < 0.6
    lost = np.setdiff1d(np.arange(figure.n_vertices), m[m >= 0])
    # far from every image: grey; next to one: the neighbour's colour
    grey = np.all(np.isclose(tcol[lost], plot.UNMATCHED), axis=1)
    assert 0.5 < np.mean(grey) < 1.0
    np.testing.assert_allclose(tcol[m[m >= 0]], cols[m >= 0])


def test_error_picture_from_a_score(figure_pair, figure, tmp_path):
    tgt = hkmatch.Shape(*figure_pair.target, name="t")
    rng = np.random.default_rng(0)
    noisy = figure_pair.truth.copy()
    bad = rng.random(len(noisy)) < 0.2
    noisy[bad] = rng.integers(0, tgt.n_vertices, int(bad.sum()))
    sc = score(figure, tgt, noisy, figure_pair.truth, n_samples=200)
    img = read(plot.error(tgt, sc, tmp_path / "e.png"))
    assert img.shape == (500, 480 * 2 + 110, 3)
    pic = img[TITLE:, :960]
    assert coverage(pic) > 0.03
    # the colour bar is there: a column of viridis colours right of the pictures
    bar = img[60:400, 960 + 25]
    assert np.ptp(bar, axis=0).max() > 0.5


def test_error_values_interpolate_between_samples(figure):
    n = figure.n_vertices
    ids = np.array([0, n // 3, 2 * n // 3])
    vals = np.array([0.1, 0.2, 0.4])
    full = plot._error_values(figure, (ids, vals))
    np.testing.assert_allclose(full[ids], vals)
    assert np.all((full >= 0.1 - 1e-12) & (full <= 0.4 + 1e-12))
    assert len(np.unique(np.round(full, 6))) > 10  # interpolated, not three flat patches
    dense = np.full(n, np.nan)
    dense[ids] = vals
    np.testing.assert_allclose(plot._error_values(figure, dense), full)
    inf = plot._error_values(figure, (ids, np.array([np.inf, 0.2, 0.4])))
    assert np.isinf(inf[0]) and np.isfinite(inf[ids[1]])


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"map": np.arange(5)}, r"`map` must have one entry per source vertex"),
        ({"map": "bad"}, r"`map`"),
        ({"views": ["front", "sideways"]}, r"unknown view 'sideways'"),
        ({"views": []}, r"`views`"),
        ({"size": (10, 10)}, r"`size`"),
        ({"size": (640.5, 400)}, r"`size`"),
        ({"path": "x.jpg"}, r"x\.jpg.*PNG"),
        ({"path": "no/such/dir/x.png"}, r"does not exist"),
        ({"target_rotation": np.diag([1.0, 1.0, -1.0])}, r"proper rotation"),
        ({"errors": np.full(3, 0.1)}, r"`errors`"),
    ],
)
def test_bad_input_names_the_argument(figure, tmp_path, kwargs, pattern):
    args = {"map": np.arange(figure.n_vertices), "path": "pic.png", **kwargs}
    path = tmp_path / args.pop("path")
    with pytest.raises(hkmatch.InputError, match=pattern):
        plot.correspondence(figure, figure, args.pop("map"), path, **args)
    assert list(tmp_path.iterdir()) == []  # no partial file


def test_error_bad_input(figure, tmp_path):
    with pytest.raises(hkmatch.InputError, match=r"no known value"):
        plot.error(figure, np.full(figure.n_vertices, np.nan), tmp_path / "e.png")
    with pytest.raises(hkmatch.InputError, match=r"`errors ids`"):
        plot.error(figure, ([figure.n_vertices + 3], [0.1]), tmp_path / "e.png")
    with pytest.raises(hkmatch.InputError, match=r"`vmax`"):
        plot.error(figure, np.zeros(figure.n_vertices), tmp_path / "e.png", vmax=-1)
    assert list(tmp_path.iterdir()) == []


def test_drawing_is_deterministic(mirror_shape, tmp_path):
    m = np.arange(mirror_shape.n_vertices)
    a = plot.correspondence(mirror_shape, mirror_shape, m, tmp_path / "a.png", views="front")
    b = plot.correspondence(mirror_shape, mirror_shape, m, tmp_path / "b.png", views="front")
    np.testing.assert_array_equal(read(a), read(b))


def test_plot_imports_matplotlib_lazily():
    import subprocess
    import sys

    code = "import sys, hkmatch, hkmatch.plot; print('matplotlib' in sys.modules)"
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_up_axis(figure, tmp_path):
    for up, e in [("x", [1, 0, 0]), ("-z", [0, 0, -1]), ("y", [0, 1, 0])]:
        R = plot.camera_frame(figure, up)
        np.testing.assert_allclose(R[1], e)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0
    a = read(
        plot.correspondence(
            figure, figure, np.arange(figure.n_vertices), tmp_path / "a.png", views="front", up="y"
        )
    )
    b = read(
        plot.correspondence(
            figure, figure, np.arange(figure.n_vertices), tmp_path / "b.png", views="front", up="-y"
        )
    )
    assert np.mean(np.abs(a - b)) > 0.01
    with pytest.raises(hkmatch.InputError, match=r"`up` must be one of"):
        plot.error(figure, np.zeros(figure.n_vertices), tmp_path / "c.png", up="w")
