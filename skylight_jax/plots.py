"""Figures of the paper (Figs. 3, 5-8) and of the coverage curves, from plain arrays.

Every function takes numpy arrays (or things `np.asarray` accepts) and a path, writes one PNG
atomically and returns the path. Matplotlib runs on the Agg backend: no display needed.
"""

from __future__ import annotations

import io as _io
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LightSource  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from skylight_jax.io import write_atomic  # noqa: E402

OCC_CMAP = "viridis"


def _save(fig, path) -> pathlib.Path:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    return write_atomic(path, buf.getvalue())


def _relief(ax, xs, ys, z, vert_exag=3.0):
    ls = LightSource(azdeg=300, altdeg=25)
    dx = float(xs[1] - xs[0]) if len(xs) > 1 else 1.0
    shade = ls.hillshade(np.asarray(z, dtype=np.float64), vert_exag=vert_exag, dx=dx, dy=dx)
    extent = (xs[0], xs[-1], ys[0], ys[-1])
    ax.imshow(shade, cmap="gray", origin="lower", extent=extent, vmin=0, vmax=1)
    return extent


def scene_top_view(xs, ys, z, target_bounds, pit_radius, path, *, keepout_width=None,
                   landing_site=None, title="Scene: shaded relief (paper Fig. 3)"):
    """Shaded relief of a heightmap with the target area and the pit rim marked.

    xs: (nx,) metres; ys: (ny,) metres; z: (ny, nx) metres (top-visible surface).
    target_bounds: ((xmin, ymin), (xmax, ymax)) metres.
    """
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.2))
    for ax, zoom in zip(axes, (False, True), strict=True):
        _relief(ax, np.asarray(xs), np.asarray(ys), z)
        (x0, y0), (x1, y1) = target_bounds
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="tab:orange",
                               lw=2, label="target area"))
        ax.add_patch(Circle((0, 0), pit_radius, fill=False, ec="tab:red", lw=1, ls="--",
                            label="pit rim"))
        if keepout_width:
            ax.add_patch(Circle((0, 0), pit_radius + keepout_width, fill=False, ec="tab:pink",
                                lw=1, ls=":", label="keep-out"))
        if landing_site is not None:
            ax.plot(*landing_site[:2], marker="*", ms=14, color="gold", mec="k",
                    label="landing site", ls="none")
        if zoom:
            pad = 0.15 * (x1 - x0)
            ax.set_xlim(x0 - pad, x1 + pad)
            ax.set_ylim(y0 - pad, y1 + pad)
            ax.set_title("target area")
            ax.legend(loc="upper right", fontsize=8)
        else:
            ax.set_title(title)
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_aspect("equal")
    return _save(fig, path)


def _model_top(ax, model, grid, occupied_value=2):
    """Top view of a voxel model: height of the highest occupied voxel per column."""
    occ = np.asarray(model) == occupied_value
    nz = occ.shape[2]
    has = occ.any(axis=2)
    top = nz - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    zc = grid.origin[2] + (top + 0.5) * grid.voxel_size
    img = np.where(has, zc, np.nan).T
    lo, hi = grid.lower, grid.upper
    im = ax.imshow(img, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap=OCC_CMAP,
                   interpolation="nearest")
    ax.set_facecolor("#f0f0f0")
    return im


def path_over_model(model, grid, path_xy, view_positions, path, *, title, view_dirs=None,
                    pit_radius=None, keepout_width=None, order_labels=False):
    """A rover path and its camera positions over the top view of a voxel model (Figs. 6, 7).

    path_xy: (k, 2) metres, the driven polyline; view_positions: (m, 2) metres;
    view_dirs: optional (m, 2) unit vectors of the views' pan directions.
    """
    fig, ax = plt.subplots(figsize=(7.5, 7))
    im = _model_top(ax, model, grid)
    fig.colorbar(im, ax=ax, shrink=0.75, label="top occupied voxel z (m)")
    path_xy = np.asarray(path_xy)
    if len(path_xy):
        ax.plot(path_xy[:, 0], path_xy[:, 1], color="tab:green", lw=1.6, label="rover path")
        ax.plot(*path_xy[0], marker="*", ms=14, color="gold", mec="k", ls="none",
                label="start (landing site)")
    vp = np.asarray(view_positions).reshape(-1, 2)
    if len(vp):
        ax.plot(vp[:, 0], vp[:, 1], "s", ms=4, color="k", label="camera positions")
    if view_dirs is not None and len(vp):
        vd = np.asarray(view_dirs).reshape(-1, 2)
        ax.quiver(vp[:, 0], vp[:, 1], vd[:, 0], vd[:, 1], angles="xy", scale_units="xy",
                  scale=0.25, width=0.003, color="tab:red", alpha=0.7)
    if order_labels and len(vp) <= 80:
        for i, (x, y) in enumerate(vp):
            ax.annotate(str(i + 1), (x, y), fontsize=6, xytext=(2, 2),
                        textcoords="offset points")
    for r, style in ((pit_radius, "--"), ((pit_radius or 0) + (keepout_width or 0), ":")):
        if r:
            ax.add_patch(Circle((0, 0), r, fill=False, ec="tab:red", lw=1, ls=style))
    lo, hi = grid.lower, grid.upper
    pad = 10.0
    allx = np.concatenate([path_xy[:, 0], [lo[0], hi[0]]]) if len(path_xy) else [lo[0], hi[0]]
    ally = np.concatenate([path_xy[:, 1], [lo[1], hi[1]]]) if len(path_xy) else [lo[1], hi[1]]
    ax.set_xlim(min(allx) - pad, max(allx) + pad)
    ax.set_ylim(min(ally) - pad, max(ally) + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def point_clouds(models: dict, grid, path, *, max_points=60000, seed=0):
    """Side and top views of occupied voxels of several models (paper Fig. 8).

    models: name -> (nx, ny, nz) uint8 voxel model.
    """
    rng = np.random.default_rng(seed)
    n = len(models)
    fig, axes = plt.subplots(2, n, figsize=(5.2 * n, 8.5), squeeze=False,
                             gridspec_kw={"height_ratios": [1, 1.6]})
    lo, hi = grid.lower, grid.upper
    for col, (name, model) in enumerate(models.items()):
        ijk = np.argwhere(np.asarray(model) == 2)
        if len(ijk) > max_points:
            ijk = ijk[rng.choice(len(ijk), max_points, replace=False)]
        pts = grid.origin + (ijk + 0.5) * grid.voxel_size
        # side view: a cross-section through the pit centre (a slab a few voxels thick
        # along y, from all occupied voxels, not only the subsample), looking north
        half = max(1.0, 2 * grid.voxel_size)
        all_pts = grid.origin + (np.argwhere(np.asarray(model) == 2) + 0.5) * grid.voxel_size
        side = all_pts[np.abs(all_pts[:, 1]) < half]
        ax = axes[0, col]
        ax.scatter(side[:, 0], side[:, 2], s=1.0, c="k")
        ax.set_title(f"({chr(97 + col)}) {name}: cross-section |y| < {half:g} m")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[2], hi[2])
        ax.set_aspect("equal")
        ax = axes[1, col]
        ax.scatter(pts[:, 0], pts[:, 1], s=0.2, c=pts[:, 2], cmap=OCC_CMAP)
        ax.set_title(f"{name}: top view ({int((np.asarray(model) == 2).sum())} voxels)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
    return _save(fig, path)


def coverage_curves(curves: dict, path, *, paper_points: dict | None = None,
                    title="Coverage against rover path length"):
    """Coverage (fraction) against path length for several paths.

    curves: name -> (lengths (k,) metres, coverage (k,) fraction).
    paper_points: name -> (length, coverage) markers from the paper, drawn in the colour of
        the curve of the same name.
    """
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    colors = {}
    for name, (length, cov) in curves.items():
        (line,) = ax.plot(np.asarray(length), 100 * np.asarray(cov), lw=2, label=name)
        colors[name] = line.get_color()
    for name, (length, cov) in (paper_points or {}).items():
        ax.plot([length], [100 * cov], marker="x", ms=10, mew=2, ls="none",
                color=colors.get(name), label=f"paper: {name}")
    ax.set_xlabel("rover path length (m)")
    ax.set_ylabel("coverage of ground truth (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def image(img, path, *, title=""):
    """A rendered camera image (paper Fig. 5), (h, w) in [0, 1]."""
    img = np.asarray(img)
    h, w = img.shape[:2]
    fig, ax = plt.subplots(figsize=(6, 6 * h / max(w, 1)))
    ax.imshow(img, cmap="gray", vmin=0, vmax=1)
    ax.set_axis_off()
    ax.set_title(title)
    return _save(fig, path)


def sweep_plot(xs, series: dict, path, *, xlabel, ylabel="coverage (%)", title="",
               scale=100.0):
    """Line plot of several result series against one swept parameter."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, ys in series.items():
        ax.plot(np.asarray(xs, dtype=float), scale * np.asarray(ys, dtype=float), marker="o",
                label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(fig, path)
