"""Lambertian renders with hard shadows against an analytic scene."""

import math
import sys

import numpy as np
import pytest
import trimesh

from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.sensing import render, sensors
from skylight_jax.terrain import illumination

CAM = sensors.CameraSpec(fov_deg=60.0, resolution=24)


@pytest.fixture(scope="module")
def scene():
    """Ground z = 0 over [-50, 50]^2 and a plate at z = 20 over x in [2, 4], y in [-1, 1]."""
    v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], float)
    ground = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    pv = np.array([[2, -1, 20], [4, -1, 20], [4, 1, 20], [2, 1, 20]], float)
    plate = trimesh.Trimesh(pv, [[0, 2, 1], [0, 3, 2]], process=False)  # facing down
    mesh = trimesh.util.concatenate([ground, plate])
    return build_bvh(mesh.vertices, mesh.faces)


def ground_points(pose, spec):
    d = np.asarray(sensors.ray_directions(pose, spec), np.float64)
    o = np.asarray(pose.position, np.float64)
    t = -o[2] / d[:, 2]
    return o + t[:, None] * d


def test_shadow_of_a_plate_under_a_zenith_sun(scene):
    pose = sensors.make_pose([0.0, 0.0, 10.0], 0.0, -90.0)  # nadir, below the plate
    img = render.render(scene, pose, CAM, [0.0, 0.0, 1.0], backend="jax")
    assert img.shape == (24, 24) and img.dtype == np.float32
    p = ground_points(pose, CAM)
    inside = (p[:, 0] > 2) & (p[:, 0] < 4) & (np.abs(p[:, 1]) < 1)
    margin = (
        (np.abs(p[:, 0] - 2) < 0.3)
        | (np.abs(p[:, 0] - 4) < 0.3)
        | (np.abs(np.abs(p[:, 1]) - 1) < 0.3)
    )
    flat = img.ravel()
    assert inside.sum() > 5
    np.testing.assert_array_equal(flat[inside & ~margin], 0.0)
    np.testing.assert_allclose(flat[~inside & ~margin], 1.0, atol=1e-6)


def test_lambert_term_and_ambient(scene):
    elev = 30.0
    sun = illumination.sun_direction(270.0, elev)  # from the west, low: plate shadow falls east
    np.testing.assert_allclose(np.linalg.norm(sun), 1.0, atol=1e-6)
    pose = sensors.make_pose([-20.0, 10.0, 10.0], 0.0, -90.0)  # far from the plate's shadow
    img = render.render(scene, pose, CAM, sun, backend="jax")
    np.testing.assert_allclose(img, math.sin(math.radians(elev)), atol=1e-5)
    lit = render.render(scene, pose, CAM, sun, ambient=0.2, backend="jax")
    np.testing.assert_allclose(lit, 0.2 + 0.8 * math.sin(math.radians(elev)), atol=1e-5)
    # The sun below the horizon: all dark, and sky pixels are black.
    dark = render.render(scene, pose, CAM, [0.0, 0.0, -1.0], ambient=0.1, backend="jax")
    np.testing.assert_allclose(dark, 0.1, atol=1e-6)
    sky = render.render(scene, sensors.make_pose([0, 0, 1.0], 0.0, 60.0), CAM, sun, backend="jax")
    assert np.all(sky == 0.0)


def test_backends_agree_and_resolution_override(scene):
    pose = sensors.make_pose([-10.0, 0.0, 5.0], 0.0, -20.0)
    sun = illumination.sun_direction(300.0, 40.0)
    a = render.render(scene, pose, CAM, sun, backend="jax")
    b = render.render(scene, pose, CAM, sun, backend="embree")
    assert np.mean(np.abs(a - b) < 1e-5) > 0.99
    assert 0.0 <= a.min() and a.max() <= 1.0
    small = render.render(
        scene, pose, sensors.ROVER_CAMERA, sun, resolution=(12, 16), backend="embree"
    )
    assert small.shape == (12, 16)


def test_bad_render_arguments(scene):
    pose = sensors.make_pose([0.0, 0.0, 10.0], 0.0, -90.0)
    with pytest.raises(ValueError, match="sun_dir"):
        render.render(scene, pose, CAM, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="ambient"):
        render.render(scene, pose, CAM, [0.0, 0.0, 1.0], ambient=1.0)
    with pytest.raises(ValueError, match="normals"):
        render.render(scene, pose, CAM, [0.0, 0.0, 1.0], normals=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="spec"):
        render.render(scene, pose, "camera", [0.0, 0.0, 1.0])


def test_one_sun_direction_in_the_package():
    """The package has one sun convention (illumination's: azimuth clockwise from north), so
    no module offers a sun_direction of its own."""
    import skylight_jax  # noqa: F401 -- loads the package's modules

    owners = {name: mod.sun_direction for name, mod in list(sys.modules.items())
              if name.startswith("skylight_jax") and hasattr(mod, "sun_direction")}
    assert "skylight_jax.terrain.illumination" in owners
    assert all(f is illumination.sun_direction for f in owners.values()), sorted(owners)


@pytest.mark.parametrize(("azimuth", "facing"), [(90.0, 1.0), (270.0, -1.0), (0.0, 0.0)])
def test_render_lights_by_the_astronomical_azimuth(azimuth, facing):
    """A plane tilted 30 deg toward the east (x), seen from above: lit by a 40 deg sun from
    the east (azimuth 90, clockwise from north), the west (270) or the north (0), its
    Lambert term is n . s of the illumination convention: sin 70, sin 10, cos 30 sin 40."""
    tilt, elev = math.radians(30.0), 40.0
    x = np.array([-30.0, 30.0])
    v = np.array([[x[0], -30, -x[0] * math.tan(tilt)], [x[1], -30, -x[1] * math.tan(tilt)],
                  [x[1], 30, -x[1] * math.tan(tilt)], [x[0], 30, -x[0] * math.tan(tilt)]])
    bvh = build_bvh(v, np.array([[0, 1, 2], [0, 2, 3]]))
    sun = illumination.sun_direction(azimuth, elev)
    img = render.render(bvh, sensors.make_pose([0.0, 0.0, 10.0], 0.0, -90.0), CAM, sun,
                        backend="jax")
    e = math.radians(elev)
    want = (facing * math.sin(tilt) * math.cos(e) + math.cos(tilt) * math.sin(e))
    np.testing.assert_allclose(img, want, atol=1e-5)
