"""Traversal, carving, visibility and coverage against independent references.

The traversal reference clips the segment exactly (rational arithmetic) against every voxel of
a small grid: a voxel is passed through when the segment spends a positive length in it.
"""

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skylight_jax.core import runtime
from skylight_jax.voxels import traversal as V
from skylight_jax.voxels.grid import VoxelGrid

GRID = VoxelGrid((-1.0, -2.0, 0.5), 0.5, (4, 5, 3))


def reference_voxels(grid, origin, direction, t_max):
    """Flat ids of the voxels where the segment has positive length, ordered by entry t."""
    o = [Fraction(float(v)) for v in np.float32(origin)]
    d = [Fraction(float(v)) for v in np.float32(direction)]
    t_max = Fraction(float(np.float32(t_max)))
    if t_max <= 0 or all(v == 0 for v in d):
        return []
    lo = [Fraction(v) for v in grid.origin]
    vs = Fraction(grid.voxel_size)
    nx, ny, nz = grid.shape
    out = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                a, b, ok = Fraction(0), t_max, True
                for ax, idx in enumerate((i, j, k)):
                    low = lo[ax] + idx * vs
                    high = low + vs
                    if d[ax] == 0:
                        ok &= low <= o[ax] < high
                    else:
                        t1, t2 = sorted(((low - o[ax]) / d[ax], (high - o[ax]) / d[ax]))
                        a, b = max(a, t1), min(b, t2)
                if ok and b > a:
                    out.append((a, (i * ny + j) * nz + k))
    return [v for _, v in sorted(out)]


# origin, direction, t_max: one case per edge case named in the issue.
SPECIAL_RAYS = {
    "along_x": ((-0.75, -1.75, 0.75), (1, 0, 0), 10),
    "along_minus_y": ((0.25, 0.4, 1.1), (0, -1, 0), 10),
    "along_z_in_face_plane": ((-0.5, -1.0, 0.0), (0, 0, 1), 5),
    "in_edge_line": ((0.0, -1.0, 0.0), (0, 0, 1), 5),
    "through_edges_xy": ((-1.0, -2.0, 0.75), (1, 1, 0), 1.9),
    "through_corners": ((-1.0, -2.0, 0.5), (1, 1, 1), 1.4),
    "through_corners_neg": ((1.0, -0.5, 2.0), (-1, -1, -1), 1.4),
    "corner_then_general": ((-1.0, -1.5, 1.0), (0.5, 0.25, 0.125), 8),
    "start_on_face_pos": ((0.0, -1.2, 1.1), (1, 0.3, 0.1), 3),
    "start_on_face_neg": ((0.0, -1.2, 1.1), (-1, 0.3, 0.1), 3),
    "start_on_lower_grid_face_outward": ((-1.0, -1.2, 1.1), (-1, 0, 0), 3),
    "start_on_upper_grid_face_inward": ((1.0, -1.2, 1.1), (-1, 0.2, 0), 3),
    "start_outside": ((-3.0, -4.0, -1.0), (1, 0.9, 0.7), 10),
    "start_outside_miss": ((-3.0, -4.0, -1.0), (-1, 0.9, 0.7), 10),
    "enter_through_grid_edge": ((-2.0, -3.0, 1.1), (1, 1, 0), 10),
    "end_on_face": ((-0.9, -1.9, 0.6), (0.9, 0.4, 0.4), 1.0),
    "end_inside": ((-0.9, -1.9, 0.6), (0.3, 0.2, 0.1), 1.0),
    "zero_length_t": ((0.1, 0.1, 1.1), (1, 0, 0), 0.0),
    "zero_direction": ((0.1, 0.1, 1.1), (0, 0, 0), 1.0),
    "outside_parallel": ((-0.5, -1.0, 3.0), (1, 0, 0), 10),
}

_ray_voxels = jax.jit(lambda o, d, t: V.ray_voxels(GRID, o, d, t))


def _walk(o, d, t):
    ids, count, overflow = _ray_voxels(jnp.asarray(o, jnp.float32),
                                       jnp.asarray(d, jnp.float32), jnp.float32(t))
    return list(np.asarray(ids)[: int(count)]), bool(overflow)


@pytest.mark.parametrize("name", sorted(SPECIAL_RAYS))
def test_traversal_matches_exact_clipping_special(name):
    o, d, t = SPECIAL_RAYS[name]
    got, overflow = _walk(o, d, t)
    assert got == reference_voxels(GRID, o, d, t)
    assert not overflow


def test_special_rays_cover_the_cases():
    # Guard against a case silently visiting nothing, which would make the test above weak.
    nonempty = {k for k, (o, d, t) in SPECIAL_RAYS.items() if reference_voxels(GRID, o, d, t)}
    assert nonempty >= {"along_x", "through_edges_xy", "through_corners", "start_outside",
                        "start_on_face_neg", "in_edge_line", "end_on_face"}
    assert not {"zero_length_t", "zero_direction", "start_outside_miss",
                "start_on_lower_grid_face_outward", "outside_parallel"} & nonempty


def test_diagonal_step_skips_touched_voxels():
    # Through voxel corners every axis steps at once: (0,0,0) -> (1,1,1) -> (2,2,2).
    got, _ = _walk(*SPECIAL_RAYS["through_corners"])
    ijk = np.asarray(GRID.unflat(np.asarray(got)))
    assert ijk.tolist() == [[0, 0, 0], [1, 1, 1], [2, 2, 2]]


def test_traversal_matches_exact_clipping_random():
    rng = np.random.default_rng(1)
    for _ in range(40):
        o = rng.uniform(-2.5, 2.5, 3).round(2)
        d = rng.normal(size=3).round(2)
        t = float(rng.uniform(0, 5))
        got, _ = _walk(o, d, t)
        assert got == reference_voxels(GRID, o, d, t), (o, d, t)


def test_overflow_flag():
    o, d, t = SPECIAL_RAYS["along_x"]
    walk = jax.jit(lambda o, d, t, max_steps: V.ray_voxels(GRID, o, d, t, max_steps=max_steps),
                   static_argnames="max_steps")
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    ids, count, overflow = walk(o, d, t, max_steps=2)
    assert bool(overflow) and int(count) == 2
    _, _, overflow = walk(o, d, t, max_steps=4)
    assert not bool(overflow)  # exactly 4 voxels: the budget suffices


def _clipped_length(o, d, t_max):
    """Length (in units of t) of the segment inside the grid box, by float64 slab clipping."""
    o, d = np.float64(np.float32(o)), np.float64(np.float32(d))
    lo, hi = 0.0, float(np.float32(t_max))
    for a in range(3):
        if d[a] == 0:
            if not GRID.lower[a] <= o[a] < GRID.upper[a]:
                return 0.0
            continue
        t1, t2 = sorted(((GRID.lower[a] - o[a]) / d[a], (GRID.upper[a] - o[a]) / d[a]))
        lo, hi = max(lo, t1), min(hi, t2)
    return max(hi - lo, 0.0)


def _sum_lengths(carry, visit):
    total, steps = carry
    return (total + (visit.t_exit - visit.t_enter), steps + 1), visit.voxel < 0


_traverse_lengths = jax.jit(lambda o, d, t: V.traverse(GRID, o, d, t, _sum_lengths,
                                                       (jnp.float32(0), jnp.int32(0))))


def test_traverse_custom_reduction_spans_the_clipped_segment():
    # A pluggable reduction: the visited voxels' [t_enter, t_exit] tile the clipped segment.
    rng = np.random.default_rng(7)
    for _ in range(25):
        o = rng.uniform(-3, 3, 3).astype(np.float32)
        d = rng.normal(size=3).astype(np.float32)
        t = np.float32(rng.uniform(0.1, 6))
        (total, steps), overflow = _traverse_lengths(o, d, t)
        assert float(total) == pytest.approx(_clipped_length(o, d, t), abs=1e-5)
        assert int(steps) == len(reference_voxels(GRID, o, d, t)) and not bool(overflow)


def _random_rays(n, seed=0):
    rng = np.random.default_rng(seed)
    origins = rng.uniform(GRID.lower - 1, GRID.upper + 1, (n, 3)).astype(np.float32)
    points = rng.uniform(GRID.lower, GRID.upper, (n, 3)).astype(np.float32)
    return origins, points


def test_traverse_batch_vmap_equals_loop_and_chunking():
    origins, points = _random_rays(21)
    buf0 = jnp.full((V.default_max_steps(GRID),), -1, jnp.int32)
    batch = jax.jit(lambda o, d, chunk_size: V.traverse_batch(GRID, o, d, 1.0, V._emit_all, buf0,
                                                              chunk_size=chunk_size),
                    static_argnames="chunk_size")
    ids_a, ov_a = batch(origins, points - origins, chunk_size=4096)
    ids_b, ov_b = batch(origins, points - origins, chunk_size=8)
    np.testing.assert_array_equal(ids_a, ids_b)
    np.testing.assert_array_equal(ov_a, ov_b)
    for r in range(len(origins)):
        got, _ = _walk(origins[r], points[r] - origins[r], 1.0)
        row = np.asarray(ids_a[r])
        assert list(row[row >= 0]) == got


@pytest.mark.parametrize("max_idx_bits", [22, 4])
def test_length_order_is_a_grouping_permutation(max_idx_bits):
    est = np.random.default_rng(4).gamma(2.0, 8.0, 203).astype(np.float32)
    est[:5] = [0.0, 5000.0, 70000.0, 1.5, 1.5]
    order = np.asarray(V._length_order(jnp.asarray(est), max_idx_bits=max_idx_bits))
    assert sorted(order.tolist()) == list(range(len(est)))
    key = np.ceil(est)
    block = 1 << max_idx_bits if max_idx_bits < 8 else len(est)
    for b in range(0, len(est), block):  # ascending lengths within each sort block
        assert np.all(np.diff(key[order[b:b + block]]) >= 0)


# --------------------------------------------------------------------------------------------
# carving


def reference_carve(grid, origins, points, valid=None, model=None):
    """Python loop: bin, then walk each ray with the exact reference until OCCUPIED."""
    valid = np.ones(len(origins), bool) if valid is None else valid
    m = np.zeros(grid.size, np.uint8) if model is None else np.asarray(model).ravel().copy()
    for p, ok in zip(points, valid, strict=True):
        ijk = np.floor((p.astype(np.float32) - np.float32(grid.lower)) / np.float32(0.5))
        if ok and np.all(ijk >= 0) and np.all(ijk < grid.shape):
            m[grid.flat(ijk.astype(int))] = V.OCCUPIED
    occ = m == V.OCCUPIED
    for o, p, ok in zip(origins, points, valid, strict=True):
        if not ok:
            continue
        for vid in reference_voxels(grid, o, p - o, 1.0):
            if occ[vid]:
                break
            m[vid] = max(m[vid], V.EMPTY)
    return m.reshape(grid.shape)


@pytest.fixture(scope="module")
def rays():
    origins, points = _random_rays(60, seed=3)
    # Make some rays share endpoints so occlusion between rays happens.
    points[30:45] = points[:15] + np.float32(0.3)
    valid = np.ones(60, bool)
    valid[::7] = False
    return origins, points, valid


def test_carve_matches_reference(rays):
    origins, points, valid = rays
    got = np.asarray(V.carve(GRID, origins, points, valid=valid))
    want = reference_carve(GRID, origins, points, valid)
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.uint8
    assert {V.EMPTY, V.OCCUPIED} <= set(np.unique(got).tolist())


def test_carve_order_and_chunk_invariant(rays):
    origins, points, valid = rays
    a = np.asarray(V.carve(GRID, origins, points, valid=valid))
    perm = np.random.default_rng(0).permutation(len(origins))
    b = np.asarray(V.carve(GRID, origins[perm], points[perm], valid=valid[perm], chunk_size=7))
    c = np.asarray(V.carve(GRID, origins, points, valid=valid, chunk_size=1))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)


def test_carve_on_top_of_model_and_states_only_grow(rays):
    origins, points, valid = rays
    prior = np.zeros(GRID.shape, np.uint8)
    prior[0, 0, :] = V.OCCUPIED
    prior[3, 4, 2] = V.EMPTY
    got = np.asarray(V.carve(GRID, origins, points, model=prior, valid=valid))
    np.testing.assert_array_equal(got, reference_carve(GRID, origins, points, valid, prior))
    assert np.all(got >= prior)


def test_carve_outside_points_and_miss_rays():
    # Origin outside, point beyond the far side: carves the whole crossing.
    o = np.array([[-3.0, -1.75, 0.75]], np.float32)
    p = np.array([[5.0, -1.75, 0.75]], np.float32)
    got = np.asarray(V.carve(GRID, o, p))
    assert np.all(got[:, 0, 0] == V.EMPTY) and np.sum(got != V.UNSEEN) == 4
    # A miss carves only when asked, up to the range.
    d = np.array([[1.0, 0.0, 0.0]], np.float32)
    off = np.asarray(V.carve(GRID, o, o, valid=np.array([False])))
    assert np.all(off == V.UNSEEN)
    on = np.asarray(V.carve(GRID, o, o, valid=np.array([False]), miss_directions=d,
                            miss_range=3.0))
    assert on[:, 0, 0].tolist() == [V.EMPTY, V.EMPTY, V.UNSEEN, V.UNSEEN]


def test_carve_documented_edge_results():
    o = np.array([[0.1, 0.1, 1.1]], np.float32)
    got = np.asarray(V.carve(GRID, o, o))  # point == origin: binned, nothing carved
    assert np.sum(got == V.OCCUPIED) == 1 and np.sum(got == V.EMPTY) == 0
    empty = np.asarray(V.carve(GRID, np.zeros((0, 3)), np.zeros((0, 3))))
    assert empty.shape == GRID.shape and not empty.any()


@pytest.mark.parametrize("bad, match", [
    (dict(points=np.array([[np.nan, 0.0, 1.0]])), "points must be finite"),
    (dict(origins=np.array([[0.0, np.inf, 1.0]])), "origins must be finite"),
    (dict(points=np.zeros((2, 3))), "same shape"),
    (dict(valid=np.ones(3, bool)), "valid must have shape"),
    (dict(max_steps=0), "max_steps"),
    (dict(chunk_size=0), "chunk_size"),
    (dict(model=np.zeros((2, 2, 2), np.uint8)), "model must have the grid shape"),
    (dict(miss_range=3.0), "together"),
])
def test_carve_bad_input(bad, match):
    kw = dict(origins=np.zeros((1, 3)), points=np.ones((1, 3)))
    kw.update(bad)
    with pytest.raises(ValueError, match=match):
        V.carve(GRID, **kw)


def test_carve_overflow_raises():
    o = np.array([[-0.9, -1.9, 0.6]], np.float32)
    with pytest.raises(RuntimeError, match="max_steps"):
        V.carve(GRID, o, o + np.float32([1.9, 2.4, 1.4]), max_steps=2)


def test_carve_jit_vmaps_over_passes(rays):
    origins, points, valid = rays
    o2 = np.stack([origins, origins[::-1]])
    p2 = np.stack([points, points[::-1] + np.float32(0.1)])
    v2 = np.stack([valid, valid[::-1]])
    models, overflow = jax.vmap(lambda o, p, v: V.carve_jit(GRID, o, p, None, v,
                                                            chunk_size=64))(o2, p2, v2)
    for b in range(2):
        np.testing.assert_array_equal(models[b], V.carve(GRID, o2[b], p2[b], valid=v2[b]))
    assert not np.any(overflow)


@pytest.mark.parametrize("devices", [1, None])
def test_carve_does_not_recompile(rays, devices):
    origins, points, valid = rays
    jit_before = V.carve_jit._cache_size(), V._carve_per_device._cache_size()
    V.carve(GRID, origins, points, valid=valid, devices=devices)
    count = runtime.compile_count
    before = count(V.carve_jit), count(V._carve_per_device)
    V.carve(GRID, origins + np.float32(0.01), points, valid=valid, devices=devices)
    assert (count(V.carve_jit), count(V._carve_per_device)) == before
    assert sum(before) >= 1
    # The host wrapper calls the cached executable, never the jit's own dispatch.
    assert (V.carve_jit._cache_size(), V._carve_per_device._cache_size()) == jit_before


def test_carve_over_devices_equals_one_device(rays):
    # conftest gives two host devices: the rays are split over them and the models merged.
    assert len(jax.local_devices()) == 2
    origins, points, valid = rays
    o, p, v = origins[:59], points[:59], valid[:59]  # odd count: one padding ray
    prior = np.zeros(GRID.shape, np.uint8)
    prior[1, 2, :] = V.OCCUPIED
    miss = np.tile(np.float32([[0.3, -1.0, 0.2]]), (59, 1))
    kw = dict(model=prior, valid=v, miss_directions=miss, miss_range=2.5)
    one = np.asarray(V.carve(GRID, o, p, devices=1, **kw))
    two = V.carve(GRID, o, p, devices=2, **kw)
    np.testing.assert_array_equal(np.asarray(two), one)
    assert two.devices() == {jax.local_devices()[0]}
    np.testing.assert_array_equal(np.asarray(V.carve(GRID, o, p, valid=v, devices=2)),
                                  reference_carve(GRID, o, p, v))
    # A model committed to the first device (an earlier result) is a valid prior.
    again = V.carve(GRID, o[::-1], p[::-1], model=two, valid=v[::-1], devices=2)
    np.testing.assert_array_equal(np.asarray(again), np.asarray(
        V.carve(GRID, o[::-1], p[::-1], model=one, valid=v[::-1], devices=1)))
    assert {V.EMPTY, V.OCCUPIED} <= set(np.unique(one).tolist())


@pytest.mark.parametrize("devices", [0, 3, []])
def test_carve_bad_devices(devices):
    with pytest.raises(ValueError, match="devices"):
        V.carve(GRID, np.zeros((1, 3)), np.ones((1, 3)), devices=devices)


def test_merge_order_independent(rays):
    origins, points, valid = rays
    a = (origins[:25], points[:25], valid[:25])
    b = (origins[25:], points[25:], valid[25:])
    ab = np.asarray(V.merge(GRID, a, b))
    ba = np.asarray(V.merge(GRID, b, a))
    np.testing.assert_array_equal(ab, ba)
    np.testing.assert_array_equal(ab, reference_carve(GRID, origins, points, valid))

    class Scan:  # a stand-in with the sensors.Scan fields and a leading (m,) axis
        def __init__(self, o, p, v):
            self.origins, self.points, self.valid = o[None], p[None], v[None]

    np.testing.assert_array_equal(V.merge(GRID, Scan(*b), a), ab)
    with pytest.raises(ValueError, match="at least one source"):
        V.merge(GRID)


def test_occupancy_bins_points():
    pts = np.array([[-1.0, -2.0, 0.5], [0.99, 0.49, 1.99], [1.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    occ = np.asarray(V.occupancy(GRID, pts, valid=np.array([True, True, True, True])))
    assert occ[0, 0, 0] == V.OCCUPIED and occ[3, 4, 2] == V.OCCUPIED
    assert np.sum(occ == V.OCCUPIED) == 2  # the other two are outside (half-open grid)
    occ = np.asarray(V.occupancy(GRID, pts, valid=np.array([False, True, True, True])))
    assert np.sum(occ == V.OCCUPIED) == 1


# --------------------------------------------------------------------------------------------
# visibility prediction


def _reference_visible(model, origins, directions, max_range, gain, depth):
    flat = np.asarray(model).ravel()
    out = []
    for o, d in zip(origins, directions, strict=True):
        u = d / np.linalg.norm(d)
        seq = reference_voxels(GRID, o, u.astype(np.float32), max_range)
        if gain == "first":
            hit = next((v for v in seq if flat[v] != V.EMPTY), None)
            out.append(hit if hit is not None and flat[hit] == V.UNSEEN else -1)
        else:
            ids = []
            for v in seq:
                if flat[v] == V.OCCUPIED or len(ids) == depth:
                    break
                if flat[v] == V.UNSEEN:
                    ids.append(v)
            out.append(ids + [-1] * (depth - len(ids)))
    return np.asarray(out)


@pytest.fixture(scope="module")
def view_case():
    rng = np.random.default_rng(5)
    model = rng.choice([V.UNSEEN, V.EMPTY, V.EMPTY, V.OCCUPIED], GRID.shape).astype(np.uint8)
    origins = rng.uniform(GRID.lower - 0.5, GRID.upper + 0.5, (30, 3)).astype(np.float32)
    directions = rng.normal(size=(30, 3)).astype(np.float32)
    return model, origins, directions


@pytest.mark.parametrize("gain, depth", [("first", 1), ("depth", 3)])
def test_visible_unseen_matches_reference(view_case, gain, depth):
    model, origins, directions = view_case
    got = np.asarray(V.visible_unseen(model, GRID, origins, directions, 2.5, gain=gain,
                                      depth=depth))
    want = _reference_visible(model, origins, directions, 2.5, gain, depth)
    np.testing.assert_array_equal(got, want)
    assert np.any(want >= 0) and np.any(want == -1)


def test_visible_unseen_chunk_vmap_and_flags(view_case):
    model, origins, directions = view_case
    a, ov = V.visible_unseen(model, GRID, origins, directions, np.inf, return_overflow=True)
    b = V.visible_unseen(model, GRID, origins, directions, np.inf, chunk_size=4)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (30,) and a.dtype == jnp.int32 and not np.any(ov)
    # The kernel vmapped over candidate views, as the planner does.
    stacked, _ = jax.vmap(lambda o: V.visible_unseen_jit(model, GRID, o, directions, 2.0,
                                                         chunk_size=16))(
        jnp.stack([origins, origins + 0.25]))
    np.testing.assert_array_equal(stacked[0],
                                  V.visible_unseen(model, GRID, origins, directions, 2.0))
    with pytest.raises(TypeError, match="visible_unseen_jit"):
        jax.vmap(lambda o: V.visible_unseen(model, GRID, o, directions, 2.0))(origins[None])
    with pytest.raises(ValueError, match="gain"):
        V.visible_unseen(model, GRID, origins, directions, 2.0, gain="sum")
    with pytest.raises(ValueError, match="depth"):
        V.visible_unseen(model, GRID, origins, directions, 2.0, gain="depth", depth=0)
    with pytest.raises(ValueError, match="max_range"):
        V.visible_unseen(model, GRID, origins, directions, np.nan)


# --------------------------------------------------------------------------------------------
# coverage, regions, precision


@pytest.fixture(scope="module")
def truth():
    t = np.zeros(GRID.shape, bool)
    t[:, :, 1] = True
    return t


def test_coverage_definition(truth):
    as_model = np.where(truth, V.OCCUPIED, V.EMPTY).astype(np.uint8)
    assert V.coverage(as_model, truth) == 1.0
    assert V.coverage(np.zeros(GRID.shape, np.uint8), truth) == 0.0
    half = np.zeros(GRID.shape, np.uint8)
    half[:2, :, 1] = V.OCCUPIED
    half[:, :, 2] = V.OCCUPIED  # extra voxels do not raise coverage
    assert V.coverage(half, truth) == pytest.approx(0.5)
    region = np.zeros(GRID.shape, bool)
    region[:2] = True
    assert V.coverage(half, truth, region) == 1.0
    assert np.isnan(V.coverage(half, np.zeros(GRID.shape, bool)))


def test_precision(truth):
    model = np.zeros(GRID.shape, np.uint8)
    model[:, :, 1] = V.OCCUPIED
    assert V.precision(model, truth) == 1.0
    model[0, 0, 2] = V.OCCUPIED  # one voxel off the truth: within tolerance
    assert V.precision(model, truth) == 1.0
    shifted = np.zeros((5, 5, 5), bool)
    shifted[2, 2, 2] = True
    far = np.zeros((5, 5, 5), np.uint8)
    far[0, 0, 0] = far[2, 2, 2] = far[3, 3, 3] = far[4, 2, 2] = V.OCCUPIED
    # brute force: Chebyshev distance <= 1 from (2, 2, 2)
    assert V.precision(far, shifted) == pytest.approx(2 / 4)
    assert V.precision(far, shifted, tolerance=2) == 1.0
    # The one false-occupied share: an empty model holds no wrong data.
    assert V.false_occupied_rate(far, shifted) == pytest.approx(2 / 4)
    empty = np.zeros((5, 5, 5), np.uint8)
    assert V.false_occupied_rate(empty, shifted) == 0.0 and V.precision(empty, shifted) == 1.0
    occ, false = V.false_occupied_counts(far, V.dilate(shifted, 1))
    assert (int(occ), int(false)) == (4, 2)
    np.testing.assert_array_equal(V.false_occupied_share(np.array([2, 0]), np.array([4, 0])),
                                  [0.5, 0.0])


def test_dilate_matches_brute_force():
    rng = np.random.default_rng(2)
    m = rng.random((6, 5, 4)) < 0.08
    got = np.asarray(V.dilate(m, 1))
    idx = np.argwhere(m)
    grid_idx = np.indices(m.shape).reshape(3, -1).T
    want = np.zeros(m.size, bool)
    for p in idx:
        want |= np.max(np.abs(grid_idx - p), axis=1) <= 1
    np.testing.assert_array_equal(got, want.reshape(m.shape))


def test_region_masks_partition_and_coverage_by_region():
    grid = VoxelGrid((-20.0, -20.0, -12.0), 1.0, (40, 40, 14))
    masks = V.region_masks(grid, pit_radius=8.0, pit_depth=10.0, keepout_width=4.0)
    total = sum(m.astype(int) for m in masks.values())
    assert set(masks) == {"pit_floor", "pit_wall", "rim", "terrain"}
    assert np.all(total == 1)
    assert all(m.any() for m in masks.values())
    # a voxel centre at (0.5, 0.5, -9.5) is floor; (8.5, 0.5, -5.5) wall; (10.5, 0.5, 0.5) rim
    ijk = lambda x, y, z: tuple(grid.index(np.array([x, y, z])))
    assert masks["pit_floor"][ijk(0.5, 0.5, -9.5)]
    assert masks["pit_wall"][ijk(8.5, 0.5, -5.5)]
    assert masks["rim"][ijk(10.5, 0.5, 0.5)]
    assert masks["terrain"][ijk(15.5, 0.5, 0.5)]
    truth = np.zeros(grid.shape, bool)
    truth[:, :, 11] = True
    model = np.where(truth & masks["rim"], V.OCCUPIED, V.UNSEEN).astype(np.uint8)
    cov = V.coverage_by_region(model, truth, masks)
    assert cov["rim"] == 1.0 and cov["terrain"] == 0.0 and np.isnan(cov["pit_floor"])
    assert 0.0 < cov["all"] < 1.0
    with pytest.raises(ValueError, match="pit_radius"):
        V.region_masks(grid, pit_radius=-1.0, pit_depth=10.0)
