"""Hazard maps (hazards.py): thresholds on synthetic slopes, steps, rocks and unknown cells,
the keep-out disk, vmap over thresholds and maps, the voxel and scene surfaces, and the
scene's rocks as an independent reference."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skylight_jax.core import checks
from skylight_jax.core.errors import ConfigError
from skylight_jax.terrain import hazards, paths
from skylight_jax.terrain.hazards import (
    FLAG_KEEPOUT,
    FLAG_SLOPE,
    FLAG_STEP,
    FLAG_UNKNOWN,
    HazardMap,
    MapFrame,
    TerrainConfig,
)
from skylight_jax.voxels import traversal
from skylight_jax.voxels.grid import VoxelGrid

N = 40
CELL = 0.5
FRAME = MapFrame(x0=0.25, y0=0.25, cell=CELL, nx=N, ny=N)
CFG = TerrainConfig()
FAR = (1e3, 1e3)  # a keep-out disk off the map
XY = FRAME.centers()
FIT_K, FOOT_K = hazards.window_cells(CFG, CELL)
INTERIOR = (slice(FIT_K, N - FIT_K), slice(FIT_K, N - FIT_K))


def _map(height, known=None, cfg=CFG, *, center=FAR, radius=1.0, q=0.0) -> HazardMap:
    known = np.ones(FRAME.shape, bool) if known is None else known
    return hazards.hazard_map(height, known, FRAME, cfg, keepout_center=center,
                              keepout_radius=radius, quantization_m=q)


# The kernel with the default windows, for maps the host wrapper refuses (nothing passable).
_kernel = functools.partial(hazards.hazard_map_jit, frame=FRAME, fit_k=FIT_K, foot_k=FOOT_K,
                            unknown_impassable=False)


def _kernel_map(height, slope=20.0, step=0.25, unknown_cost=2.0, q=0.0):
    return _kernel(np.float32(height), np.ones(FRAME.shape, bool), slope, step, unknown_cost,
                   q, jnp.asarray(FAR, jnp.float32), 1.0)


def _plane(deg, azimuth):
    g = np.tan(np.radians(deg))
    return g * (np.cos(azimuth) * XY[..., 0] + np.sin(azimuth) * XY[..., 1])


GRID = VoxelGrid((0.0, 0.0, -2.0), CELL, (N, N, 16))


def _voxelize(height):
    """A voxel model whose surface voxel in each column holds `height` (nan: none)."""
    model = np.full(GRID.shape, traversal.UNSEEN, np.uint8)
    k = np.floor((height - GRID.origin[2]) / CELL)
    ok = np.isfinite(k)
    i, j = np.nonzero(ok)
    kk = k[ok].astype(int)
    model[i, j, kk] = traversal.OCCUPIED
    below = np.arange(GRID.shape[2])[None, None, :] < np.where(ok, k, -1)[..., None]
    model[below & (model == traversal.UNSEEN)] = traversal.OCCUPIED  # the ground beneath
    return model


def test_window_cells_round_to_odd_cells():
    assert hazards.window_cells(CFG, 0.5) == (2, 1)  # 2.5 m -> 5 cells, 1 m -> 3 cells
    assert hazards.window_cells(CFG, 0.25) == (5, 2)  # 2.5 m -> 11 cells, 1 m -> 5 cells
    assert hazards.window_cells(TerrainConfig(slope_window_m=0.1), 1.0) == (1, 1)


def test_flat_ground_has_no_flags_and_unit_cost():
    hm = _map(np.full(FRAME.shape, 3.7))
    assert not np.asarray(hm.flags).any()
    np.testing.assert_allclose(np.asarray(hm.cost), 1.0)
    np.testing.assert_allclose(np.asarray(hm.slope_deg), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(hm.step_m), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(hm.height), 3.7, rtol=1e-6)


@pytest.mark.parametrize("azimuth", [0.0, 0.7, 2.5])
def test_inclined_planes_slope_and_flag(azimuth):
    for deg, flagged in ((10.0, False), (30.0, True)):
        hm = _kernel_map(_plane(deg, azimuth))
        slope = np.asarray(hm.slope_deg)
        np.testing.assert_allclose(slope, deg, atol=0.5)
        flags = np.asarray(hm.flags)
        assert np.all(((flags & FLAG_SLOPE) > 0) == flagged)
        assert not (flags & FLAG_STEP).any()  # a plane is no step at any slope
        cost = np.asarray(hm.cost)
        if flagged:
            assert np.all(np.isinf(cost))
        else:
            np.testing.assert_allclose(cost, 1 / np.cos(np.radians(deg)), rtol=1e-3)


@pytest.mark.parametrize("azimuth", [0.0, 1.1])
def test_step_on_a_slope_is_measured_against_the_slope(azimuth):
    # 15 deg ground (a raw max - min over 1.5 m would read 0.4 m) with a 0.3 m ledge at x = 10
    z = _plane(15.0, azimuth) + np.where(XY[..., 0] > 10.0, 0.3, 0.0)
    hm = _map(z)
    step = np.asarray(hm.flags)[:, N // 2] & FLAG_STEP
    assert set(np.flatnonzero(step)) == {19, 20}


@pytest.mark.parametrize(("height", "flagged"), [(0.3, True), (0.2, False)])
def test_single_step_edge(height, flagged):
    edge = 20  # cells i >= 20 are raised
    z = np.where(np.arange(N)[:, None] >= edge, height, 0.0) * np.ones((1, N))
    hm = _map(z)
    flags = np.asarray(hm.flags)
    step_cols = set(np.flatnonzero((flags & FLAG_STEP).any(axis=1)))
    if flagged:
        # the cells whose footprint (3 cells at 0.5 m) straddles the edge, and no others
        assert step_cols == {edge - 1, edge}
        assert np.all(flags[edge - 1:edge + 1] & FLAG_STEP)
        np.testing.assert_allclose(np.asarray(hm.step_m)[edge - 1:edge + 1], height,
                                   atol=1e-5)
        assert np.all(np.isinf(np.asarray(hm.cost)[edge - 1:edge + 1]))
    else:
        assert not step_cols
    assert not (flags & FLAG_SLOPE).any()


@pytest.mark.parametrize(("height", "flagged"), [(0.3, True), (0.2, False)])
def test_single_box_rock(height, flagged):
    z = np.zeros(FRAME.shape)
    z[18:20, 24:26] = height  # a 1 m x 1 m box
    flags = np.asarray(_map(z).flags)
    step = (flags & FLAG_STEP) > 0
    if flagged:
        expect = np.zeros(FRAME.shape, bool)
        expect[18 - FOOT_K:20 + FOOT_K, 24 - FOOT_K:26 + FOOT_K] = True
        np.testing.assert_array_equal(step, expect)
    else:
        assert not step.any()
    assert not (flags & FLAG_SLOPE).any()


@pytest.mark.parametrize("policy", ["cost", "impassable"])
def test_unknown_cells(policy):
    cfg = TerrainConfig(unknown=policy, unknown_cost=3.0)
    z = _plane(10.0, 0.3)
    known = np.ones(FRAME.shape, bool)
    known[10:14, 20:23] = False
    z_in = np.where(known, z, np.nan)  # nan in unknown cells is allowed
    hm = _map(z_in, known, cfg)
    flags = np.asarray(hm.flags)
    np.testing.assert_array_equal((flags & FLAG_UNKNOWN) > 0, ~known)
    assert not (flags & (FLAG_SLOPE | FLAG_STEP)).any()
    hole = ~known
    # slope and height of the hole from its known neighbours (the plane)
    np.testing.assert_allclose(np.asarray(hm.slope_deg)[hole], 10.0, atol=0.5)
    np.testing.assert_allclose(np.asarray(hm.height)[hole], z[hole], atol=1e-3)
    cost = np.asarray(hm.cost)
    sec = 1 / np.cos(np.radians(10.0))
    if policy == "cost":
        np.testing.assert_allclose(cost[hole], 3.0 * sec, rtol=1e-3)
    else:
        assert np.all(np.isinf(cost[hole]))
    np.testing.assert_allclose(cost[known], sec, rtol=1e-3)
    assert not np.asarray(hm.known)[hole].any()


def test_unknown_far_from_data_is_nan_height_and_unknown_plane_cells():
    known = np.zeros(FRAME.shape, bool)
    known[0:6, 0:6] = True
    known[30, 30] = True  # an isolated cell: no plane can be fitted around it
    hm = _map(np.zeros(FRAME.shape), known)
    assert np.isnan(np.asarray(hm.height)[20, 20])
    flags = np.asarray(hm.flags)
    assert flags[30, 30] & FLAG_UNKNOWN
    assert not flags[2, 2] & FLAG_UNKNOWN


def test_all_unknown_impassable_is_refused():
    cfg = TerrainConfig(unknown="impassable")
    with pytest.raises(ConfigError, match=r"no passable cell.*1600 unknown"):
        _map(np.zeros(FRAME.shape), np.zeros(FRAME.shape, bool), cfg)
    # with the cost policy the same map is usable
    hm = _map(np.zeros(FRAME.shape), np.zeros(FRAME.shape, bool))
    np.testing.assert_allclose(np.asarray(hm.cost), CFG.unknown_cost)


def test_keepout_disk():
    center, radius = (7.3, 11.1), 4.2
    hm = _map(np.zeros(FRAME.shape), center=center, radius=radius)
    inside = np.hypot(XY[..., 0] - center[0], XY[..., 1] - center[1]) < radius
    flags = np.asarray(hm.flags)
    np.testing.assert_array_equal((flags & FLAG_KEEPOUT) > 0, inside)
    np.testing.assert_array_equal(np.isinf(np.asarray(hm.cost)), inside)
    assert inside.sum() > 150


def test_unknown_map():
    r = paths.keepout_radius(3.0, 2.0)
    hm = hazards.unknown_map(FRAME, CFG, keepout_center=(10.0, 10.0), keepout_radius=r)
    inside = np.hypot(XY[..., 0] - 10.0, XY[..., 1] - 10.0) < r
    flags = np.asarray(hm.flags)
    assert np.all(flags & FLAG_UNKNOWN)
    np.testing.assert_array_equal((flags & FLAG_KEEPOUT) > 0, inside)
    cost = np.asarray(hm.cost)
    np.testing.assert_array_equal(cost[~inside], 1.0)
    assert np.all(np.isinf(cost[inside]))
    with pytest.raises(ConfigError, match="no passable cell"):
        hazards.unknown_map(FRAME, CFG, keepout_center=(10.0, 10.0), keepout_radius=100.0)


def _rough_scene_map(seed=0):
    rng = np.random.default_rng(seed)
    z = _plane(12.0, 0.4) + 0.05 * rng.standard_normal(FRAME.shape)
    z[rng.random(FRAME.shape) < 0.01] += 0.4  # rocks
    return z


def test_vmap_over_thresholds_equals_separate_calls():
    z = np.float32(_rough_scene_map())
    known = np.ones(FRAME.shape, bool)
    known[5:8, 5:30] = False
    slopes = jnp.asarray([10.0, 15.0, 25.0])
    steps = jnp.asarray([0.1, 0.25, 0.5])
    costs = jnp.asarray([1.0, 2.0, 4.0])
    center = jnp.asarray([10.0, 10.0], jnp.float32)
    batched = jax.vmap(_kernel, in_axes=(None, None, 0, 0, 0, None, None, None))(
        z, known, slopes, steps, costs, 0.0, center, 3.0)
    flag_sets = set()
    for b in range(3):
        one = _kernel(z, known, slopes[b], steps[b], costs[b], 0.0, center, 3.0)
        for name, x, y in zip(HazardMap._fields, batched, one, strict=True):
            # float32 round-off may differ between the fused batched and single programs
            np.testing.assert_allclose(np.asarray(x)[b], np.asarray(y), rtol=1e-5, atol=1e-6,
                                       err_msg=name)
        flag_sets.add(np.asarray(one.flags).tobytes())
    assert len(flag_sets) == 3  # the thresholds really differ in effect


def test_vmap_over_models_equals_separate_calls():
    models = np.stack([_voxelize(_rough_scene_map(s) * 0.3 + 1.0) for s in (4, 5)])
    models[1, 10:15, 10:20] = traversal.EMPTY  # unknown columns in one of them
    center = jnp.asarray(FAR, jnp.float32)

    def one(model):
        height, known = hazards.surface_from_model(model, GRID)
        return _kernel(height, known, 20.0, 0.25, 2.0, CELL, center, 1.0)

    batched = jax.vmap(one)(jnp.asarray(models))
    for b in range(2):
        single = hazards.model_hazard_map(models[b], GRID, CFG, keepout_center=FAR,
                                          keepout_radius=1.0)
        for name, x, y in zip(HazardMap._fields, batched, single, strict=True):
            np.testing.assert_allclose(np.asarray(x)[b], np.asarray(y), rtol=1e-5, atol=1e-6,
                                       err_msg=name)
    assert np.asarray(batched.flags)[1, 12, 15] & FLAG_UNKNOWN
    assert not np.asarray(batched.flags)[0, 12, 15] & FLAG_UNKNOWN


def test_host_wrapper_does_not_retrace_per_threshold():
    z = _rough_scene_map(1)
    _map(z)
    before = hazards.hazard_map_jit._cache_size()
    for slope in (12.0, 18.0, 30.0):
        _map(z, cfg=TerrainConfig(max_slope_deg=slope, max_step_m=slope / 60))
    assert hazards.hazard_map_jit._cache_size() == before


def _eqn_count(jaxpr) -> int:
    """Equations of a jaxpr, those of its sub-jaxprs (jit, loop bodies) included."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for v in eqn.params.values():
            for sub in v if isinstance(v, tuple | list) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += _eqn_count(inner)
    return n


def test_kernel_trace_does_not_grow_with_the_footprint():
    """The footprint and slope-window loops are traced once, not unrolled: the same number of
    equations for a 1 m footprint (3 x 3 cells) as for a 10 m one (21 x 21 cells)."""
    frame = MapFrame(0.25, 0.25, CELL, 48, 48)
    z, known = np.zeros(frame.shape, np.float32), np.ones(frame.shape, bool)
    counts = []
    for footprint in (1.0, 3.0, 10.0):
        fit_k, foot_k = hazards.window_cells(TerrainConfig(footprint_m=footprint), CELL)
        jaxpr = jax.make_jaxpr(functools.partial(
            hazards.hazard_map_jit, frame=frame, fit_k=fit_k, foot_k=foot_k,
            unknown_impassable=False))(z, known, 20.0, 0.25, 2.0, 0.0, jnp.zeros(2), 1.0)
        counts.append(_eqn_count(jaxpr.jaxpr))
    assert hazards.window_cells(TerrainConfig(footprint_m=10.0), CELL) == (10, 10)
    assert len(set(counts)) == 1, counts


# The kernel's loops as they were written before (Python loops unrolled into static slices):
# the reference the fori_loop versions must reproduce.
def _unrolled_pass(xs, lo, hi, powers, axis):
    n = xs.shape[axis]
    pad = [(0, 0)] * xs.ndim
    pad[axis] = (max(0, -lo), max(0, hi))
    xp = jnp.pad(xs, pad)
    out = {p: jnp.zeros_like(xs) for p in powers}
    for t in range(lo, hi + 1):
        sl = jax.lax.slice_in_dim(xp, t + max(0, -lo), t + max(0, -lo) + n, axis=axis)
        for p in powers:
            if p == 0 or t != 0:
                out[p] = out[p] + (float(t) ** p) * sl
    return out


def _unrolled_extremes(z, known, gx, gy, f):
    nx, ny = z.shape
    zp, kp = jnp.pad(z, f), jnp.pad(known, f)
    hi = raw_hi = jnp.full(z.shape, -jnp.inf, jnp.float32)
    lo = raw_lo = jnp.full(z.shape, jnp.inf, jnp.float32)
    for u in range(-f, f + 1):
        for v in range(-f, f + 1):
            zv = jax.lax.slice(zp, (f + u, f + v), (f + u + nx, f + v + ny))
            kv = jax.lax.slice(kp, (f + u, f + v), (f + u + nx, f + v + ny))
            r = zv - (gx * u + gy * v)
            hi, lo = jnp.where(kv, jnp.maximum(hi, r), hi), jnp.where(kv, jnp.minimum(lo, r), lo)
            raw_hi = jnp.where(kv, jnp.maximum(raw_hi, zv), raw_hi)
            raw_lo = jnp.where(kv, jnp.minimum(raw_lo, zv), raw_lo)
    return hi, lo, raw_hi, raw_lo


@pytest.mark.parametrize(("cell", "footprint", "exact"), [
    (0.5, 1.0, True),  # paper, mission, polar: windows of 5 and 3 cells
    (1.0, 1.0, True),  # quick, small: 3 and 3 cells
    (0.5, 2.0, True),  # 5 and 5 cells
    (0.5, 4.0, False),  # 9 and 9 cells: XLA may fuse the products t x into FMAs either way
])
def test_kernel_equals_the_unrolled_algorithm(cell, footprint, exact, monkeypatch):
    """Every field of the map, on random DEMs with rocks and unknown cells, equals the map of
    the same kernel with its loops unrolled as before, to the bit for the presets' windows."""
    frame = MapFrame(-3.0, 1.5, cell, 34, 29)
    rng = np.random.default_rng(int(10 * (cell + footprint)))
    z = np.cumsum(rng.normal(0.0, 0.1, frame.shape), axis=0) + rng.normal(0.0, 0.05, frame.shape)
    z += (rng.random(frame.shape) < 0.04) * rng.uniform(0.1, 0.5, frame.shape)
    known = rng.random(frame.shape) > 0.15
    fit_k, foot_k = hazards.window_cells(TerrainConfig(footprint_m=footprint), cell)
    static = dict(frame=frame, fit_k=fit_k, foot_k=foot_k, unknown_impassable=False)
    args = (np.float32(z), known, 20.0, 0.25, 2.0)
    rest = (jnp.asarray([1.0, 4.0], jnp.float32), 2.0)
    new = [hazards.hazard_map_jit(*args, q, *rest, **static) for q in (0.0, cell)]
    monkeypatch.setattr(hazards, "_pass", _unrolled_pass)
    monkeypatch.setattr(hazards, "_footprint_extremes", _unrolled_extremes)
    # a new function object: a fresh trace with the unrolled loops, not the cached one
    ref_kernel = jax.jit(lambda *a, **kw: hazards.hazard_map_jit.__wrapped__(*a, **kw),
                         static_argnames=tuple(static))
    ref = [ref_kernel(*args, q, *rest, **static) for q in (0.0, cell)]
    for got, want in zip(new, ref, strict=True):
        assert np.asarray(want.flags & FLAG_STEP).any() and np.isfinite(want.cost).any()
        for name, x, y in zip(HazardMap._fields, got, want, strict=True):
            x, y = np.asarray(x), np.asarray(y)
            if exact:
                assert x.tobytes() == y.tobytes(), name
            elif name in ("height", "slope_deg", "step_m"):
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5, err_msg=name)


def test_a_footprint_wider_than_the_map_is_refused():
    """The footprint window (rounded to odd cells) must fit the map: 40 cells of 0.5 m hold
    windows of up to 39 cells, footprints below 20 m."""
    z = _rough_scene_map(2) * 0.1
    _map(z, cfg=TerrainConfig(footprint_m=19.9))
    with pytest.raises(ConfigError, match=r"^terrain\.footprint_m must be in \(0, 20\) metres "
                       r"\(.*40 x 40 cells\), got 20\.0$"):
        _map(z, cfg=TerrainConfig(footprint_m=20.0))
    tiny = MapFrame(0.0, 0.0, 1.0, 2, 9)
    with pytest.raises(ConfigError, match="terrain.footprint_m: no footprint fits"):
        hazards.hazard_map(np.zeros(tiny.shape), np.ones(tiny.shape, bool), tiny, CFG,
                           keepout_center=FAR, keepout_radius=1.0)


@pytest.mark.parametrize("cell", [0.5, 1.0])  # the presets' cells
def test_step_cells_hold_every_footprint_over_a_rock(cell):
    """The rule the centre-line test rests on (module doc, step item 5): on flat ground a
    rock post at a cell corner (the 4 cells around it read its height) flags every cell from
    which the axis-aligned 1 m footprint of a rover centred anywhere in the cell reaches the
    post (its edge included), and only the cells whose window holds the post; on 0.5 m cells
    the two are the same cells (the window is the footprint plus one cell)."""
    n = 24
    frame = MapFrame(cell / 2, cell / 2, cell, n, n)
    post = np.array([12 * cell, 12 * cell])
    near = np.max(np.abs(frame.centers() - post), axis=-1)
    z = np.where(near < cell, 0.3, 0.0)
    hm = hazards.hazard_map(z, np.ones(frame.shape, bool), frame, CFG, keepout_center=FAR,
                            keepout_radius=1.0)
    step = (np.asarray(hm.flags) & FLAG_STEP) > 0
    reach = near <= CFG.footprint_m / 2 + cell / 2 + 1e-9
    window = near <= (hazards.window_cells(CFG, cell)[1] + 0.5) * cell + 1e-9
    assert np.all(step[reach])
    np.testing.assert_array_equal(step, window)
    assert np.array_equal(reach, window) == (cell == 0.5)


def test_surface_from_model_hand_built():
    model = np.full((3, 2, 5), traversal.UNSEEN, np.uint8)
    model[0, 0, 1] = traversal.OCCUPIED
    model[0, 1, [0, 3]] = traversal.OCCUPIED  # the highest OCCUPIED counts
    model[0, 1, 4] = traversal.EMPTY
    model[1, 0, :] = traversal.EMPTY  # seen empty: still no surface
    model[2, 1, 4] = traversal.OCCUPIED
    grid = VoxelGrid((-1.0, 2.0, 10.0), 0.5, (3, 2, 5))
    height, known = jax.device_get(hazards.surface_from_model(jnp.asarray(model), grid))
    expect = np.array([[10.75, 11.75], [np.nan, np.nan], [np.nan, 12.25]], np.float32)
    np.testing.assert_array_equal(known, np.isfinite(expect))
    np.testing.assert_allclose(height, expect)
    assert height.dtype == np.float32
    # bool ground truth reads the same
    h_bool, k_bool = hazards.surface_from_model(jnp.asarray(model == traversal.OCCUPIED), grid)
    np.testing.assert_array_equal(np.asarray(k_bool), known)
    # vmapped over a batch of models
    batch = np.stack([model, np.roll(model, 1, axis=0)])
    hb, kb = jax.vmap(lambda m: hazards.surface_from_model(m, grid))(jnp.asarray(batch))
    np.testing.assert_allclose(np.asarray(hb)[1], np.roll(expect, 1, axis=0))
    with pytest.raises(ConfigError, match="grid's shape"):
        hazards.surface_from_model(jnp.asarray(model[:2]), grid)


def test_quantization_allowance_on_voxel_planes():
    rng = np.random.default_rng(3)
    raw_steps = 0
    for _ in range(6):
        deg, az, off = rng.uniform(2.0, 18.0), rng.uniform(0, 2 * np.pi), rng.uniform(0, 0.5)
        z = _plane(deg, az) * 0.5 + off  # stays inside the grid's 8 m of z
        model = _voxelize(z)
        hm = hazards.model_hazard_map(model, GRID, CFG, keepout_center=FAR, keepout_radius=1.0)
        assert not (np.asarray(hm.flags) & FLAG_STEP).any()
        height, known = hazards.surface_from_model(jnp.asarray(model), GRID)
        raw = _map(np.asarray(height), np.asarray(known), q=0.0)
        raw_steps += int(np.count_nonzero(np.asarray(raw.flags) & FLAG_STEP))
    assert raw_steps > 0  # without the allowance the voxel staircase reads as steps


def test_model_hazard_map_sees_a_voxel_high_rock():
    z = np.full(FRAME.shape, 0.1)
    z[20, 20] = 1.1  # two voxels above the ground
    hm = hazards.model_hazard_map(_voxelize(z), GRID, CFG, keepout_center=FAR,
                                  keepout_radius=1.0)
    flags = np.asarray(hm.flags)
    assert flags[20, 20] & FLAG_STEP and flags[21, 19] & FLAG_STEP
    assert not flags[23, 20] & FLAG_STEP


@pytest.fixture(scope="module")
def small_scene():
    from skylight_jax.scene.generate import SceneConfig, make_scene

    # flat ground with rocks only (no roughness, no craters), so the rocks are the only steps;
    # the paper's 0.5 m lattice, and rocks of D <= 1 m, which raise their own post only
    return make_scene(SceneConfig.small(spacing=0.5, rock_d_max=1.0, roughness_rms=0.0,
                                        crater_a=0.0))


def _scene_frame(scene, cell):
    (xmin, ymin), (xmax, ymax) = scene.target_bounds
    return MapFrame(xmin + cell / 2, ymin + cell / 2, cell, int(round((xmax - xmin) / cell)),
                    int(round((ymax - ymin) / cell)))


def test_surface_from_scene(small_scene):
    scene = small_scene
    frame = _scene_frame(scene, 0.5)
    height, known = hazards.surface_from_scene(scene, frame)
    assert known.all() and height.shape == frame.shape and height.dtype == np.float32
    c = frame.centers()
    dist = np.hypot(c[..., 0] - scene.pit_center[0], c[..., 1] - scene.pit_center[1])
    out = dist > scene.pit_radius + frame.cell
    # outside the rim: the terrain's maximum over the cell, never below its centre sample
    centre = scene.terrain.sample(c[..., 0], c[..., 1])
    assert np.all(height[out] >= centre[out] - 1e-5)
    # a rock on a lattice post at a cell corner raises every cell around that corner
    usable = frame.inside(scene.rocks[:, :2]) & out[tuple(frame.cell_of(scene.rocks[:, :2]).T)]
    rock = scene.rocks[np.argmax(np.where(usable, scene.rocks[:, 2], 0.0))]
    for dx in (-0.25, 0.25):
        for dy in (-0.25, 0.25):
            i, j = frame.cell_of(rock[:2] + (dx, dy))
            assert height[i, j] >= scene.terrain.sample(rock[0], rock[1]) - 1e-5
    # inside the rim: the pit floor
    assert np.all(height[dist < scene.pit_radius - frame.cell] < -scene.pit_depth / 2)


def test_truth_map_flags_exactly_the_tall_rocks(small_scene):
    """Independent reference: the scene's rock list. Rocks are snapped to lattice posts and
    (at D <= 1 m on the 0.5 m lattice) raise that post only, by 0.5 D, so on a map whose cells
    have the lattice's size every post taller than max_step must make a STEP at the cell of
    the rock's centre, and no STEP may lie farther than the footprint from such a post."""
    scene = small_scene
    h = scene.config.lattice_spacing
    frame = _scene_frame(scene, h)
    r = paths.keepout_radius(scene.pit_radius, 7.5)
    hm = hazards.truth_hazard_map(scene, frame, CFG, keepout_center=scene.pit_center,
                                  keepout_radius=r)
    posts, inverse = np.unique(np.rint(scene.rocks[:, :2] / h).astype(int), axis=0,
                               return_inverse=True)
    post_height = np.bincount(inverse.ravel(), weights=scene.config.rock_height_ratio
                              * scene.rocks[:, 2])
    post_xy = posts * h
    rim = scene.pit_radius + 3 * h
    on_map = frame.inside(post_xy) & (np.hypot(*(post_xy - scene.pit_center).T) > rim)
    flags = np.asarray(hm.flags)
    tall = on_map & (post_height > CFG.max_step_m + 0.02)
    assert tall.sum() >= 5
    ij = frame.cell_of(post_xy[tall])
    hit = flags[ij[:, 0], ij[:, 1]] & FLAG_STEP
    assert np.all(hit), post_xy[tall][hit == 0]
    # no false STEP: each STEP cell off the rim has a tall post within its footprint window
    c = frame.centers()
    step_cells = c[((flags & FLAG_STEP) > 0)
                   & (np.hypot(c[..., 0] - scene.pit_center[0], c[..., 1]
                               - scene.pit_center[1]) > rim + 2 * h)]
    near = post_xy[post_height > CFG.max_step_m - 0.02]
    reach = (FOOT_K + 0.5) * h + 1e-6
    cheb = np.max(np.abs(step_cells[:, None, :] - near[None, :, :]), axis=-1)
    assert np.all(cheb.min(axis=1) <= reach)
    assert len(step_cells) >= 4 * tall.sum()  # the 2 x 2 cells around each tall post
    assert not (flags & FLAG_SLOPE)[np.isfinite(np.asarray(hm.height))].all()


def test_bad_inputs_name_the_field():
    z = np.zeros(FRAME.shape)
    with pytest.raises(ConfigError, match="height must be finite in known cells"):
        bad = z.copy()
        bad[3, 3] = np.nan
        _map(bad)
    with pytest.raises(ConfigError, match=r"height must have the frame's shape \(40, 40\)"):
        _map(np.zeros((40, 39)), np.ones((40, 39), bool))
    with pytest.raises(ConfigError, match="known must be a bool"):
        _map(z, np.ones(FRAME.shape, np.uint8))
    with pytest.raises(ConfigError, match="keepout_center"):
        _map(z, center=(np.nan, 0.0))
    with pytest.raises(ConfigError, match="keepout_radius"):
        _map(z, radius=-1.0)
    with pytest.raises(ConfigError, match="quantization_m"):
        _map(z, q=np.inf)
    with pytest.raises(ConfigError, match="must be a TerrainConfig"):
        hazards.hazard_map(z, np.ones(FRAME.shape, bool), FRAME, {"max_slope_deg": 3},
                           keepout_center=FAR, keepout_radius=1.0)
    with pytest.raises(TypeError, match="hazard_map_jit"):
        jax.jit(lambda h: _map(h))(z)


@pytest.mark.parametrize(("field", "value"), [
    ("max_slope_deg", float("nan")), ("max_slope_deg", 0.0), ("max_slope_deg", 91.0),
    ("max_step_m", float("inf")), ("max_step_m", 0.0), ("footprint_m", -1.0),
    ("slope_window_m", 0.0), ("slope_window_m", float("nan")), ("unknown", "maybe"),
    ("unknown_cost", 0.5), ("unknown_cost", float("nan")), ("connectivity", 4),
    ("connectivity", True), ("connectivity", 8.0), ("detection_range_m", 0.0),
    ("snap_radius_m", -0.1), ("execute", "yes"),
])
def test_terrain_config_validation(field, value):
    with pytest.raises(ConfigError, match=f"TerrainConfig.{field} must be") as info:
        TerrainConfig(**{field: value})
    assert "\n" not in str(info.value)


def test_terrain_config_resolved():
    cfg = TerrainConfig()
    assert cfg.slope_window_m is None
    assert cfg.resolved().slope_window_m == hazards.SLOPE_WINDOW_MIN_M
    assert TerrainConfig(footprint_m=3.0).resolved().slope_window_m == 3.0
    assert TerrainConfig(slope_window_m=1.0).resolved().slope_window_m == 1.0
    assert checks.derived(cfg) == {"slope_window_m": 2.5}
    r = cfg.resolved()
    assert r.resolved() is r and hash(r) == hash(TerrainConfig(slope_window_m=2.5))
    assert TerrainConfig(connectivity=8).connectivity == 8


def test_map_frame():
    grid = VoxelGrid((-10.0, 4.0, -3.0), 0.5, (8, 6, 3))
    f = MapFrame.from_grid(grid)
    assert f == MapFrame(-9.75, 4.25, 0.5, 8, 6) and hash(f) == hash(MapFrame(-9.75, 4.25,
                                                                              0.5, 8, 6))
    c = f.centers()
    assert c.shape == (8, 6, 2) and c.dtype == np.float64
    np.testing.assert_allclose(c[:, 0, 0], grid.centers(0))
    np.testing.assert_allclose(c[0, :, 1], grid.centers(1))
    ij = np.array([[0, 0], [7, 5], [3, 2]])
    np.testing.assert_array_equal(f.cell_of(f.to_xy(ij)), ij)
    np.testing.assert_array_equal(f.cell_of(f.to_xy(ij) + 0.24), ij)
    pts = np.array([[-10.0, 4.0], [-6.01, 6.99], [-6.0, 5.0], [-10.01, 5.0]])
    np.testing.assert_array_equal(f.inside(pts), [True, True, False, False])
    np.testing.assert_array_equal(f.cell_of(pts), [[0, 0], [7, 5], [7, 2], [0, 2]])
    assert f.cell_of(pts).dtype == np.int64
    with pytest.raises(ConfigError, match="MapFrame.cell"):
        MapFrame(0.0, 0.0, 0.0, 3, 3)
    with pytest.raises(ConfigError, match="MapFrame.nx"):
        MapFrame(0.0, 0.0, 1.0, 0, 3)
