"""Scene synthesis: geometry against Embree ray casts, topology, statistics, determinism."""

import dataclasses
import math

import numpy as np
import pytest
import trimesh

from skylight_jax.core.errors import ConfigError
from skylight_jax.scene import generate as sc
from skylight_jax.scene.generate import SceneConfig, make_scene

# A paper-sized pit on a coarse, small terrain (fast to build, same pit geometry).
PIT = dict(terrain_size=200.0, spacing=1.0, crater_d_max=25.0)


@pytest.fixture(scope="module")
def small():
    return make_scene(SceneConfig.small())


@pytest.fixture(scope="module")
def small_undercut():
    return make_scene(SceneConfig.small(pit_undercut=4.0))


# A crater instead of a pit: a bowl (negative undercut) with a raised rim (negative funnel).
BOWL = dict(pit_undercut=-6.0, undercut_lip=1.0, funnel_width_ratio=1.0,
            funnel_depth_ratio=-0.25, mound_height=0.0)


@pytest.fixture(scope="module")
def small_bowl():
    return make_scene(SceneConfig.small(**BOWL))


@pytest.fixture(scope="module", params=[
    SceneConfig(**PIT), SceneConfig(pit_undercut=15.0, **PIT),
    SceneConfig.small(pit_undercut=4.0, seed=7)], ids=["vertical", "undercut15", "small4"])
def pit_scene(request):
    return make_scene(request.param)


def first_hits(mesh, origins, directions):
    """Embree first hits: (n,) z of the hit point (nan for a miss), (n,) triangle (-1)."""
    loc, ray, tri = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    z = np.full(len(origins), np.nan)
    z[ray] = loc[:, 2]
    t = np.full(len(origins), -1)
    t[ray] = tri
    return z, t


def down(xy, z0=200.0):
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    origins = np.column_stack([xy, np.full(len(xy), z0)])
    return origins, np.tile([0.0, 0.0, -1.0], (len(xy), 1))


def parts(mesh):
    """Face index slices of the named mesh parts, in build order."""
    counts = mesh.metadata["skylight_jax"]["parts"]
    ends = np.cumsum(list(counts.values()))
    return {k: slice(e - c, e) for (k, c), e in zip(counts.items(), ends, strict=True)}


# ----------------------------------------------------------------------------- config


def test_defaults_are_the_papers():
    cfg = SceneConfig()
    assert (cfg.terrain_size, cfg.target_size, cfg.pit_radius, cfg.pit_depth) == (
        600.0, 100.0, 30.0, 40.0)
    assert cfg.spacing <= 0.5 and cfg.lattice_spacing <= 0.5
    assert cfg.pit_undercut == 0.0 and cfg.seed == 0 and cfg.crater_a == 0.08
    hash(cfg)  # static config: hashable


@pytest.mark.parametrize("field, value", [
    ("terrain_size", 0.0), ("terrain_size", -5.0), ("terrain_size", float("nan")),
    ("spacing", 0.0), ("spacing", float("inf")), ("target_size", -1.0),
    ("target_size", 700.0),  # larger than the terrain
    ("pit_radius", 0.0), ("pit_radius", 60.0),  # pit wider than the target area
    ("pit_depth", -1.0), ("pit_depth", float("nan")),
    ("pit_undercut", 30.0), ("pit_undercut", -30.0),  # undercut >= radius, <= -radius
    ("pit_undercut", -29.0),  # a bowl's floor radius under 3 spacings
    ("funnel_depth_ratio", -0.6),
    ("seed", -1), ("seed", 1.5), ("crater_a", -0.1), ("crater_d_min", 0.0),
    ("crater_d_max", 1.0), ("crater_depth_ratio", (0.2, 0.1)), ("crater_depth_ratio", (0.1,)),
    ("rock_density", -1.0), ("rock_d_max", 0.1), ("roughness_hurst", 0.0),
    ("undercut_lip", 0.0), ("mound_height", 0.9), ("spacing", 0.001),
    ("dem_path", "terrain.png"),  # a missing file: when the scene is built (below)
])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field.split("[")[0]):
        SceneConfig(**{field: value})


@pytest.mark.parametrize("changes,field,value", [
    # the paper's 100 m largest crater does not fit a 200 m terrain: the largest that does
    (dict(terrain_size=200.0), "crater_d_max", (1.2 * 100 - 30 - 1) / (sc.CRATER_EXTENT / 2)),
    (dict(spacing=0.1), "wall_roughness", 0.1),
    (dict(pit_depth=0.8, spacing=0.2), "floor_roughness", 0.08),
    (dict(pit_depth=3.0), "roughness_rms", 0.75),
    (dict(pit_radius=3.0, spacing=0.5), "rock_d_max", 1.5),
    (dict(terrain_size=120.0, target_size=90.0, pit_radius=40.0, spacing=1.0),
     "funnel_width_ratio", (60 - 4) / 40 - 1),
])
def test_derived_defaults_follow_the_other_fields(changes, field, value):
    """Changing one field never invalidates an untouched default: the derived value is the
    paper's where it fits, else the largest that fits; config dicts keep None."""
    from skylight_jax.core import checks, config

    paper = SceneConfig().resolved()
    cfg = SceneConfig(**changes)
    assert getattr(cfg, field) is None and config.to_dict(cfg)[field] is None
    assert getattr(cfg.resolved(), field) == pytest.approx(value)
    assert value < getattr(paper, field)
    assert checks.derived(cfg)[field] == pytest.approx(value)
    # The same value set explicitly is accepted; a larger one names the field and its limit.
    SceneConfig(**changes, **{field: value})
    with pytest.raises(ValueError, match=f"SceneConfig.{field} must be in .*, got"):
        SceneConfig(**changes, **{field: value * 1.01 + 0.01})


def test_paper_values_of_the_derived_fields():
    cfg = SceneConfig().resolved()
    assert (cfg.crater_d_max, cfg.rock_d_max, cfg.wall_roughness, cfg.floor_roughness,
            cfg.roughness_rms) == (100.0, 2.0, 0.2, 0.1, 1.0)
    assert cfg.funnel_width_ratio == pytest.approx(2 / 3)
    assert SceneConfig().resolved() == SceneConfig(**{
        k: getattr(cfg, k) for k in ("crater_d_max", "rock_d_max", "wall_roughness",
                                     "floor_roughness", "roughness_rms",
                                     "funnel_width_ratio")}).resolved()
    # A derived upper limit below the user's lower bound names the user's field.
    with pytest.raises(ValueError, match="SceneConfig.crater_d_min must be < crater_d_max"):
        SceneConfig(crater_d_min=150.0)


def test_a_scene_with_derived_fields_builds_with_the_resolved_config():
    cfg = SceneConfig(terrain_size=160.0, spacing=2.0, pit_radius=20.0, target_size=60.0)
    scene = make_scene(cfg)
    assert scene.config == cfg.resolved() and scene.config.crater_d_max < 100.0
    assert scene.config.crater_d_max == pytest.approx((1.2 * 80 - 20 - 4) / 1.25)


def test_small_preset_is_small_and_fast(small):
    assert 10_000 < len(small.mesh.faces) < 60_000
    assert SceneConfig.small(seed=3).seed == 3


# ----------------------------------------------------------------------------- topology


@pytest.fixture(scope="module")
def far():
    """A coarse far field: 3 m posts outside the central 72 m square of 1 m posts."""
    return make_scene(SceneConfig.small(far_spacing=3.0, fine_size=70.0))


@pytest.mark.parametrize("which", ["small", "small_undercut", "far", "small_bowl"])
def test_mesh_is_crack_free_and_consistently_wound(which, request):
    """The only open edges are the terrain border; every inner edge is used once each way."""
    scene = request.getfixturevalue(which)
    mesh = scene.mesh
    edges = np.sort(mesh.edges, axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    assert count.max() == 2
    open_xy = mesh.vertices[uniq[count == 1]][:, :, :2]
    half = scene.config.terrain_size / 2
    assert np.allclose(np.abs(open_xy).max(axis=-1), half)
    n_border = 4 * round(scene.config.terrain_size / scene.config.far_lattice_spacing)
    assert (count == 1).sum() == n_border
    _, directed = np.unique(mesh.edges, axis=0, return_counts=True)
    assert directed.max() == 1  # consistent winding
    assert mesh.area_faces.min() > 0
    assert len(np.unique(mesh.faces)) == len(mesh.vertices)  # no unreferenced vertices


@pytest.mark.parametrize("which", ["small", "small_undercut", "far", "small_bowl"])
def test_orientation_and_join_strips(which, request):
    """Terrain, floor and both join strips face up in plan view; the wall faces the axis."""
    mesh = request.getfixturevalue(which).mesh
    n = mesh.face_normals
    p = parts(mesh)
    for name in ("terrain", "rim_join", "floor", "floor_join"):
        # A strip whose triangles are all CCW in plan view covers its annulus exactly once.
        assert n[p[name], 2].min() > 0, name
    c = mesh.triangles_center[p["wall"]]
    radial = np.sum(n[p["wall"], :2] * c[:, :2], axis=1) / np.hypot(c[:, 0], c[:, 1])
    assert radial.max() < 0


@pytest.mark.parametrize("params", [
    # Awkward ratios found by fuzzing: coarse spacing against a small pit, deep undercuts.
    dict(terrain_size=28.7, spacing=1.27, target_size=19.5, pit_radius=5.12, pit_depth=57.7,
         pit_undercut=3.4, seed=49, crater_d_max=4.4),
    dict(terrain_size=110.0, spacing=3.6, target_size=71.6, pit_radius=18.2, pit_depth=49.1,
         pit_undercut=8.4, seed=51, crater_d_max=20.0, far_spacing=7.2),
    dict(terrain_size=40.0, spacing=0.3, target_size=30.0, pit_radius=6.0, pit_depth=5.0,
         pit_undercut=5.5, undercut_lip=0.1, seed=2, crater_d_max=5.0, rock_d_max=1.0),
])
def test_awkward_configs_stay_crack_free(params):
    scene = make_scene(SceneConfig(**params))
    mesh = scene.mesh
    uniq, count = np.unique(np.sort(mesh.edges, axis=1), axis=0, return_counts=True)
    assert count.max() == 2
    assert np.allclose(np.abs(mesh.vertices[uniq[count == 1]][:, :, :2]).max(axis=-1),
                       scene.config.terrain_size / 2)
    assert np.unique(mesh.edges, axis=0, return_counts=True)[1].max() == 1
    p = parts(mesh)
    for name in ("terrain", "rim_join", "floor", "floor_join"):
        assert mesh.face_normals[p[name], 2].min() > 0, name


def test_zipper_strip_area_equals_annulus():
    """The zipper covers the annulus between two loops exactly (plan-view areas)."""
    th_in = np.linspace(-np.pi, np.pi, 40, endpoint=False)
    th_out = np.sort(np.random.default_rng(0).uniform(-np.pi, np.pi, 57))
    inner = np.column_stack([np.cos(th_in), np.sin(th_in)])
    outer = 1.5 * np.column_stack([np.cos(th_out), np.sin(th_out)])
    tris = sc._zipper(np.arange(40), inner, 40 + np.arange(57), outer)
    xy = np.concatenate([inner, outer])[tris]
    cross = ((xy[:, 1, 0] - xy[:, 0, 0]) * (xy[:, 2, 1] - xy[:, 0, 1])
             - (xy[:, 1, 1] - xy[:, 0, 1]) * (xy[:, 2, 0] - xy[:, 0, 0]))
    assert cross.min() > 0 and len(tris) == 97

    def shoelace(p):
        return 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])

    assert np.isclose(0.5 * cross.sum(), shoelace(outer) - shoelace(inner))


def test_mesh_spacing(pit_scene):
    """Plan-view terrain edges <= h * sqrt(2) with h <= spacing; wall edges ~h."""
    cfg = pit_scene.config
    mesh = pit_scene.mesh
    h = cfg.lattice_spacing
    assert h <= cfg.spacing
    p = parts(mesh)
    tri = mesh.triangles[p["terrain"]]
    plan = np.linalg.norm(tri[:, [1, 2, 0], :2] - tri[:, :, :2], axis=-1)
    assert plan.max() <= h * math.sqrt(2) + 1e-9
    wall = mesh.triangles[p["wall"]]
    edge = np.linalg.norm(wall[:, [1, 2, 0]] - wall, axis=-1)
    assert np.median(edge) < 1.5 * h and edge.max() < 2.5 * h


def test_far_field(far, small):
    """Coarse posts outside the fine square, fine posts inside, no crack along the seam."""
    cfg = far.config
    n, h, k, f = cfg.lattice
    assert (h, k, f) == (1.0, 3, 36) and cfg.far_lattice_spacing == 3.0
    assert len(far.mesh.faces) < 0.6 * len(small.mesh.faces)
    tri = far.mesh.triangles[parts(far.mesh)["terrain"]]
    plan = np.linalg.norm(tri[:, [1, 2, 0], :2] - tri[:, :, :2], axis=-1).max(axis=1)
    centre = np.abs(tri[:, :, :2]).max(axis=(1, 2))
    assert plan[centre <= f * h].max() <= h * math.sqrt(2) + 1e-9
    assert plan[centre > f * h + k * h].min() >= k * h - 1e-9
    # Every mesh vertex lies on the terrain heightfield (the far field samples its posts).
    v = far.mesh.vertices[np.unique(far.mesh.faces[parts(far.mesh)["terrain"]])]
    np.testing.assert_allclose(far.terrain_height(v[:, :2]), v[:, 2], atol=1e-9)
    # Vertical rays on a jittered grid over the seam band all hit.
    rng = np.random.default_rng(3)
    g = np.arange(-f * h - 4, f * h + 4, 0.11)
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + rng.uniform(-0.04, 0.04, (g.size ** 2, 2))
    xy = xy[np.abs(np.abs(xy).max(axis=1) - f * h) < 3.5]
    z, _ = first_hits(far.mesh, *down(xy))
    assert len(xy) > 20_000 and np.isfinite(z).all()
    # The fine square keeps the same pit and terrain as the uniform scene of the same seed.
    np.testing.assert_array_equal(far.craters, small.craters)


def test_far_field_config():
    assert SceneConfig().far_spacing is None and SceneConfig().lattice[2] == 1
    with pytest.raises(ValueError, match="far_spacing"):
        SceneConfig(far_spacing=0.1)
    with pytest.raises(ValueError, match="fine_size"):
        SceneConfig(far_spacing=2.0, fine_size=50.0)  # smaller than the target area
    cfg = SceneConfig(far_spacing=2.2)
    assert cfg.lattice_spacing <= cfg.spacing and cfg.far_lattice_spacing == pytest.approx(2.0)


# ----------------------------------------------------------------------------- pit geometry


def test_rim_is_watertight_for_downward_rays(pit_scene):
    """A dense, jittered grid of vertical rays over the rim annulus: Embree hits every one."""
    cfg = pit_scene.config
    rng = np.random.default_rng(1)
    r_out = cfg.floor_radius + 5
    g = np.arange(-r_out, r_out, 0.13)
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + rng.uniform(-0.05, 0.05, (g.size ** 2, 2))
    r = np.hypot(xy[:, 0], xy[:, 1])
    xy = xy[(r > cfg.pit_radius - 3) & (r < r_out)]
    z, _ = first_hits(pit_scene.mesh, *down(xy))
    assert len(xy) > 20_000
    assert np.isfinite(z).all()


def test_pit_void_is_closed_below_the_opening(pit_scene):
    """Rays from inside the pit into the lower hemisphere never escape (floor join, wall)."""
    cfg = pit_scene.config
    rng = np.random.default_rng(2)
    n = 4000
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = np.tile([0.0, 0.0, -0.5 * cfg.pit_depth], (n, 1))
    z, _ = first_hits(pit_scene.mesh, origins, d)
    assert np.isfinite(z).all()
    assert z.min() > -cfg.pit_depth - 1.0


def test_pit_radius_and_depth_within_5_percent(pit_scene):
    """Measured from the mesh by vertical rays: opening radius per azimuth, floor depth."""
    cfg = pit_scene.config
    az = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    r = np.arange(0.8 * cfg.pit_radius, 1.2 * cfg.pit_radius, 0.05)
    xy = np.stack([np.outer(np.cos(az), r), np.outer(np.sin(az), r)], -1)
    z, _ = first_hits(pit_scene.mesh, *down(xy))
    deep = (z < -0.5 * cfg.pit_depth).reshape(xy.shape[:2])
    # The opening radius along each azimuth: the last radius whose ray reaches the pit.
    opening = np.array([r[np.flatnonzero(row).max()] for row in deep])
    assert np.all(np.abs(opening - cfg.pit_radius) < 0.05 * cfg.pit_radius)
    g = np.linspace(-cfg.pit_radius, cfg.pit_radius, 121)
    fxy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    fxy = fxy[np.hypot(fxy[:, 0], fxy[:, 1]) < 0.9 * cfg.pit_radius]
    zf, _ = first_hits(pit_scene.mesh, *down(fxy))
    th = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    # depth is measured from the undisturbed terrain, outside the funnel
    rim = pit_scene.terrain_height(np.column_stack([np.cos(th), np.sin(th)]) *
                                   (cfg.floor_radius + cfg.funnel_width + 3.0)).mean()
    depth = rim - zf.min()
    assert abs(depth - cfg.pit_depth) < 0.05 * cfg.pit_depth
    # The rubble mound rises off the floor, below the rim.
    mound = zf.max() - zf.min()
    assert 0.5 * cfg.mound_height * cfg.pit_depth < mound < cfg.pit_depth / 2


def test_undercut_hides_wall_from_vertical_rays(pit_scene):
    """With an undercut, the wall beneath the rim is reached by no vertical ray from above."""
    cfg = pit_scene.config
    mesh = pit_scene.mesh
    p = parts(mesh)
    c = mesh.triangles_center[p["wall"]]
    n = mesh.face_normals[p["wall"]]
    # Start each ray 1 cm off the facet, on its open side.
    xy = c[:, :2] + 0.01 * n[:, :2]
    z, tri = first_hits(mesh, *down(xy))
    reached = np.abs(z - c[:, 2]) < 0.05
    r = np.hypot(c[:, 0], c[:, 1])
    under = r > cfg.pit_radius + 0.5
    if cfg.pit_undercut == 0:
        assert not under.any()
        return
    assert under.mean() > 0.5
    assert not reached[under].any()
    # The overhang is real: the floor extends beyond the opening by the undercut.
    assert pit_scene.floor_radius == pytest.approx(cfg.pit_radius + cfg.pit_undercut)


def test_overhang_stays_below_the_terrain(pit_scene, small_undercut):
    """The receding wall (the cave ceiling) never pokes through the ground above it."""
    check_overhang(pit_scene)
    check_overhang(small_undercut)


def check_overhang(scene):
    mesh = scene.mesh
    v = mesh.vertices[np.unique(mesh.faces[parts(mesh)["wall"]])]
    under = np.hypot(v[:, 0], v[:, 1]) > scene.pit_radius + 0.3
    if scene.config.pit_undercut == 0:
        assert not under.any()
        return
    clearance = scene.terrain_height(v[under, :2]) - v[under, 2]
    assert clearance.min() > 0.1


# ----------------------------------------------------------------------------- statistics


@pytest.fixture(scope="module")
def large():
    """A large terrain at coarse spacing: ~12,800 craters >= 1 m, ~4,800 rocks."""
    cfg = SceneConfig(terrain_size=400.0, spacing=2.0, crater_d_min=1.0, crater_d_max=80.0,
                      rock_density=0.03, rock_d_min=0.25, rock_d_max=10.0)
    return make_scene(cfg)


def power_law_cdf(d, d_min, d_max, b):
    return (d_min ** -b - d ** -b) / (d_min ** -b - d_max ** -b)


def ks_statistic(sample, cdf):
    x = np.sort(sample)
    f = cdf(x)
    n = len(x)
    return max(np.max(np.arange(1, n + 1) / n - f), np.max(f - np.arange(n) / n))


def mle_exponent(d, d_min, d_max):
    """Maximum-likelihood exponent b of the truncated law N(>=D) ~ D^-b (bisection)."""
    mean_log = np.mean(np.log(d / d_min))
    lr = math.log(d_max / d_min)

    def score(b):  # d/db of the mean log-likelihood
        return 1 / b - mean_log - lr * (d_max / d_min) ** -b / (1 - (d_max / d_min) ** -b)

    lo, hi = 0.1, 10.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if score(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def test_crater_sizes_follow_the_law(large):
    cfg = large.config
    d = large.craters[:, 2]
    n = len(d)
    mean = sc.crater_count_mean(cfg)
    assert abs(n - mean) < 4 * math.sqrt(mean)  # Poisson count, 4 sigma
    assert d.min() >= cfg.crater_d_min and d.max() <= cfg.crater_d_max
    # KS at the 0.1 % level: critical value 1.95 / sqrt(n).
    ks = ks_statistic(d, lambda x: power_law_cdf(x, cfg.crater_d_min, cfg.crater_d_max, 2.0))
    assert ks < 1.95 / math.sqrt(n)
    # Fitted exponent within 4 standard errors (se = b / sqrt(n) for the Pareto MLE).
    b = mle_exponent(d, cfg.crater_d_min, cfg.crater_d_max)
    assert abs(b - 2.0) < 4 * 2.0 / math.sqrt(n)
    # A wrong exponent is rejected by the same test (the test has power).
    ks_wrong = ks_statistic(d, lambda x: power_law_cdf(x, cfg.crater_d_min, cfg.crater_d_max,
                                                       2.2))
    assert ks_wrong > 1.95 / math.sqrt(n)
    # Craters and their ejecta stay off the pit rim, and on the terrain.
    r = np.hypot(large.craters[:, 0], large.craters[:, 1])
    assert np.all(r - sc.CRATER_EXTENT * d / 2 > cfg.floor_radius)
    assert np.all(np.abs(large.craters[:, :2]) <= cfg.terrain_size / 2)


def test_rock_sizes_follow_the_law(large):
    cfg = large.config
    d = large.rocks[:, 2]
    mean = cfg.rock_density * cfg.terrain_size ** 2
    assert abs(len(d) - mean) < 4 * math.sqrt(mean)
    ks = ks_statistic(d, lambda x: power_law_cdf(x, cfg.rock_d_min, cfg.rock_d_max,
                                                 cfg.rock_exponent))
    assert ks < 1.95 / math.sqrt(len(d))
    # Rocks sit on lattice posts, out of the pit.
    h = cfg.lattice_spacing
    assert np.allclose(large.rocks[:, :2] / h, np.rint(large.rocks[:, :2] / h))
    assert np.all(np.hypot(large.rocks[:, 0], large.rocks[:, 1]) > cfg.pit_radius + 2 * h)


def test_stamping_matches_full_raster_sum():
    """Windowed, batched crater stamping equals a direct sum over the whole raster."""
    rng = np.random.default_rng(5)
    n_post, h, lo = 81, 0.5, -20.0
    k = 25
    cx, cy = rng.uniform(-22, 22, k), rng.uniform(-22, 22, k)
    diam = rng.uniform(0.6, 9.0, k)
    ratio = rng.uniform(0.1, 0.2, k)
    got = sc._stamp((n_post, n_post), lo, h, cx, cy, sc.CRATER_EXTENT * diam / 2,
                    lambda dist, i: diam[i, None, None] * sc.crater_profile(
                        dist / (diam[i, None, None] / 2), ratio[i, None, None], 0.04))
    x = lo + np.arange(n_post) * h
    gx, gy = np.meshgrid(x, x)
    want = np.zeros_like(gx)
    for c in range(k):
        dist = np.hypot(gx - cx[c], gy - cy[c])
        want += diam[c] * sc.crater_profile(dist / (diam[c] / 2), ratio[c], 0.04)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_crater_profile_shape():
    depth, rim = 0.15, 0.04
    f = lambda r: sc.crater_profile(r, depth, rim)
    assert f(0.0) == pytest.approx(rim - depth)  # rim-to-floor depth = depth * D
    assert f(1.0) == pytest.approx(rim) and f(1 - 1e-9) == pytest.approx(rim)
    assert f(sc.CRATER_EXTENT - 1e-9) == pytest.approx(0.0, abs=1e-9)
    assert f(sc.CRATER_EXTENT + 1.0) == 0.0
    r = np.linspace(1, sc.CRATER_EXTENT, 50)
    assert np.all(np.diff(f(r)) <= 0)  # ejecta decays monotonically


# ----------------------------------------------------------------------------- determinism, API


def test_same_seed_same_mesh_other_seed_differs():
    cfg = SceneConfig.small(pit_undercut=2.0)
    a, b = make_scene(cfg), make_scene(cfg)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    np.testing.assert_array_equal(a.craters, b.craters)
    c = make_scene(dataclasses.replace(cfg, seed=1))
    assert not np.array_equal(a.mesh.vertices[:, 2], c.mesh.vertices[:, 2])


def test_scene_metadata(small):
    cfg = small.config
    assert small.parts == parts(small.mesh)
    assert small.parts["floor_join"].stop == len(small.mesh.faces)
    np.testing.assert_array_equal(small.pit_center, [0.0, 0.0])
    assert small.pit_radius == cfg.pit_radius and small.pit_depth == cfg.pit_depth
    t = cfg.target_size / 2
    assert small.target_bounds == ((-t, -t), (t, t))
    assert small.craters.shape[1] == 3 and small.rocks.shape[1] == 3
    # Undisturbed terrain around z = 0; the frame is centred on the pit.
    assert abs(np.median(small.mesh.vertices[:, 2])) < 1.0
    lo, hi = small.mesh.bounds
    assert np.allclose(lo[:2], -cfg.terrain_size / 2) and np.allclose(hi[:2], cfg.terrain_size / 2)
    assert lo[2] == pytest.approx(-cfg.pit_depth, abs=1.0)


def test_terrain_height_matches_mesh_vertices(small):
    """At terrain posts the bilinear terrain height is the mesh vertex height."""
    v = small.mesh.vertices[small.mesh.faces[parts(small.mesh)["terrain"]].ravel()]
    np.testing.assert_allclose(small.terrain_height(v[:, :2]), v[:, 2], atol=1e-9)
    # Between posts: the value lies within the cell's corner range (bilinear).
    z = small.terrain_height(np.array([[20.5, -13.5], [0.25, 40.75]]))
    assert z.shape == (2,) and np.isfinite(z).all()
    with pytest.raises(ValueError, match="xy"):
        small.terrain_height(np.zeros((4, 3)))


def test_heightmap_is_the_top_visible_surface(small_undercut):
    """heightmap equals the first hit of vertical rays (Embree), away from the rim edge."""
    s = small_undercut
    xs, ys, z = s.heightmap(spacing=0.7)
    assert z.shape == (len(ys), len(xs)) and ys[0] < ys[-1]
    gx, gy = np.meshgrid(xs, ys)
    r = np.hypot(gx, gy)
    sel = (np.abs(r - s.pit_radius) > 1.5) & (np.abs(gx) < 55) & (np.abs(gy) < 55)
    zr, _ = first_hits(s.mesh, *down(np.column_stack([gx[sel], gy[sel]])))
    # Linear interpolation of different triangulations of the same posts: a few cm.
    assert np.abs(zr - z[sel]).max() < 0.6
    assert np.median(np.abs(zr - z[sel])) < 0.05
    assert z[r < s.pit_radius - 1].max() < -0.5 * s.pit_depth


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_export_roundtrip(small, tmp_path, suffix):
    path = small.export(tmp_path / f"scene{suffix}")
    loaded = trimesh.load(str(path), force="mesh", process=False)
    assert len(loaded.faces) == len(small.mesh.faces)
    np.testing.assert_allclose(np.sort(loaded.vertices[:, 2])[::997],
                               np.sort(small.mesh.vertices[:, 2])[::997], atol=1e-4)


def test_export_rejects_other_suffixes(small, tmp_path):
    with pytest.raises(ValueError, match="ply"):
        small.export(tmp_path / "scene.obj")


# ----------------------------------------------------------------------------- DEM base terrain


def dem_cfg(path, **kw):
    params = dict(dem_path=str(path), dem_spacing=2.0, crater_a=0.0, rock_density=0.0,
                  roughness_rms=0.0)
    params.update(kw)
    return SceneConfig.small(**params)


def test_dem_npy_base_terrain(tmp_path):
    """A north-up .npy DEM is resampled onto the lattice and centred on the pit."""
    rows, cols, post = 71, 81, 2.0  # 140 m x 160 m >= the 120 m terrain
    x = (np.arange(cols) - (cols - 1) / 2) * post
    y = ((rows - 1) / 2 - np.arange(rows)) * post  # row 0 = north
    gx, gy = np.meshgrid(x, y)
    dem = 0.05 * gx + 0.02 * gy + 3.0 * np.exp(-((gx - 40) ** 2 + (gy - 40) ** 2) / 50)
    np.save(tmp_path / "dem.npy", dem)
    s = make_scene(dem_cfg(tmp_path / "dem.npy"))
    q = np.array([[40.0, 40.0], [-40.0, -40.0], [40.0, -40.0], [0.0, 45.0]])
    z = s.terrain_height(q)
    want = 0.05 * q[:, 0] + 0.02 * q[:, 1] + 3.0 * np.exp(
        -((q[:, 0] - 40) ** 2 + (q[:, 1] - 40) ** 2) / 50)
    offset = np.mean(z - want)  # the rim-mean shift
    np.testing.assert_allclose(z - offset, want, atol=0.1)
    assert abs(offset) < 0.5  # the plane is ~0 on the rim circle


@pytest.mark.parametrize("bad, match", [
    (np.full((71, 71), np.nan), "finite"),
    (np.zeros(50), "2-D"),
    (np.zeros((30, 30)), "cover"),  # 58 m < 120 m
])
def test_dem_bad_inputs(tmp_path, bad, match):
    np.save(tmp_path / "dem.npy", bad)
    with pytest.raises(ConfigError, match=match):  # a user's file: exit 2 from the CLI
        make_scene(dem_cfg(tmp_path / "dem.npy"))


def test_dem_file_is_read_when_the_scene_is_built_not_when_the_config_is_made(tmp_path):
    """A config naming a DEM (e.g. from another machine's results.json) loads without the
    file; building the scene refuses a missing or unreadable file with one line."""
    cfg = dem_cfg(tmp_path / "elsewhere.npy")  # no such file: the config is still valid
    with pytest.raises(ConfigError, match="dem_path must be an existing file"):
        make_scene(cfg)
    (tmp_path / "junk.npy").write_bytes(b"not a numpy file at all")
    with pytest.raises(ConfigError, match="dem_path must be a readable .npy array"):
        make_scene(dem_cfg(tmp_path / "junk.npy"))


def test_dem_npy_needs_spacing(tmp_path):
    np.save(tmp_path / "dem.npy", np.zeros((80, 80)))
    with pytest.raises(ValueError, match="dem_spacing"):
        SceneConfig.small(dem_path=str(tmp_path / "dem.npy"))


def test_dem_geotiff(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    from rasterio.transform import from_origin

    dem = np.fromfunction(lambda r, c: 0.1 * c, (71, 71), dtype=np.float64).astype(np.float32)
    path = tmp_path / "dem.tif"
    with rasterio.open(path, "w", driver="GTiff", height=71, width=71, count=1,
                       dtype="float32", transform=from_origin(0, 140, 2.0, 2.0)) as dst:
        dst.write(dem, 1)
    s = make_scene(dem_cfg(path, dem_spacing=None))
    z = s.terrain_height(np.array([[-40.0, 0.0], [40.0, 0.0]]))
    assert z[1] - z[0] == pytest.approx(0.05 * 80, abs=0.1)  # 0.1 per 2 m post, eastwards


def test_funnel_profile():
    """The funnel drops funnel_depth to the lip; ratio 0 gives a sharp rim at z ~ 0."""
    th = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ring = np.column_stack([np.cos(th), np.sin(th)])
    for ratio in (0.0, 2.0 / 3.0):
        cfg = SceneConfig.small(funnel_width_ratio=ratio, roughness_rms=0.0, crater_a=0.0,
                                rock_density=0.0)
        scene = make_scene(cfg)
        lip = scene.terrain_height(ring * (cfg.pit_radius + 0.01)).mean()
        outside = scene.terrain_height(ring * (cfg.pit_radius + cfg.funnel_width + 2)).mean()
        assert outside == pytest.approx(0.0, abs=0.05)
        assert lip == pytest.approx(-cfg.funnel_depth, abs=0.1)
        if ratio:
            mid = scene.terrain_height(ring * (cfg.pit_radius + cfg.funnel_width / 2)).mean()
            assert mid == pytest.approx(-cfg.funnel_depth / 4, abs=0.1)  # quadratic profile
    with pytest.raises(ValueError, match="funnel_width_ratio must be"):
        SceneConfig.small(funnel_width_ratio=5.0)
    with pytest.raises(ValueError, match="funnel_depth_ratio"):
        SceneConfig.small(funnel_depth_ratio=0.9)
