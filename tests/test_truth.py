"""Ground-truth voxelization against a brute-force polygon-clipping reference."""

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.voxels.grid import VoxelGrid
from skylight_jax.voxels.truth import (
    SHIFT,
    check_grid_covers_pit,
    default_grid,
    ground_truth,
    triangle_box_overlap,
    voxelize_surface,
)


def clip_overlap(tri, lo, hi):
    """Reference: clip the triangle polygon by the six slabs of the closed box [lo, hi]
    (Sutherland-Hodgman); the box and the triangle meet iff something is left."""
    poly = [np.asarray(p, dtype=np.float64) for p in tri]
    for axis in range(3):
        for sign, bound in ((1.0, lo[axis]), (-1.0, hi[axis])):
            out = []
            for a, b in zip(poly, poly[1:] + poly[:1], strict=True):
                da, db = sign * (a[axis] - bound), sign * (b[axis] - bound)
                if da >= 0:
                    out.append(a)
                if (da >= 0) != (db >= 0):
                    out.append(a + da / (da - db) * (b - a))
            poly = out
            if not poly:
                return False
    return True


def brute_force(mesh, grid):
    """Every voxel x every triangle by clipping, with the module's shifted closed boxes."""
    s, delta = grid.voxel_size, SHIFT * grid.voxel_size
    out = np.zeros(grid.shape, dtype=bool)
    tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    for i, j, k in np.ndindex(*grid.shape):
        lo = grid.lower + np.array([i, j, k]) * s - delta
        hi = lo + s
        out[i, j, k] = any(clip_overlap(t, lo, hi) for t in tris)
    return out


def random_mesh(rng, n, lo, hi, size):
    centres = rng.uniform(lo, hi, (n, 3))
    verts = (centres[:, None, :] + rng.normal(scale=size, size=(n, 3, 3))).reshape(-1, 3)
    return trimesh.Trimesh(verts, np.arange(3 * n).reshape(n, 3), process=False)


@pytest.fixture(scope="module")
def small():
    return make_scene(SceneConfig.small(pit_undercut=3.0))


@pytest.fixture(scope="module")
def small_truth(small):
    grid = default_grid(small, 0.5)
    return grid, voxelize_surface(small.mesh, grid)


# ----------------------------------------------------------------------------- the SAT kernel


def test_sat_matches_clipping_on_random_pairs():
    """Random triangles against the unit-half cube at the origin, many near-misses."""
    rng = np.random.default_rng(0)
    n = 3000
    centres = rng.uniform(-1.2, 1.2, (n, 1, 3))
    tris = centres + rng.normal(scale=rng.uniform(0.05, 1.0, (n, 1, 1)), size=(n, 3, 3))
    got = triangle_box_overlap(tris, 0.5)
    want = np.array([clip_overlap(t, -0.5 * np.ones(3), 0.5 * np.ones(3)) for t in tris])
    assert 0.15 < want.mean() < 0.85  # both outcomes well represented
    # Many pairs whose bounding boxes overlap but which are disjoint: the hard cases.
    box_meets = np.all((tris.min(1) <= 0.5) & (tris.max(1) >= -0.5), axis=1)
    assert (box_meets & ~want).sum() > 100
    np.testing.assert_array_equal(got, want)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.floats(-3, 3, allow_nan=False, allow_infinity=False), min_size=9,
                max_size=9),
       st.floats(0.05, 2.0))
def test_sat_matches_clipping_property(coords, half):
    tri = np.asarray(coords).reshape(3, 3)
    want = clip_overlap(tri, -half * np.ones(3), half * np.ones(3))
    got = bool(triangle_box_overlap(tri, half))
    if got != want:
        # Only a touching configuration (a tie at rounding level) may disagree.
        assert bool(triangle_box_overlap(tri, half * (1 + 1e-9))) and not bool(
            triangle_box_overlap(tri, half * (1 - 1e-9)))


def test_sat_degenerate_triangles():
    half = 0.5
    point_in = np.array([[0.1, 0.2, 0.3]] * 3)
    point_out = np.array([[0.1, 0.2, 0.7]] * 3)
    seg_through = np.array([[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    # A segment passing a cube edge diagonally outside it: only an edge axis separates.
    seg_past = np.array([[0.0, 1.2, -1.0], [1.2, 0.0, -1.0], [1.2, 0.0, -1.0]])
    seg_past[:, 2] = 0.0
    got = triangle_box_overlap(np.stack([point_in, point_out, seg_through, seg_past]), half)
    np.testing.assert_array_equal(got, [True, False, True, False])


def test_sat_needs_the_edge_axes():
    """Triangles that only an edge cross-product axis separates from the cube are rejected."""
    rng = np.random.default_rng(7)
    tris = rng.uniform(-0.3, 1.3, (20000, 1, 3)) + rng.normal(scale=0.4, size=(20000, 3, 3))
    box_meets = np.all((tris.min(1) <= 0.5) & (tris.max(1) >= -0.5), axis=1)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    plane_meets = np.abs(np.sum(n * tris[:, 0], -1)) <= 0.5 * np.abs(n).sum(-1)
    hard = tris[box_meets & plane_meets][:400]
    disjoint = np.array([not clip_overlap(t, -0.5 * np.ones(3), 0.5 * np.ones(3)) for t in hard])
    assert disjoint.sum() >= 10
    assert not triangle_box_overlap(hard[disjoint], 0.5).any()
    assert triangle_box_overlap(hard[~disjoint], 0.5).all()


# ----------------------------------------------------------------------------- voxelize_surface


@pytest.mark.parametrize("seed, size", [(0, 0.3), (1, 1.0), (2, 3.0)])
def test_voxelize_equals_brute_force(seed, size):
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((-1.0, -0.5, 0.25), 0.5, (7, 6, 5))
    # Triangles around and beyond the grid (some culled, some crossing its border).
    mesh = random_mesh(rng, 10, grid.lower - 0.5, grid.upper + 0.5, size)
    got = voxelize_surface(mesh, grid)
    want = brute_force(mesh, grid)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


def test_voxelize_scene_patch_equals_brute_force(small):
    """A patch of the real scene across the rim join at a fine voxel size."""
    grid = VoxelGrid((9.0, -1.0, -2.0), 0.25, (10, 8, 10))
    keep = np.all((small.mesh.triangles[:, :, 0] > 8) & (small.mesh.triangles[:, :, 0] < 12.5)
                  & (np.abs(small.mesh.triangles[:, :, 1]) < 2.5), axis=1)
    mesh = trimesh.Trimesh(small.mesh.vertices, small.mesh.faces[keep], process=False)
    got = voxelize_surface(mesh, grid)
    assert got.sum() > 50
    np.testing.assert_array_equal(got, brute_force(mesh, grid))


def test_chunk_size_invariance():
    rng = np.random.default_rng(3)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.25, (12, 12, 12))
    mesh = random_mesh(rng, 40, grid.lower, grid.upper, 0.6)
    ref = voxelize_surface(mesh, grid)
    for chunk in (1, 7, 1000):
        np.testing.assert_array_equal(voxelize_surface(mesh, grid, chunk_size=chunk), ref)


def test_big_triangle_small_chunks():
    """One triangle spanning many voxels, tested in many chunks: its plane's voxels exactly."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.5, (12, 12, 12))
    mesh = trimesh.Trimesh([[-1.0, -1.0, 0.3], [9.0, -1.0, 5.1], [-1.0, 9.0, 2.2]],
                           [[0, 1, 2]], process=False)
    got = voxelize_surface(mesh, grid, chunk_size=64)
    np.testing.assert_array_equal(got, brute_force(mesh, grid))


def test_face_boundary_policy():
    """A surface on a voxel face belongs to the voxel above it, like VoxelGrid.index."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.5, (4, 4, 4))
    floor = trimesh.Trimesh([[0, 0, 1.0], [2, 0, 1.0], [2, 2, 1.0], [0, 2, 1.0]],
                            [[0, 1, 2], [0, 2, 3]], process=False)
    got = voxelize_surface(floor, grid)
    assert got[:, :, 2].all() and got.sum() == 16  # layer [1.0, 1.5) only
    assert grid.index(np.array([0.3, 0.3, 1.0]))[2] == 2
    wall = trimesh.Trimesh([[1.0, 0, 0], [1.0, 2, 0], [1.0, 2, 2], [1.0, 0, 2]],
                           [[0, 1, 2], [0, 2, 3]], process=False)
    got = voxelize_surface(wall, grid)
    assert got[2].all() and got.sum() == 16
    # A surface a hair below the face (by much more than the shift) is in the voxel below.
    low = floor.copy()
    low.vertices[:, 2] -= 1e-4
    assert voxelize_surface(low, grid)[:, :, 1].all()


def test_culling_and_empty():
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (3, 3, 3))
    far = trimesh.Trimesh([[10, 10, 10], [11, 10, 10], [10, 11, 10]], [[0, 1, 2]],
                          process=False)
    assert not voxelize_surface(far, grid).any()
    # Its box spans the grid in x and y, but it lies entirely above it.
    above = trimesh.Trimesh([[-5, -5, 3.5], [9, -5, 3.5], [-5, 9, 3.5]], [[0, 1, 2]],
                            process=False)
    assert not voxelize_surface(above, grid).any()
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    assert voxelize_surface(empty, grid).shape == (3, 3, 3)


def test_bad_inputs():
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (3, 3, 3))
    tri = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)
    with pytest.raises(ValueError, match="grid"):
        voxelize_surface(tri, (0, 0, 0))
    with pytest.raises(ValueError, match="chunk_size"):
        voxelize_surface(tri, grid, chunk_size=0)
    bad = trimesh.Trimesh([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)
    with pytest.raises(ValueError, match="finite"):
        voxelize_surface(bad, grid)


# ----------------------------------------------------------------------------- scene truth


def test_no_holes_on_the_scene(small, small_truth):
    """Every triangle's centroid voxel is filled, and so is the voxel of random surface points."""
    grid, truth = small_truth
    mesh = small.mesh
    ijk = grid.index(mesh.triangles_center)
    inside = grid.inside(ijk)
    assert inside.sum() > 5000
    assert truth[tuple(ijk[inside].T)].all()
    rng = np.random.default_rng(4)
    u = rng.random((len(mesh.faces), 8, 2))
    u = np.where(u.sum(-1, keepdims=True) > 1, 1 - u, u)
    tri = mesh.triangles
    pts = tri[:, None, 0] + u[..., :1] * (tri[:, None, 1] - tri[:, None, 0]) + u[..., 1:] * (
        tri[:, None, 2] - tri[:, None, 0])
    ijk = grid.index(pts.reshape(-1, 3))
    inside = grid.inside(ijk)
    assert truth[tuple(ijk[inside].T)].all()
    # Sparse: a surface, not a solid (the 60 m target at 0.5 m has ~15k columns).
    assert truth.sum() < 6 * truth.shape[0] * truth.shape[1]


def test_no_holes_at_tenth_of_a_metre(small):
    """At 0.1 m voxels (5x finer than the 1 m mesh): sampled surface points are all covered."""
    grid = VoxelGrid((8.0, -2.0, -13.0), 0.1, (60, 40, 150))
    truth = voxelize_surface(small.mesh, grid)
    tri = small.mesh.triangles
    near = np.all((tri.max(1) >= grid.lower) & (tri.min(1) <= grid.upper), axis=1)
    tri = tri[near]
    rng = np.random.default_rng(6)
    u = rng.random((len(tri), 400, 2))
    u = np.where(u.sum(-1, keepdims=True) > 1, 1 - u, u)
    pts = tri[:, None, 0] + u[..., :1] * (tri[:, None, 1] - tri[:, None, 0]) + u[..., 1:] * (
        tri[:, None, 2] - tri[:, None, 0])
    ijk = grid.index(pts.reshape(-1, 3))
    inside = grid.inside(ijk)
    assert inside.sum() > 10_000
    assert truth[tuple(ijk[inside].T)].all()


def test_default_grid(small, small_truth):
    grid, truth = small_truth
    cfg = small.config
    t = cfg.target_size / 2
    np.testing.assert_allclose(grid.lower[:2], [-t, -t])
    np.testing.assert_allclose(grid.upper[:2], [t, t])
    s = grid.voxel_size
    assert grid.origin[2] / s == pytest.approx(round(grid.origin[2] / s))
    # Margins: nothing in the two bottom and two top layers, surface right above/below them.
    assert not truth[:, :, :2].any() and not truth[:, :, -2:].any()
    assert truth[:, :, 2:4].any() and truth[:, :, -4:-2].any()
    assert grid.lower[2] < -cfg.pit_depth
    tri = small.mesh.triangles
    in_target = np.all(np.abs(tri[:, :, :2]) <= t, axis=(1, 2))
    assert grid.upper[2] > tri[in_target][:, :, 2].max()
    check_grid_covers_pit(small, grid)
    fine = default_grid(small, 0.3)
    assert fine.voxel_size == 0.3 and np.all(fine.upper[:2] >= t)


def test_ground_truth_checks_the_grid(small):
    grid, truth = ground_truth(small, voxel_size=1.0)
    assert truth.shape == grid.shape and truth.any()
    shallow = VoxelGrid((-30.0, -30.0, -5.0), 1.0, (60, 60, 10))
    with pytest.raises(ValueError, match="pit floor"):
        ground_truth(small, shallow)
    narrow = VoxelGrid((-5.0, -5.0, -20.0), 1.0, (10, 10, 30))
    with pytest.raises(ValueError, match="pit disc"):
        ground_truth(small, narrow)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="voxel_size"):
            default_grid(small, bad)
