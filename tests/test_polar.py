"""The polar crater-rim scene: a bowl crater with a raised rim (issue 15, item 4)."""

import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import presets
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene import generate as sc
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.terrain.illumination import ShadowConfig
from skylight_jax.voxels import traversal
from skylight_jax.voxels.truth import ground_truth

# A small bowl crater with a raised rim, no roughness, craters or rocks: the profile is exact.
SMOOTH = dict(pit_radius=15.0, pit_depth=5.0, pit_undercut=-11.0, undercut_lip=1.0,
              funnel_width_ratio=1.0, funnel_depth_ratio=-0.3, mound_height=0.0,
              roughness_rms=0.0, crater_a=0.0, rock_density=0.0, wall_roughness=0.0,
              floor_roughness=0.0)


FLAT = dict(undercut_lip=1.0, mound_height=0.0, crater_a=0.0, rock_density=0.0)


@pytest.fixture(scope="module")
def bowl():
    return make_scene(SceneConfig.small(**SMOOTH))


def ring(r, n=360):
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return r * np.column_stack([np.cos(th), np.sin(th)])


def test_bowl_wall_recedes_inward_monotonically(bowl):
    cfg = bowl.config
    s = np.linspace(0, 1, 201)
    r = sc._wall_radius(cfg, s)
    assert r[0] == pytest.approx(cfg.pit_radius) and r[-1] == pytest.approx(cfg.floor_radius)
    assert np.all(np.diff(r) < 0)
    # the mesh (no roughness: a flat rim): wall vertices' radius grows with their height
    v = bowl.mesh.vertices[np.unique(bowl.mesh.faces[bowl.parts["wall"]])]
    rv = np.hypot(v[:, 0], v[:, 1])
    order = np.argsort(v[:, 2], kind="stable")
    assert np.all(np.diff(rv[order]) > -1e-9) and rv.max() - rv.min() > 0.9 * (
        cfg.pit_radius - cfg.floor_radius)
    # steepest at the rim crest, shallow at the floor's edge: slope 2 H R / (R^2 - R_f^2)
    rim_z = bowl.terrain_height(ring(cfg.pit_radius)).mean()
    height = rim_z + cfg.pit_depth
    rr, rf = cfg.pit_radius, cfg.floor_radius
    top = np.degrees(np.arctan(2 * height * rr / (rr * rr - rf * rf)))
    xs, ys, z = bowl.heightmap(spacing=0.25)
    iy = len(ys) // 2
    prof = z[iy]
    near = (xs > rr - 1.0) & (xs < rr - 0.25)
    slope = np.degrees(np.arctan(np.abs(np.diff(prof))[near[:-1]] / 0.25)).mean()
    assert slope == pytest.approx(top, abs=3.0)


def test_rim_is_raised_by_the_configured_height(bowl):
    cfg = bowl.config
    rim_h = -cfg.funnel_depth
    assert rim_h == pytest.approx(0.3 * cfg.pit_depth)
    lip = bowl.terrain_height(ring(cfg.pit_radius + 0.01)).mean()
    assert lip == pytest.approx(rim_h, abs=0.05)
    edge = cfg.pit_radius + cfg.funnel_width
    assert bowl.terrain_height(ring(edge + 2.0)).mean() == pytest.approx(0.0, abs=0.05)
    # the ejecta flank: (rho^-3 - e^-3) / (1 - e^-3) of the rim height
    rho, e3 = 1.5, (edge / cfg.pit_radius) ** -3
    mid = bowl.terrain_height(ring(rho * cfg.pit_radius)).mean()
    assert mid == pytest.approx(rim_h * (rho ** -3 - e3) / (1 - e3), abs=0.05)
    # the floor is pit_depth below the undisturbed terrain
    assert bowl.heightmap()[2].min() == pytest.approx(-cfg.pit_depth, abs=0.05)


def test_heightmap_is_the_bowl_surface(bowl):
    """Inside the rim `heightmap` (the floor heightfield) follows the bowl: vertical rays."""
    xs, ys, z = bowl.heightmap(spacing=0.7)
    gx, gy = np.meshgrid(xs, ys)
    r = np.hypot(gx, gy)
    sel = (r < bowl.pit_radius - 1.0)
    o = np.column_stack([gx[sel], gy[sel], np.full(sel.sum(), 100.0)])
    loc, ray, _ = bowl.mesh.ray.intersects_location(
        o, np.tile([0.0, 0.0, -1.0], (len(o), 1)), multiple_hits=False)
    zr = np.full(len(o), np.nan)
    zr[ray] = loc[:, 2]
    assert np.isfinite(zr).all()
    assert np.abs(zr - z[sel]).max() < 0.15  # lattice vs wall-ring triangulation
    assert z[sel].max() > 0.0 > z[sel].min()  # the bowl, not the floor, up to the crest


def test_region_masks_partition_and_the_wall_reaches_the_rim(bowl):
    grid, truth = ground_truth(bowl, voxel_size=1.0)
    cfg = bowl.config
    masks = traversal.region_masks(grid, cfg.pit_radius, cfg.pit_depth, 7.5,
                                undercut=cfg.pit_undercut)
    total = sum(m.astype(int) for m in masks.values())
    assert (total == 1).all()
    x = grid.centers(0)[:, None, None]
    y = grid.centers(1)[None, :, None]
    r = np.broadcast_to(np.hypot(x, y), grid.shape)
    wall = masks["pit_wall"] & truth
    # the bowl's surface voxels up to the crest (above z = 0, the raised rim) are wall
    assert r[wall].max() > cfg.pit_radius - 1.0
    zc = np.broadcast_to(grid.centers(2)[None, None, :], grid.shape)
    assert zc[wall].max() > 0.5 * -cfg.funnel_depth
    assert masks["pit_floor"][truth].sum() > 0
    inside = truth & (r < cfg.pit_radius - 1.0)
    assert not (masks["rim"] | masks["terrain"])[inside].any()
    with pytest.raises(ValueError, match="undercut must be"):
        traversal.region_masks(grid, 15.0, 5.0, undercut=-15.0)


@pytest.mark.parametrize("kw, match", [
    (dict(pit_undercut=-10.0), "pit_undercut must be in"),  # floor radius 0
    (dict(pit_undercut=-7.5), "pit_undercut must be in"),  # under 3 spacings
    (dict(pit_undercut=10.0), "pit_undercut must be in"),  # overhang >= radius
    (dict(funnel_depth_ratio=-0.51), "funnel_depth_ratio must be in"),
])
def test_bad_bowl_values_are_one_line_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match) as err:
        SceneConfig.small(**kw)
    assert "\n" not in str(err.value)
    # floor radius 3 spacings: allowed, and it builds (a floor of 4 lattice cells)
    mesh = make_scene(SceneConfig.small(pit_undercut=-7.0, **FLAT)).mesh
    assert np.unique(np.sort(mesh.edges, axis=1), axis=0, return_counts=True)[1].max() == 2


def test_shadow_latitude_limits_the_elevations():
    ShadowConfig(elevations_deg=(0.5, 6.0), figure_elevation_deg=0.5, latitude_deg=-85.5)
    with pytest.raises(ConfigError, match=r"elevations_deg\[1\] must be <= 6.04 degrees"):
        ShadowConfig(elevations_deg=(0.5, 6.1), figure_elevation_deg=0.5, latitude_deg=-85.5)
    with pytest.raises(ConfigError, match="latitude_deg must be in"):
        ShadowConfig(latitude_deg=95.0)


def test_polar_preset_resolves_and_its_crater_builds():
    cfg = presets.resolve("polar")
    s = cfg.scene.resolved()
    assert cfg.name == "polar" and s.floor_radius < s.pit_radius < s.target_size / 2
    rim_h = -s.funnel_depth
    assert 0.03 < rim_h / (2 * s.pit_radius) < 0.045  # Pike 1977: ~0.04 D
    assert 0.15 < (s.pit_depth + rim_h) / (2 * s.pit_radius) < 0.22  # fresh simple crater
    # the rover has ground inside the target beyond the keep-out ring, on every side
    assert s.target_size / 2 - (s.pit_radius + cfg.rover.keepout_width_m) >= 10.0
    assert cfg.lander.pit_aim_depth_m <= s.pit_depth
    assert max(cfg.shadows.elevations_deg) <= 5.0 and cfg.shadows.latitude_deg is not None
    # the crater scene itself, at a coarse spacing (the same shape)
    small = make_scene(SceneConfig(**{**{f: getattr(s, f) for f in (
        "target_size", "pit_radius", "pit_depth", "pit_undercut", "undercut_lip",
        "funnel_width_ratio", "funnel_depth_ratio", "mound_height")},
        "terrain_size": 240.0, "spacing": 2.0}))
    edges = np.sort(small.mesh.edges, axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    assert count.max() == 2 and (count == 1).sum() == 4 * round(240.0 / 2.0)


def test_low_sun_lights_the_sun_facing_bowl_wall_only(bowl):
    """Shadows in the bowl (the cells' points on the bowl's surface, `Scene.floor`): sun
    from the north at 5 deg lights the upper south inner wall and leaves the north inner
    wall dark (cells' points on the floor level instead would all be dark); the ground-truth
    voxels as a model agree; the record carries the latitude and the month's share of each
    elevation."""
    from skylight_jax.terrain import illumination

    grid, gt = ground_truth(bowl, voxel_size=1.0)
    bvh = build_bvh(bowl.mesh.vertices, bowl.mesh.faces)
    cfg = ShadowConfig(elevations_deg=(1.0, 5.0), azimuths_deg=(0.0,),
                       figure_elevation_deg=5.0, latitude_deg=-85.5)
    model = np.where(gt, traversal.OCCUPIED, traversal.EMPTY).astype(np.uint8)
    out = illumination.evaluate_shadows(bowl, bvh, grid, cfg, {"truth_voxels": model},
                                        backend="auto")
    rec = out["record"]
    assert rec["latitude_deg"] == -85.5
    share = rec["month_share_up_to_elevation"]
    assert 0 < share[0] < share[1] <= 0.501  # up half the month, never above 6 deg
    x = grid.centers(0)[:, None]
    y = grid.centers(1)[None, :]
    r = np.hypot(x, y)
    t5 = out["maps"]["truth"]
    south = (r < 14.5) & (y < -12.0)
    north = (r < 12.5) & (y > 5.0)  # nearer the crest a point 1 m up sees over it
    assert south.sum() > 15 and north.sum() > 50
    assert np.mean(t5[south] == illumination.LIT) > 0.9
    assert np.all(t5[north] == illumination.SHADOW)
    assert np.mean(out["maps"]["truth_voxels"][r < 14.5] == t5[r < 14.5]) > 0.9
    m = rec["models"]["truth_voxels"]["unknown"]
    assert rec["truth_lit_share"][0] < rec["truth_lit_share"][1]
    assert m["accuracy"][0] > 0.9
