"""Figures: every voxel column drawn (checked against a brute-force loop), complete legends that
sit outside the axes, colour bars on colour-mapped panels, PNG files written 0644."""

import os
import stat

import matplotlib.pyplot as plt
import numpy as np
import pytest

from skylight_jax.experiment import plots
from skylight_jax.voxels import traversal as V
from skylight_jax.voxels.grid import VoxelGrid

GRID = VoxelGrid((-10.0, -8.0, -5.0), 1.0, (20, 16, 8))
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(1)
    m = rng.choice([V.UNSEEN, V.EMPTY, V.OCCUPIED], GRID.shape, p=[0.5, 0.3, 0.2])
    m[:3] = V.EMPTY  # a few columns without any occupied voxel
    return m.astype(np.uint8)


def _brute_top(model):
    out = np.full((GRID.shape[1], GRID.shape[0]), np.nan)
    for i in range(GRID.shape[0]):
        for j in range(GRID.shape[1]):
            ks = [k for k in range(GRID.shape[2]) if model[i, j, k] == V.OCCUPIED]
            if ks:
                out[j, i] = GRID.origin[2] + (max(ks) + 0.5) * GRID.voxel_size
    return out


def _legend_texts(leg):
    return [t.get_text() for t in leg.get_texts()]


def _below(fig, leg, ax):
    """The legend lies wholly below the axes, its tick labels and x label."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    bottom = min(ax.bbox.y0, ax.xaxis.get_tightbbox(r).y0)
    return leg.get_window_extent(r).y1 <= bottom + 1


def test_top_height_matches_brute_force(model):
    np.testing.assert_array_equal(plots.top_height(model, GRID), _brute_top(model))


def test_cross_section_counts_every_slab_voxel(model):
    img, n = plots.cross_section(model, GRID, 1.0)
    sel = np.abs(GRID.centers(1)) < 1.0
    assert n == int((model[:, sel, :] == V.OCCUPIED).sum())
    np.testing.assert_array_equal(img, (model[:, sel, :] == V.OCCUPIED).any(axis=1).T)


def test_point_clouds_draw_every_occupied_column(model):
    other = np.where(model == V.OCCUPIED, V.EMPTY, model).astype(np.uint8)
    other[5, 5, 2] = V.OCCUPIED
    fig = plots._fig_point_clouds({"a": model, "b": other}, GRID)
    try:
        tops = [ax for ax in fig.axes if ax.get_title().count("top view")]
        assert len(tops) == 2
        for ax, m in zip(tops, (model, other), strict=True):
            (img,) = ax.get_images()
            arr = np.ma.filled(img.get_array().astype(float), np.nan)
            n_columns = int((m == V.OCCUPIED).any(axis=2).sum())
            assert int(np.isfinite(arr).sum()) == n_columns  # no subsampling
            assert f"all {int((m == V.OCCUPIED).sum()):,} occupied voxels" in ax.get_title()
            assert f"{n_columns:,} columns" in ax.get_title()
        # one colour bar per top view, with the unit, on one shared scale
        bars = [ax for ax in fig.axes if "(m)" in ax.get_xlabel() and ax not in tops
                and "height" in ax.get_xlabel()]
        assert len(bars) == 2
        norms = {(im.norm.vmin, im.norm.vmax) for ax in tops for im in ax.get_images()}
        assert len(norms) == 1
    finally:
        plt.close(fig)


def test_path_figure_legend_is_complete_and_outside(model):
    path = np.array([[25.0, 0.0], [5.0, 5.0], [-5.0, 5.0]])
    wps = path[1:]
    arrows = (np.repeat(wps, 2, axis=0), np.array([[1, 0], [0, 1], [-1, 0], [0, -1.0]]))
    fig = plots._fig_path(model, GRID, path, wps, title="t", view_arrows=arrows,
                          pit_radius=3.0, keepout_width=1.5, order_labels=True,
                          positions_label="waypoints")
    try:
        ax = fig.axes[0]
        texts = " | ".join(_legend_texts(ax.get_legend()))
        for want in ("rover path", "waypoints (2)", "view directions (4 views)", "rim (r =",
                     "keep-out boundary", "landing site", "no occupied voxel",
                     "visiting order"):
            assert want in texts, (want, texts)
        assert _below(fig, ax.get_legend(), ax)
        assert any("height" in a.get_ylabel() and "(m)" in a.get_ylabel() for a in fig.axes)
        # the camera markers are drawn under the path
        lines = {ln.get_linestyle(): ln for ln in ax.get_lines() if len(ln.get_xdata()) > 1}
        assert lines["None"].get_zorder() < lines["-"].get_zorder()
        # the view limits hold the whole path, the landing site included
        assert ax.get_xlim()[1] > 25.0
    finally:
        plt.close(fig)


def test_scene_and_curve_legends_outside():
    xs = ys = np.linspace(-20, 20, 41)
    z = np.sin(xs)[None, :] * np.cos(ys)[:, None]
    fig = plots._fig_scene(xs, ys, z, ((-10, -10), (10, 10)), 3.0, keepout_width=1.0,
                           landing_site=(15.0, 0.0))
    try:
        (leg,) = fig.legends
        assert _legend_texts(leg) == ["target area", "rim (r = 3 m)",
                                      "keep-out boundary (rim + 1 m)", "landing site"]
        assert all(_below(fig, leg, ax) for ax in fig.axes)
    finally:
        plt.close(fig)
    fig = plots._fig_coverage({"naive": ([0, 10], [0, 0.5])}, paper_points={"naive": (9, 0.4)})
    try:
        ax = fig.axes[0]
        assert _legend_texts(ax.get_legend()) == ["naive", "paper: naive"]
        assert _below(fig, ax.get_legend(), ax)
    finally:
        plt.close(fig)


def test_every_figure_writes_a_png(tmp_path, model):
    umask = os.umask(0o022)
    os.umask(umask)
    xs = ys = np.linspace(-20, 20, 21)
    paths = [
        plots.scene_top_view(xs, ys, np.zeros((21, 21)), ((-5, -5), (5, 5)), 2.0,
                             tmp_path / "scene.png", keepout_width=1.0, landing_site=(8, 0)),
        plots.path_over_model(model, GRID, [[0, 0], [5, 5]], [[5, 5]], tmp_path / "p.png",
                              title="t"),
        plots.point_clouds({"m": model}, GRID, tmp_path / "pc.png"),
        plots.coverage_curves({"a": ([0, 1], [0, 1])}, tmp_path / "cov.png"),
        plots.image(np.linspace(0, 1, 64).reshape(8, 8), tmp_path / "img.png", title="t"),
        plots.sweep_plot([1, 2], {"a": [0.1, 0.2]}, tmp_path / "s.png", xlabel="x (m)"),
    ]
    for p in paths:
        assert p.read_bytes()[:8] == PNG
        assert stat.S_IMODE(p.stat().st_mode) == 0o644 & ~umask
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)
