"""Ground truth: the voxels a scene's surface passes through, by an exact triangle-box test.

Host side, numpy. `voxelize_surface` culls the triangles to the grid, enumerates each
triangle's candidate voxels (its bounding box in index space), and runs the separating-axis
test (Akenine-Moeller 2001: the 3 box face normals, the triangle normal and the 9 cross
products of triangle edges with the box axes) on (triangle, voxel) pairs in fixed-size chunks,
so memory is bounded whatever the triangle sizes. It has no sampling step, so it leaves no
holes at any voxel size.

Boundary policy. `grid.py` voxels are half-open boxes ``[lo, hi)``: a surface point exactly on
a voxel face belongs to the voxel above it, which is where `VoxelGrid.index` puts a lidar
point. An exact half-open test is fragile in floating point (a flat floor at z = -40 lying on
a voxel face would fall in neither voxel after one rounding error), so every voxel is tested
as the closed box ``[lo - delta, hi - delta]`` with ``delta = SHIFT * voxel_size``
(SHIFT = 1e-6): a surface lying on a face (within delta, far above rounding error) is
assigned to the voxel above only, matching `VoxelGrid.index`, and the only voxels that can
differ from the exact half-open answer are those the surface meets in a slab thinner than
delta at their faces.
"""

from __future__ import annotations

import math

import numpy as np

from skylight_jax.core.checks import number
from skylight_jax.voxels.grid import VoxelGrid

__all__ = [
    "default_grid",
    "voxelize_surface",
    "ground_truth",
    "check_grid_covers_pit",
    "triangle_box_overlap",
    "SHIFT",
]

# Voxels are tested shifted down by SHIFT * voxel_size along each axis (see the module doc).
SHIFT = 1e-6
# Default number of (triangle, voxel) pairs tested per chunk (~100 MB of temporaries).
DEFAULT_CHUNK = 1 << 19
# Default z margin of `default_grid` above the highest and below the lowest surface, voxels.
DEFAULT_MARGIN = 2


def default_grid(scene, voxel_size: float = 0.5, *, margin: int = DEFAULT_MARGIN) -> VoxelGrid:
    """The ground-truth grid of a scene: the target area, full surface depth.

    x, y span `scene.target_bounds` (extended up to a whole voxel if the size does not
    divide it). z spans the surface inside the target area (the lowest and highest vertex of
    every triangle whose plan-view box meets it, so the pit floor and the highest rock or rim
    are in) plus `margin` voxels (default 2) below and above, with both z ends snapped to
    multiples of `voxel_size` so that grids of the same voxel size line up.

    voxel_size: metres, > 0. Returns a VoxelGrid.
    """
    number("default_grid", "voxel_size", voxel_size, 0, lo_open=True, unit="metres")
    number("default_grid", "margin", margin, 0, integer=True)
    (xmin, ymin), (xmax, ymax) = scene.target_bounds
    v = np.asarray(scene.mesh.vertices, dtype=np.float64)
    faces = np.asarray(scene.mesh.faces)
    # Plan-view outcodes: a triangle misses the target iff its three vertices share a bit.
    codes = ((v[:, 0] < xmin).astype(np.uint8) | (v[:, 0] > xmax) << 1
             | (v[:, 1] < ymin) << 2 | (v[:, 1] > ymax) << 3).astype(np.uint8)
    fc = codes[faces]
    meets = (fc[:, 0] & fc[:, 1] & fc[:, 2]) == 0
    if not meets.any():
        raise ValueError("scene.target_bounds must overlap the mesh, got no triangle inside")
    z = v[faces[meets], 2]
    z_lo = math.floor(z.min() / voxel_size - margin) * voxel_size
    z_hi = math.ceil(z.max() / voxel_size + margin) * voxel_size
    return VoxelGrid.covering((xmin, ymin, z_lo), (xmax, ymax, z_hi), float(voxel_size))


def check_grid_covers_pit(scene, grid: VoxelGrid) -> None:
    """Raise ValueError unless `grid` contains the pit (its plan-view disc, rim to floor).

    The disc's radius is the wall's largest: the floor radius under an overhang, the rim
    radius of a crater's bowl (floor_radius < pit_radius).
    """
    r = max(float(scene.pit_radius), float(scene.floor_radius))
    lower, upper = grid.lower, grid.upper
    if lower[0] > -r or lower[1] > -r or upper[0] < r or upper[1] < r:
        raise ValueError(f"grid must contain the pit disc of radius {r} m in x and y, "
                         f"got x, y in [{lower[0]}, {upper[0]}] x [{lower[1]}, {upper[1]}]")
    if lower[2] > -scene.pit_depth:
        raise ValueError(f"grid must reach below the pit floor z = {-scene.pit_depth} m, "
                         f"got z >= {lower[2]}")
    if upper[2] < 0.0:
        raise ValueError(f"grid must reach above the rim z = 0 m, got z <= {upper[2]}")


def ground_truth(scene, grid: VoxelGrid | None = None, *, voxel_size: float = 0.5,
                 chunk_size: int = DEFAULT_CHUNK):
    """The scene's ground-truth voxels: (grid, bool (nx, ny, nz)).

    grid: default `default_grid(scene, voxel_size)`; a given grid must contain the pit.
    """
    if grid is None:
        grid = default_grid(scene, voxel_size)
    check_grid_covers_pit(scene, grid)
    return grid, voxelize_surface(scene.mesh, grid, chunk_size=chunk_size)


def triangle_box_overlap(tri: np.ndarray, half: float | np.ndarray) -> np.ndarray:
    """Separating-axis test of triangles against axis-aligned cubes centred at the origin.

    tri: (..., 3, 3) float64 triangle vertices relative to each cube's centre, metres.
    half: scalar or (...,) half edge of the cubes, metres.
    Returns (...,) bool: whether each triangle meets its closed cube (touching counts).
    Degenerate triangles (segments, points) are handled: their zero axes never separate.
    """
    tri = np.asarray(tri, dtype=np.float64)
    half = np.asarray(half, dtype=np.float64)
    v0, v1, v2 = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    # 1. The cube's face normals: the triangle's bounding box against the cube.
    sep = np.any(np.minimum(np.minimum(v0, v1), v2) > half[..., None], axis=-1)
    sep |= np.any(np.maximum(np.maximum(v0, v1), v2) < -half[..., None], axis=-1)
    e0, e1, e2 = v1 - v0, v2 - v1, v0 - v2
    # 2. The triangle's normal: the cube's projection radius against the plane offset.
    n = np.cross(e0, e1)
    sep |= np.abs(np.sum(n * v0, axis=-1)) > half * np.sum(np.abs(n), axis=-1)
    # 3. Edge x axis: for axis a = e x u_k the triangle projects to a . v (two of the three
    #    values coincide) and the cube to half * |a|_1.
    x = (v0[..., 0], v1[..., 0], v2[..., 0])
    y = (v0[..., 1], v1[..., 1], v2[..., 1])
    z = (v0[..., 2], v1[..., 2], v2[..., 2])
    for e in (e0, e1, e2):
        ex, ey, ez = e[..., 0], e[..., 1], e[..., 2]
        for (pa, ca), (pb, cb) in (((y, ez), (z, -ey)),   # e x (1, 0, 0) = (0, ez, -ey)
                                   ((z, ex), (x, -ez)),   # e x (0, 1, 0) = (-ez, 0, ex)
                                   ((x, ey), (y, -ex))):  # e x (0, 0, 1) = (ey, -ex, 0)
            p0 = ca * pa[0] + cb * pb[0]
            p1 = ca * pa[1] + cb * pb[1]
            p2 = ca * pa[2] + cb * pb[2]
            r = half * (np.abs(ca) + np.abs(cb))
            sep |= (np.minimum(np.minimum(p0, p1), p2) > r) | (
                np.maximum(np.maximum(p0, p1), p2) < -r)
    return ~sep


def voxelize_surface(mesh, grid: VoxelGrid, *, chunk_size: int = DEFAULT_CHUNK) -> np.ndarray:
    """Every voxel of `grid` that the mesh surface passes through (exact; see module doc).

    mesh: a trimesh.Trimesh or anything with `vertices` (V, 3) and `faces` (F, 3), metres.
    grid: the VoxelGrid. chunk_size: (triangle, voxel) pairs tested at a time (memory bound;
    the result does not depend on it).
    Returns (nx, ny, nz) bool.
    """
    if not isinstance(grid, VoxelGrid):
        raise ValueError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    number("voxelize_surface", "chunk_size", chunk_size, 1, integer=True)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"mesh must have vertices (V, 3) and faces (F, 3), got "
                         f"{vertices.shape} and {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"mesh.faces must index vertices in [0, {len(vertices)}), got "
                         f"[{faces.min()}, {faces.max()}]")
    if not np.all(np.isfinite(vertices)):
        raise ValueError("mesh.vertices must be finite, got NaN or inf")
    out = np.zeros(grid.size, dtype=bool)
    if faces.size == 0:
        return out.reshape(grid.shape)
    s = grid.voxel_size
    delta = SHIFT * s
    shape = np.asarray(grid.shape)
    # Work relative to the grid origin, in metres (small numbers, little rounding).
    local = vertices - grid.lower
    # Cull: a triangle misses the grid iff all three vertices lie beyond the same face of the
    # tested grid box [-delta, n s - delta] (outcodes, one bit per face, AND-ed per triangle).
    shifted = local + delta
    codes = np.zeros(len(local), dtype=np.uint8)
    for a in range(3):
        codes |= (shifted[:, a] < 0).astype(np.uint8) << (2 * a)
        codes |= (shifted[:, a] > shape[a] * s).astype(np.uint8) << (2 * a + 1)
    fc = codes[faces]
    faces = faces[(fc[:, 0] & fc[:, 1] & fc[:, 2]) == 0]
    if faces.shape[0] == 0:
        return out.reshape(grid.shape)
    tri = local[faces]
    # Voxel i's tested box along an axis is [i s - delta, (i + 1) s - delta].
    first = np.maximum(np.ceil((tri.min(axis=1) + delta) / s - 1.0), 0).astype(np.int64)
    last = np.minimum(np.floor((tri.max(axis=1) + delta) / s), shape - 1).astype(np.int64)
    dims = last - first + 1
    counts = np.prod(dims, axis=1)
    ends = np.cumsum(counts)
    starts = ends - counts
    total = int(ends[-1])
    ny, nz = int(shape[1]), int(shape[2])
    for p0 in range(0, total, int(chunk_size)):
        pair = np.arange(p0, min(p0 + int(chunk_size), total), dtype=np.int64)
        t = np.searchsorted(ends, pair, side="right")
        rel = pair - starts[t]
        d = dims[t]
        k = first[t, 2] + rel % d[:, 2]
        rel //= d[:, 2]
        j = first[t, 1] + rel % d[:, 1]
        i = first[t, 0] + rel // d[:, 1]
        centre = (np.stack([i, j, k], axis=-1) + 0.5) * s - delta
        hit = triangle_box_overlap(tri[t] - centre[:, None, :], 0.5 * s)
        out[((i * ny + j) * nz + k)[hit]] = True
    return out.reshape(grid.shape)
