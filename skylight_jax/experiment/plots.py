"""Figures of the paper (Figs. 3, 5-8), the coverage curves and sweep plots, from plain arrays.

Every public function takes numpy arrays (or what `np.asarray` accepts) and a path, writes one
PNG atomically (`io.write_atomic`) and returns the path; its figure is built by a private
``_fig_*`` twin that the tests read legends and images from. Matplotlib runs on the Agg
backend: no display needed.

Three rules hold for every figure: legends sit outside the axes (below them), so they never
cover data; every colour-mapped panel has a colour bar naming its quantity and unit; voxel
models are drawn as rasters at voxel resolution (one cell per voxel column), so every
occupied column is drawn and nothing is subsampled.
"""

from __future__ import annotations

import io as _io
import os
import pathlib

import matplotlib

# Files, not windows: Agg unless the program chose a backend (a notebook's kernel sets
# MPLBACKEND to its inline backend, and the package is imported at the notebook's top, so
# forcing Agg here would leave its figures unshown).
if "MPLBACKEND" not in os.environ:
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import transforms  # noqa: E402
from matplotlib.colors import LightSource, ListedColormap, Normalize  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch, Rectangle  # noqa: E402

from skylight_jax.core.files import write_atomic
from skylight_jax.voxels.traversal import OCCUPIED

HEIGHT_CMAP = "viridis"  # heights of occupied voxels in the point-cloud figure (Fig. 8)
# The path figures draw the model in grey so that the coloured path, waypoints and circles
# stand out against it (a green path on viridis greens is hard to see); the grey stops short
# of white, which would read as "nothing there".
MODEL_CMAP = ListedColormap(plt.get_cmap("gray")(np.linspace(0.08, 0.85, 256)),
                            name="model_gray")
NO_VOXEL = "#cfe0f3"  # background of columns without any occupied voxel
RIM = {"color": "tab:red", "ls": "--", "lw": 1.3}
KEEPOUT = {"color": "magenta", "ls": ":", "lw": 1.6}
PATH = {"color": "tab:orange", "lw": 1.8}
LANDING = {"marker": "*", "ms": 15, "color": "gold", "mec": "k", "ls": "none"}
VIEWS = {"color": "tab:cyan"}
HEIGHT_LABEL = "height of highest occupied voxel (m)"


def _save(fig, path) -> pathlib.Path:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    return write_atomic(path, buf.getvalue())


def _legend_below(fig, handles, ncol=3):
    """One legend for the whole figure, below every axes (constrained layout makes room)."""
    return fig.legend(handles=handles, loc="outside lower center", ncol=min(ncol, len(handles)),
                      fontsize=8, frameon=False)


def _map_axes(ax, xlim, ylim, title, handles):
    """Limits, equal aspect, east / north labels, title and the legend under a map."""
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title)
    _legend_under(ax, handles, ncol=2)


def _legend_under(ax, handles, ncol=2):
    """A legend just below one axes, clear of its tick labels and x label."""
    anchor = transforms.offset_copy(ax.transAxes, fig=ax.figure, y=-34, units="points")
    return ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0),
                     bbox_transform=anchor, ncol=min(ncol, len(handles)), fontsize=8,
                     frameon=False)


def _circle_handles(pit_radius, keepout_width):
    out = []
    if pit_radius:
        out.append(Line2D([], [], **RIM, label=f"rim (r = {pit_radius:g} m)"))
    if pit_radius and keepout_width:
        out.append(Line2D([], [], **KEEPOUT,
                          label=f"keep-out boundary (rim + {keepout_width:g} m)"))
    return out


def _draw_circles(ax, pit_radius, keepout_width, zorder=3):
    if pit_radius:
        ax.add_patch(Circle((0, 0), pit_radius, fill=False, ec=RIM["color"], ls=RIM["ls"],
                            lw=RIM["lw"], zorder=zorder))
    if pit_radius and keepout_width:
        ax.add_patch(Circle((0, 0), pit_radius + keepout_width, fill=False,
                            ec=KEEPOUT["color"], ls=KEEPOUT["ls"], lw=KEEPOUT["lw"],
                            zorder=zorder))


# --------------------------------------------------------------------------- rasters


def top_height(model, grid) -> np.ndarray:
    """Height of the highest OCCUPIED voxel's centre in each (x, y) column.

    model: (nx, ny, nz) voxel states on `grid`. Returns (ny, nx) float64 metres (rows are y,
    ready for ``imshow(origin="lower")``), NaN where the column holds no occupied voxel.
    """
    occ = np.asarray(model) == OCCUPIED
    nz = occ.shape[2]
    top = nz - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    z = grid.origin[2] + (top + 0.5) * grid.voxel_size
    return np.where(occ.any(axis=2), z, np.nan).T


def cross_section(model, grid, half_width) -> tuple[np.ndarray, int]:
    """Occupied voxels whose centres lie within `half_width` metres of the plane y = 0.

    Returns ((nz, nx) bool image, rows are z: a cell is set where any voxel of the slab in
    that (x, z) cell is occupied; the number of occupied voxels in the slab). When no voxel
    centre lies in the slab, the row of voxels nearest to y = 0 is used.
    """
    occ = np.asarray(model) == OCCUPIED
    yc = grid.centers(1)
    sel = np.abs(yc) < half_width
    if not sel.any():
        sel = np.abs(yc) == np.abs(yc).min()
    slab = occ[:, sel, :]
    return slab.any(axis=1).T, int(slab.sum())


def _extent_xy(grid):
    lo, hi = grid.lower, grid.upper
    return (lo[0], hi[0], lo[1], hi[1])


def _draw_model(ax, model, grid, *, cmap, norm=None):
    """Top-height raster of a model on `ax`; returns the AxesImage (for a colour bar).

    Columns of the grid without an occupied voxel are drawn in NO_VOXEL; outside the grid
    the axes stay white (the model says nothing there)."""
    cm = (matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap).with_extremes(
        bad=NO_VOXEL)
    return ax.imshow(top_height(model, grid), origin="lower", extent=_extent_xy(grid),
                     cmap=cm, norm=norm, interpolation="nearest")


# --------------------------------------------------------------------------- Fig. 3


def _relief(ax, xs, ys, z, vert_exag=3.0):
    ls = LightSource(azdeg=300, altdeg=25)
    dx = float(xs[1] - xs[0]) if len(xs) > 1 else 1.0
    shade = ls.hillshade(np.asarray(z, dtype=np.float64), vert_exag=vert_exag, dx=dx, dy=dx)
    extent = (xs[0], xs[-1], ys[0], ys[-1])
    ax.imshow(shade, cmap="gray", origin="lower", extent=extent, vmin=0, vmax=1)
    return extent


def _fig_scene(xs, ys, z, target_bounds, pit_radius, *, keepout_width=None, landing_site=None,
               title="Scene: shaded relief (paper Fig. 3)"):
    xs, ys = np.asarray(xs), np.asarray(ys)
    fig, axes = plt.subplots(1, 2, figsize=(13, 7), layout="constrained")
    (x0, y0), (x1, y1) = target_bounds
    for ax, zoom in zip(axes, (False, True), strict=True):
        _relief(ax, xs, ys, z)
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="tab:orange", lw=2))
        _draw_circles(ax, pit_radius, keepout_width)
        if landing_site is not None:
            ax.plot(*np.asarray(landing_site)[:2], **LANDING)
        if zoom:
            pad = 0.15 * (x1 - x0)
            lx0, lx1, ly0, ly1 = x0 - pad, x1 + pad, y0 - pad, y1 + pad
            if landing_site is not None:  # keep the landing site in the close-up
                sx, sy = np.asarray(landing_site)[:2]
                lx0, lx1 = min(lx0, sx - 5), max(lx1, sx + 5)
                ly0, ly1 = min(ly0, sy - 5), max(ly1, sy + 5)
            ax.set_xlim(lx0, lx1)
            ax.set_ylim(ly0, ly1)
            ax.set_title("target area (close-up)")
        else:
            ax.set_title(title)
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_aspect("equal")
    handles = [Patch(fill=False, ec="tab:orange", lw=2, label="target area")]
    handles += _circle_handles(pit_radius, keepout_width)
    if landing_site is not None:
        handles.append(Line2D([], [], **LANDING, label="landing site"))
    _legend_below(fig, handles, ncol=4)
    return fig


def scene_top_view(xs, ys, z, target_bounds, pit_radius, path, *, keepout_width=None,
                   landing_site=None, title="Scene: shaded relief (paper Fig. 3)"):
    """Shaded relief of a heightmap with the target area, pit rim and keep-out marked.

    xs: (nx,) metres; ys: (ny,) metres; z: (ny, nx) metres (top-visible surface).
    target_bounds: ((xmin, ymin), (xmax, ymax)) metres; pit_radius, keepout_width: metres;
    landing_site: optional (2,) or (3,) metres. The relief is grey shading (illumination
    from the north-west), not a height scale, so it has no colour bar.
    """
    return _save(_fig_scene(xs, ys, z, target_bounds, pit_radius, keepout_width=keepout_width,
                            landing_site=landing_site, title=title), path)


# --------------------------------------------------------------------------- Figs. 6, 7


def _arrow_length(origins, longest):
    """View-arrow length in metres: `longest`, or less where the arrows' origins are closer,
    so that arrows from neighbouring waypoints do not run into each other."""
    pts = np.unique(np.round(origins, 3), axis=0)
    if len(pts) < 2:
        return longest
    pts = pts[:2000]  # plenty for a typical spacing
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(min(longest, 0.7 * np.median(d.min(axis=1))))


def _fig_path(model, grid, path_xy, view_positions, *, title, view_arrows=None,
              pit_radius=None, keepout_width=None, order_labels=False,
              positions_label="camera positions"):
    path_xy = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    vp = np.asarray(view_positions, dtype=np.float64).reshape(-1, 2)
    lo, hi = grid.lower, grid.upper
    pad = 0.06 * float(hi[0] - lo[0])
    allx = np.concatenate([path_xy[:, 0], vp[:, 0], [lo[0], hi[0]]])
    ally = np.concatenate([path_xy[:, 1], vp[:, 1], [lo[1], hi[1]]])
    xlim = (allx.min() - pad, allx.max() + pad)
    ylim = (ally.min() - pad, ally.max() + pad)
    # The figure's height follows the data's aspect, so the legend sits right under the axes.
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    fig, ax = plt.subplots(figsize=(8, 6.2 * aspect + 2.2), layout="constrained")
    im = _draw_model(ax, model, grid, cmap=MODEL_CMAP)
    fig.colorbar(im, ax=ax, shrink=0.8, label=HEIGHT_LABEL)
    handles = [Patch(fc=NO_VOXEL, ec="0.6", label="no occupied voxel in the column")]
    # Drawing order: camera markers under the path, the path above them (thinner than the
    # markers, so each marker shows on both sides of it), then circles, arrows and the
    # landing site.
    many = len(vp) > 60
    marker, ms = ("o", 3.5) if many else ("s", 5.5)
    if len(vp):
        ax.plot(vp[:, 0], vp[:, 1], marker, ms=ms, color="tab:blue", mec="k", mew=0.3,
                ls="none", zorder=4)
        handles.append(Line2D([], [], marker=marker, ms=ms, color="tab:blue", mec="k",
                              mew=0.3, ls="none", label=f"{positions_label} ({len(vp)})"))
    if len(path_xy):
        ax.plot(path_xy[:, 0], path_xy[:, 1], zorder=5, **{**PATH, "lw": 1.1 if many else 1.8})
        handles.insert(1, Line2D([], [], **PATH, label="rover path"))
    if view_arrows is not None:
        origins, dirs = (np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in view_arrows)
        if len(origins):
            length = _arrow_length(origins, 0.05 * max(xlim[1] - xlim[0], ylim[1] - ylim[0]))
            ax.quiver(origins[:, 0], origins[:, 1], dirs[:, 0], dirs[:, 1], angles="xy",
                      scale_units="xy", scale=1.0 / length,
                      width=0.0025 if len(origins) > 60 else 0.0035, zorder=6, **VIEWS)
            handles.append(Line2D([], [], marker=r"$\rightarrow$", ms=13, ls="none", **VIEWS,
                                  label=f"view directions ({len(origins)} views)"))
    if order_labels and len(vp) <= 80:
        for i, (x, y) in enumerate(vp):
            ax.annotate(str(i + 1), (x, y), fontsize=7, xytext=(3, 3),
                        textcoords="offset points", zorder=7,
                        bbox={"boxstyle": "round,pad=0.1", "fc": "w", "ec": "none",
                              "alpha": 0.7})
        handles.append(Line2D([], [], ls="none", marker="$1$", color="k",
                              label="waypoint number = visiting order"))
    _draw_circles(ax, pit_radius, keepout_width, zorder=5.5)
    handles += _circle_handles(pit_radius, keepout_width)
    if len(path_xy):
        ax.plot(*path_xy[0], zorder=8, **LANDING)
        handles.append(Line2D([], [], **LANDING, label="landing site (start)"))
    _map_axes(ax, xlim, ylim, title, handles)
    return fig


def path_over_model(model, grid, path_xy, view_positions, path, *, title, view_arrows=None,
                    pit_radius=None, keepout_width=None, order_labels=False,
                    positions_label="camera positions"):
    """A rover path and its camera positions over the top view of a voxel model (Figs. 6, 7).

    model: (nx, ny, nz) voxel states on `grid`, drawn as the height of each column's highest
    occupied voxel. path_xy: (k, 2) metres, the driven polyline (its first point is the
    landing site); view_positions: (m, 2) metres, marked and (with `order_labels`) numbered
    in order. view_arrows: optional ((v, 2) origins, (v, 2) unit directions) of the views'
    pan directions. pit_radius, keepout_width: metres, drawn as circles about the origin.
    """
    return _save(_fig_path(model, grid, path_xy, view_positions, title=title,
                           view_arrows=view_arrows, pit_radius=pit_radius,
                           keepout_width=keepout_width, order_labels=order_labels,
                           positions_label=positions_label), path)


# --------------------------------------------------------------------------- Fig. 8


def _fig_point_clouds(models: dict, grid):
    n = len(models)
    fig, axes = plt.subplots(2, n, figsize=(5.6 * n, 9.5), squeeze=False, layout="constrained",
                             gridspec_kw={"height_ratios": [1, 2]})
    fig.get_layout_engine().set(h_pad=0.12)  # room between a row's x labels and the next titles
    lo, hi = grid.lower, grid.upper
    tops = {name: top_height(m, grid) for name, m in models.items()}
    finite = np.concatenate([t[np.isfinite(t)] for t in tops.values()] + [np.zeros(0)])
    vmin, vmax = (finite.min(), finite.max()) if len(finite) else (lo[2], hi[2])
    norm = Normalize(vmin=vmin, vmax=max(vmax, vmin + grid.voxel_size))
    half = max(1.0, 2 * grid.voxel_size)
    black = ListedColormap(["black"])
    for col, (name, model) in enumerate(models.items()):
        letter = chr(97 + col)
        n_vox = int(np.sum(np.asarray(model) == OCCUPIED))
        # side view: every occupied voxel of a slab through the pit centre, looking north
        img, n_slab = cross_section(model, grid, half)
        ax = axes[0, col]
        ax.set_facecolor("white")
        ax.imshow(np.where(img, 1.0, np.nan), origin="lower", cmap=black, vmin=0, vmax=1,
                  extent=(lo[0], hi[0], lo[2], hi[2]), interpolation="nearest")
        ax.set_title(f"({letter}) {name}\ncross-section |y| < {half:g} m: {n_slab:,} voxels",
                     fontsize=10)
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("z up (m)")
        ax.set_aspect("equal")
        # top view: one raster cell per column, every occupied column drawn
        ax = axes[1, col]
        im = _draw_model(ax, model, grid, cmap=HEIGHT_CMAP, norm=norm)
        n_col = int(np.isfinite(tops[name]).sum())
        ax.set_title(f"{name}: top view, all {n_vox:,} occupied voxels\n"
                     f"(highest in each of {n_col:,} columns)", fontsize=10)
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_aspect("equal")
        fig.colorbar(im, ax=ax, orientation="horizontal", shrink=0.85, label=HEIGHT_LABEL)
    _legend_below(fig, [Patch(fc=NO_VOXEL, ec="0.6", label="no occupied voxel in the column"),
                        Patch(fc="black", label="occupied voxel (cross-section)")], ncol=2)
    return fig


def point_clouds(models: dict, grid, path):
    """Side and top views of the occupied voxels of several models (paper Fig. 8).

    models: name -> (nx, ny, nz) voxel states on `grid`. Top row: the occupied voxels of a
    slab through the pit centre (|y| < max(1 m, 2 voxels)) seen from the south; bottom row:
    the height of every occupied column's highest voxel, on one colour scale shared by the
    panels. Both are rasters at voxel resolution: nothing is subsampled.
    """
    return _save(_fig_point_clouds(models, grid), path)


# --------------------------------------------------------------------------- curves


def _fig_coverage(curves, *, paper_points=None, title="Coverage against rover path length"):
    fig, ax = plt.subplots(figsize=(7.5, 5.4), layout="constrained")
    colors = {}
    handles = []
    for name, (length, cov) in curves.items():
        (line,) = ax.plot(np.asarray(length), 100 * np.asarray(cov), lw=2, label=name)
        colors[name] = line.get_color()
        handles.append(line)
    for name, (length, cov) in (paper_points or {}).items():
        (pt,) = ax.plot([length], [100 * cov], marker="x", ms=10, mew=2, ls="none",
                        color=colors.get(name), label=f"paper: {name}")
        handles.append(pt)
    return _coverage_axes(fig, ax, "rover path length (m)", title, handles)


def _coverage_axes(fig, ax, xlabel, title, handles):
    """Labels, 0-100 % range, grid, title and the legend below of a coverage-curve figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel("coverage of ground truth (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    _legend_under(ax, handles, ncol=2)
    return fig


def coverage_curves(curves: dict, path, *, paper_points: dict | None = None,
                    title="Coverage against rover path length"):
    """Coverage (fraction) against path length for several paths.

    curves: name -> (lengths (k,) metres, coverage (k,) fraction).
    paper_points: name -> (length, coverage) markers from the paper, drawn in the colour of
        the curve of the same name.
    """
    return _save(_fig_coverage(curves, paper_points=paper_points, title=title), path)


def _fig_budget(curves, *, levels=None, zoom=None,
                title="Coverage against the rover's route budget"):
    """Steps of coverage against budget; with `zoom` ((x0, x1), (y0, y1) in metres and %)
    a second panel shows that window."""
    fig, axes = plt.subplots(1, 2 if zoom else 1, figsize=(12.5 if zoom else 7.5, 5.4),
                             layout="constrained", squeeze=False)
    handles = []
    for k, ax in enumerate(axes[0]):
        for name, (budget, cov) in curves.items():
            (line,) = ax.step(np.asarray(budget), 100 * np.asarray(cov), where="post", lw=2,
                              label=name)
            handles.append(line)
        for name, (value, style) in (levels or {}).items():
            handles.append(ax.axhline(100 * value, color=style, ls="--", lw=1.2,
                                      label=f"{name} ({100 * value:.1f}%)"))
        ax.set_xlabel("rover route budget (m)")
        ax.set_ylabel("coverage of ground truth (%)")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.set_ylim(0, 100)
            ax.set_title(title)
        else:
            ax.set_xlim(*zoom[0])
            ax.set_ylim(*zoom[1])
            ax.set_title("zoom on the informed plans")
    _legend_below(fig, handles[: len(curves) + len(levels or {})], ncol=2)
    return fig


def budget_curves(curves: dict, path, *, levels: dict | None = None, zoom=None,
                  title="Coverage against the rover's route budget"):
    """Coverage (fraction) reached within a route budget, as steps, for several planners.

    curves: name -> (budgets (k,) metres, coverage (k,) fraction): the coverage holds from
        each budget up to the next (a plan keeps what fits in the budget).
    levels: name -> (coverage fraction, colour) horizontal reference lines (e.g. the lander
        alone and the achievable bound).
    zoom: optional ((x0, x1) metres, (y0, y1) %) window drawn in a second panel.
    """
    return _save(_fig_budget(curves, levels=levels, zoom=zoom, title=title), path)


def image(img, path, *, title=""):
    """A rendered camera image (paper Fig. 5), (h, w) in [0, 1] (grey levels, no colour)."""
    img = np.asarray(img)
    h, w = img.shape[:2]
    fig, ax = plt.subplots(figsize=(6, 6 * h / max(w, 1)), layout="constrained")
    ax.imshow(img, cmap="gray", vmin=0, vmax=1)
    ax.set_axis_off()
    ax.set_title(title)
    return _save(fig, path)


def _fig_sweep(xs, series, *, xlabel, ylabel="coverage (%)", title="", scale=100.0):
    fig, ax = plt.subplots(figsize=(7, 5), layout="constrained")
    handles = []
    for name, ys in series.items():
        (line,) = ax.plot(np.asarray(xs, dtype=float), scale * np.asarray(ys, dtype=float),
                          marker="o", label=name)
        handles.append(line)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    _legend_under(ax, handles, ncol=3)
    return fig


def sweep_plot(xs, series: dict, path, *, xlabel, ylabel="coverage (%)", title="",
               scale=100.0):
    """Line plot of several result series against one swept parameter.

    xs: (k,) parameter values; series: name -> (k,) values, multiplied by `scale` (fractions
    to percent by default) and labelled `ylabel`.
    """
    return _save(_fig_sweep(xs, series, xlabel=xlabel, ylabel=ylabel, title=title,
                            scale=scale), path)


# --------------------------------------------------------------------------- terrain


# Classes of a hazard-map raster, in drawing order (`hazard_classes`).
HAZARD_CLASSES = ("passable", "unknown (passable at a cost)", "slope > limit",
                  "step > limit (rock, crater rim)", "keep-out disk", "unknown (impassable)",
                  "hazard found on the ground (truth only)", "shadow at the drive-time sun")
HAZARD_COLORS = ("#f2f2f2", "#cfe0f3", "#f5a742", "#c0392b", "#e8b3e8", "#7f9fbf", "#4a0d0d",
                 "#3b3f6b")


def hazard_classes(flags, cost, true_cost=None) -> np.ndarray:
    """(nx, ny) int8 class per cell (index into HAZARD_CLASSES) from a hazard map's flags
    (uint8 bits 1 slope, 2 step, 4 unknown, 8 keep-out, 16 shadow) and cost (+inf
    impassable); with `true_cost`, cells passable on the map but impassable in truth get
    class 6."""
    flags = np.asarray(flags, np.uint8)
    finite = np.isfinite(np.asarray(cost))
    out = np.zeros(flags.shape, np.int8)
    out[(flags & 4) != 0] = 1
    out[(flags & 1) != 0] = 2
    out[(flags & 2) != 0] = 3
    out[((flags & 4) != 0) & ~finite] = 5
    out[(flags & 16) != 0] = 7
    out[(flags & 8) != 0] = 4
    if true_cost is not None:
        out[finite & ~np.isfinite(np.asarray(true_cost))] = 6
    return out


def _fig_hazard_drive(classes, extent, *, planned, executed, reroutes=None, stops=None,
                      title=""):
    classes = np.asarray(classes)
    fig, ax = plt.subplots(figsize=(8, 8.6), layout="constrained")
    cmap = ListedColormap(HAZARD_COLORS)
    ax.imshow(classes.T, origin="lower", extent=extent, cmap=cmap, vmin=-0.5,
              vmax=len(HAZARD_COLORS) - 0.5, interpolation="nearest")
    present = sorted(set(np.unique(classes).tolist()))
    handles = [Patch(fc=HAZARD_COLORS[c], ec="0.6", label=HAZARD_CLASSES[c]) for c in present]
    planned = np.asarray(planned, np.float64).reshape(-1, 2)
    executed = np.asarray(executed, np.float64).reshape(-1, 2)

    def _len(p):
        return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0

    if len(planned):
        ax.plot(planned[:, 0], planned[:, 1], color="tab:blue", ls="--", lw=1.2, zorder=4)
        handles.append(Line2D([], [], color="tab:blue", ls="--",
                              label=f"planned path ({_len(planned):.0f} m)"))
    if len(executed):
        ax.plot(executed[:, 0], executed[:, 1], color="tab:orange", lw=1.6, zorder=5)
        handles.append(Line2D([], [], color="tab:orange",
                              label=f"executed path ({_len(executed):.0f} m)"))
    if stops is not None and len(np.asarray(stops)):
        st = np.asarray(stops, np.float64).reshape(-1, 2)
        st = st[np.all(np.isfinite(st), axis=1)]
        ax.plot(st[:, 0], st[:, 1], "o", ms=3.5, color="tab:blue", mec="k", mew=0.3,
                zorder=6)
        handles.append(Line2D([], [], marker="o", ms=3.5, color="tab:blue", mec="k", mew=0.3,
                              ls="none", label=f"stops where views were taken ({len(st)})"))
    if reroutes is not None and len(np.asarray(reroutes)):
        rr = np.asarray(reroutes, np.float64).reshape(-1, 2)
        ax.plot(rr[:, 0], rr[:, 1], "x", ms=6, mew=1.6, color="k", zorder=7)
        handles.append(Line2D([], [], marker="x", ms=6, mew=1.6, color="k", ls="none",
                              label=f"re-routes ({len(rr)})"))
    start = executed[0] if len(executed) else (planned[0] if len(planned) else None)
    if start is not None:
        ax.plot(*start, zorder=8, **LANDING)
        handles.append(Line2D([], [], **LANDING, label="landing site (start)"))
    _map_axes(ax, extent[:2], extent[2:], title, handles)
    return fig


def hazard_drive(classes, extent, path, *, planned, executed, reroutes=None, stops=None,
                 title=""):
    """A hazard map with a rover's planned (dashed) and executed (solid) paths.

    classes: (nx, ny) int class per map cell (`hazard_classes`), x index first.
    extent: (xmin, xmax, ymin, ymax) metres of the map's cell edges. planned, executed:
    (k, 2) polylines, metres. reroutes: (r, 2) where the rover re-planned; stops: (n, 2)
    where it took its views (nan rows: skipped).
    """
    return _save(_fig_hazard_drive(classes, extent, planned=planned, executed=executed,
                                   reroutes=reroutes, stops=stops, title=title), path)


def _fig_tour(points, orders: dict, *, title="", pit_radius=None, keepout_width=None):
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    fig, ax = plt.subplots(figsize=(7.5, 8.2), layout="constrained")
    styles = ({"color": "0.55", "ls": "--", "lw": 1.2}, {"color": "tab:orange", "lw": 1.8},
              {"color": "tab:green", "ls": ":", "lw": 1.4})
    handles = []
    for (label, (order, length)), style in zip(orders.items(), styles, strict=False):
        o = np.asarray(order, np.int64)
        ax.plot(pts[o, 0], pts[o, 1], zorder=4, **style)
        handles.append(Line2D([], [], **style, label=f"{label} ({length:.0f} m)"))
    ax.plot(pts[1:, 0], pts[1:, 1], "s", ms=4.5, color="tab:blue", mec="k", mew=0.3,
            zorder=5)
    handles.append(Line2D([], [], marker="s", ms=4.5, color="tab:blue", mec="k", mew=0.3,
                          ls="none", label=f"waypoints ({len(pts) - 1})"))
    ax.plot(*pts[0], zorder=8, **LANDING)
    handles.append(Line2D([], [], **LANDING, label="landing site (start)"))
    _draw_circles(ax, pit_radius, keepout_width)
    handles += _circle_handles(pit_radius, keepout_width)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title)
    _legend_under(ax, handles, ncol=2)
    return fig


def tour_plot(points, orders: dict, path, *, title="", pit_radius=None, keepout_width=None):
    """Visiting orders of the same waypoints, drawn as straight legs between them.

    points: (n, 2) metres, the start first; orders: label -> ((n,) permutation starting at
    0, tour length in metres on the planning distances).
    """
    return _save(_fig_tour(points, orders, title=title, pit_radius=pit_radius,
                           keepout_width=keepout_width), path)


SHADOW_COLORS = {1: "#f3e6a0", 0: "#2b2b3a", -1: "#9aa7b8"}  # lit, shadow, unknown


def shadow_maps(maps: dict, extent, path, *, title="", pit_radius=None):
    """Shadow maps side by side (the truth first): lit / shadow / unknown per surface cell.

    maps: label -> (nx, ny) int8 (1 lit, 0 shadow, -1 unknown), cell [i, j] at x_i, y_j;
    extent: (x0, x1, y0, y1) metres. Returns the written path.
    """
    n = len(maps)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 4.3), layout="constrained", squeeze=False)
    cmap = ListedColormap([SHADOW_COLORS[-1], SHADOW_COLORS[0], SHADOW_COLORS[1]])
    for ax, (label, m) in zip(axes[0], maps.items(), strict=True):
        m = np.asarray(m)
        ax.imshow(m.T + 1, origin="lower", extent=extent, cmap=cmap, vmin=0, vmax=2,
                  interpolation="nearest")
        if pit_radius:
            ax.add_patch(Circle((0, 0), pit_radius, fill=False, ls="--", lw=0.8, color="r"))
        known = m != -1
        shadow = float(np.mean(m[known] == 0)) if known.any() else float("nan")
        ax.set_title(f"{label}\nshadow {100 * shadow:.1f}% of known, unknown "
                     f"{100 * float(np.mean(~known)):.1f}%", fontsize=9)
        ax.set_xlabel("x east (m)")
        ax.set_aspect("equal")
    axes[0][0].set_ylabel("y north (m)")
    handles = [Patch(facecolor=SHADOW_COLORS[1], edgecolor="k", lw=0.3, label="lit"),
               Patch(facecolor=SHADOW_COLORS[0], edgecolor="k", lw=0.3, label="shadow"),
               Patch(facecolor=SHADOW_COLORS[-1], edgecolor="k", lw=0.3,
                     label="unknown (the ray meets only unseen voxels)")]
    if pit_radius:
        handles.append(Line2D([], [], ls="--", color="r", lw=0.8, label="rim"))
    _legend_below(fig, handles, ncol=4)
    fig.suptitle(title)
    return _save(fig, path)


def false_lit_curve(elevations, curves: dict, path, *, title=""):
    """False-lit rate against sun elevation, one line per (model, UNSEEN policy).

    curves: label -> (values per elevation (None = no true shadow), line style).
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.4), layout="constrained")
    for label, (vals, style) in curves.items():
        v = np.array([np.nan if x is None else 100 * x for x in vals], float)
        ax.plot(elevations, v, style, marker="o", ms=3, label=label)
    ax.set_xlabel("sun elevation (deg)")
    ax.set_ylabel("false-lit rate (% of the true shadow called lit)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def _fig_trajectory_error(path_m, position_m, attitude_deg, fallback, *, title=""):
    path_m, fallback = np.asarray(path_m, float), np.asarray(fallback, bool)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True, layout="constrained")
    for ax, values, label in ((axes[0], position_m, "position error (m)"),
                              (axes[1], attitude_deg, "attitude error (deg)")):
        v = np.asarray(values, float)
        ax.plot(path_m, v, "o-", ms=3, color="tab:blue")
        ax.plot(path_m[fallback], v[fallback], "x", ms=7, color="tab:red")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("distance flown (m)")
    _legend_below(fig, [Line2D([], [], marker="o", ms=3, color="tab:blue",
                               label="estimated from the images (PnP)"),
                        Line2D([], [], marker="x", ms=7, ls="none", color="tab:red",
                               label="dead reckoning (no usable reference)")], ncol=2)
    fig.suptitle(title)
    return fig


def trajectory_error(path_m, position_m, attitude_deg, fallback, path, *, title=""):
    """Position and attitude error of an estimated trajectory against the distance flown.

    path_m, position_m (metres), attitude_deg: (m,) per frame; fallback: (m,) bool, the frames
    that fell back to dead reckoning (marked). Returns the written path.
    """
    return _save(_fig_trajectory_error(path_m, position_m, attitude_deg, fallback,
                                       title=title), path)


def _fig_surface_error_map(err, extent, *, title="", pit_radius=None):
    fig, ax = plt.subplots(figsize=(6.4, 6.0), layout="constrained")
    ax.set_facecolor(NO_VOXEL)
    im = ax.imshow(np.ma.masked_invalid(np.asarray(err, float)), origin="lower",
                   extent=extent, cmap="magma_r", vmin=0, interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.8, label="distance to the true surface (m)")
    _draw_circles(ax, pit_radius, None)
    handles = [Patch(facecolor=NO_VOXEL, edgecolor="k", lw=0.3, label="no occupied voxel"),
               *_circle_handles(pit_radius, None)]
    _map_axes(ax, extent[:2], extent[2:], title, handles)
    return fig


def surface_error_map(err, extent, path, *, title="", pit_radius=None):
    """A map of a model's surface error: (ny, nx) metres per voxel column (NaN: none).

    extent: (x0, x1, y0, y1) metres. Returns the written path.
    """
    return _save(_fig_surface_error_map(err, extent, title=title, pit_radius=pit_radius), path)
